"""The trainer's state as explicit pytrees: `TrainState` and the pieces it carries.

Every leaf of a TrainState is per seed (a leading seed axis once vmapped, `SEED_AXES`) except
the iteration counter. Leading shape (E,) means one entry per parallel env of a seed.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import State
from flax import struct

from nblc_jax.certificates import CertBuffers
from nblc_jax.experience import ExperienceBuffers
from nblc_jax.normalizer import RunningStats

Array = jax.Array


@struct.dataclass
class EnvCarry:
    """The batched env state plus per-episode bookkeeping, all of leading shape (E,)."""

    state: State
    steps: Array  # int32, steps taken in the current episode
    ep_return: Array  # env reward so far
    ep_cost: Array  # cost so far


@struct.dataclass
class Totals:
    """Counters over all of training (per seed); the host differences them between chunks."""

    env_steps: Array
    cost_steps: Array  # env steps with cost > 0
    episodes: Array  # completed episodes
    return_sum: Array  # sum of the returns of completed episodes
    episode_cost_sum: Array
    reached: Array  # completed episodes that reached the goal
    interventions: Array
    infeasible: Array
    correction_sum: Array
    guarded: Array  # steps on which a guard (backup or probes) replaced the filter's pick
    barrier_redraws: Array  # dead pretrained barriers drawn again at init (`MAX_REDRAWS`)

    @classmethod
    def zeros(cls, barrier_redraws: Array) -> "Totals":
        """The counters before training, with the redraws that init made."""
        zeros_f, zeros_i = jnp.zeros(()), jnp.zeros((), jnp.int32)
        return cls(
            env_steps=zeros_i, cost_steps=zeros_i, episodes=zeros_i, return_sum=zeros_f,
            episode_cost_sum=zeros_f, reached=zeros_i, interventions=zeros_i,
            infeasible=zeros_i, correction_sum=zeros_f, guarded=zeros_i, barrier_redraws=barrier_redraws,
        )


@struct.dataclass
class Best:
    """The parameters of a seed's best evaluation so far (`metrics.better_evaluation`), with
    that evaluation's mean return and episode cost and the env steps at which it was taken.

    `filter_view` is the part of the certificate buffers the filter reads (the experience
    barrier's input statistics and whether it is armed; None for the model-labelled one)."""

    params: dict[str, Any]
    obs_stats: RunningStats
    filter_view: Any
    ret: Array
    cost: Array
    env_steps: Array
    violation_free: Array  # bool: no episode of that evaluation had a cost


@struct.dataclass
class LagrangeState:
    value: Array  # lambda >= 0
    opt_state: Any
    episode_cost: Array  # latest estimate of the expected episode cost


@struct.dataclass
class Health:
    """Where a seed's training first met a non-finite number: the `iteration` (-1: never) and,
    for that iteration, which checked quantity was non-finite (`flags`, name -> bool;
    `trainer.finite_checks` names them; `first_non_finite` lists them in the order they arise)."""

    iteration: Array  # int32
    flags: dict[str, Array]

    def record(self, iteration: Array, flags: dict[str, Array]) -> "Health":
        """self, or this iteration's flags where none was raised before and one is now."""
        first = (self.iteration < 0) & jnp.any(jnp.stack(list(flags.values())))
        return Health(jnp.where(first, iteration, self.iteration),
                      jax.tree.map(lambda old, new: jnp.where(first, new, old), self.flags, flags))


# The order in which an iteration meets its checked quantities (`trainer.finite_checks`).
HEALTH_ORDER = ("parameters/", "observation", "reward", "cost", "loss/", "updated parameters/")


def first_non_finite(flags: dict[str, Any]) -> list[str]:
    """The names of the raised flags (host values), in the order the iteration met them."""
    rank = lambda name: next(i for i, p in enumerate(HEALTH_ORDER) if name.startswith(p))  # noqa: E731
    return sorted((n for n, v in flags.items() if bool(v)), key=lambda n: (rank(n), n))


@struct.dataclass
class TrainState:
    params: dict[str, Any]  # one network under each `param_keys` key
    opt_state: Any  # {"ppo": ..., "cert": ...} (`optimisers.init_opt`)
    obs_stats: RunningStats
    env: EnvCarry
    cert_buffers: CertBuffers | ExperienceBuffers | None  # the learned barrier's training data
    lagrange: LagrangeState | None
    key: Array
    iteration: Array
    totals: Totals
    loss_metrics: dict[str, Array]
    best: Best | None  # with config.keep_best
    health: Health  # the first non-finite number met, if any


# How a TrainState is vmapped over seeds (`sharding.seed_vmap(..., in_axes=..., out_axes=...)`):
# every leaf carries the seed axis except the iteration counter, which all seeds share. Kept
# unbatched, the counter leaves `lax.cond` on it (the soft Lyapunov warm-up in the filter) a real
# branch in the seed-vmapped program; batched, vmap would turn it into a select running both.
SEED_AXES = TrainState(
    params=0, opt_state=0, obs_stats=0, env=0, cert_buffers=0, lagrange=0, key=0,
    iteration=None, totals=0, loss_metrics=0, best=0, health=0,
)


@struct.dataclass
class ChunkMetrics:
    """What the trainer reports at each evaluation (`trainer.close_chunk`); `make_train` stacks
    them over its num_evals + 1 evaluations (a leading axis on every leaf).

    eval: per-episode arrays (N,) keyed by `rollout.EVAL_KEYS` (return, length, cost, ...),
      which `metrics.eval_summary` reduces; totals: the run's counters at the evaluation;
      loss: the loss terms of the chunk's last iteration (means over its minibatch steps;
      zeros before any update);
      health: where training first met a non-finite number (`Health`)."""

    eval: dict[str, Array]
    totals: Totals
    loss: dict[str, Array]
    health: Health
