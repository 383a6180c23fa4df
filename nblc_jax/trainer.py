"""PPO and its safe variants as pure functions: `make_train(config, env) -> train(key)`.

`make_trainer` builds the run's static `Parts` once (`parts.build_parts`: networks,
certificates, filters, the losses bound to their hyperparameters, optimisers) and binds them
into the module-level stages. One iteration (all inside jit, vmappable over seeds) is

  1. `rollout.collect`: lax.scan over `unroll_length` steps of `num_envs` vmapped envs, each
     the step that evaluation uses too (`rollout.env_step`: the policy proposes a_raw ~ pi(.|o);
     a_nom = clip(a_raw, -1, 1); the safety filter (if any) maps a_nom to a_exec, which the env
     executes). Envs that end an episode restart from a fresh reset state drawn for this rollout.
  2. `update.advantages`: GAE on the env reward minus the filter-correction penalty,
     bootstrapping truncated episodes from the value of their true final observation (and on
     the cost, with the Lagrange multiplier's step, where the algorithm has one).
  3. `update.refresh_buffers`: the learned barrier's training data take in this rollout's states.
  4. `update.update_epochs`: `num_epochs` passes of `num_minibatches` minibatches of the joint
     loss (paper Eq. 7, `losses.joint_loss`)
         L = L_PPO + lambda_b L_CBF + lambda_l L_Lyap,
     one gradient step on all networks per minibatch; L_PPO uses log-probs of the stored a_raw.
  5. `update.count_totals`; the observation statistics absorb this rollout's observations
     (after the update, so the data of an iteration is collected and trained on under the same
     normalisation); `finite_checks` records where a number first went non-finite (`Health`).

Every `iters_per_eval` iterations (`run_chunk`) an evaluation (`rollout.evaluate`); with
`keep_best` each seed keeps the parameters of its best evaluation (`Best`,
`metrics.better_evaluation`), which `selected` returns for the evaluation after training;
`confirm_best` tests that choice once more against the last parameters on fresh, common episodes
(the CLI does, after the last chunk).

The PPO ratio is computed on the policy's own proposal a_raw: the filter is treated as part of
the environment, so pi(a_raw | s) is the probability of the action actually sampled and the
ratio is exact; where the barrier is learned from the cost, a penalty kappa |a_exec - a_nom|^2 in
the reward teaches the policy to propose actions the filter need not change
(`parts.correction_penalty`).
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import Env
from jax.sharding import Mesh

from nblc_jax.config import Config
from nblc_jax.cpu_linalg import use_xla_linalg
from nblc_jax.metrics import better_evaluation
from nblc_jax.normalizer import init_stats, update_stats
from nblc_jax.optimisers import init_opt
from nblc_jax.param_keys import BARRIER, COST_VALUE, LYAPUNOV, POLICY, VALUE
from nblc_jax.parts import Parts, build_parts, effective_spec
from nblc_jax.pretraining import MAX_REDRAWS, pretrain_alive, warm_start
from nblc_jax.rollout import Action, EnvStep, Transition, act, collect, env_step, evaluate, observe
from nblc_jax.train_state import SEED_AXES, Best, ChunkMetrics, EnvCarry, Health, LagrangeState, Totals, TrainState
from nblc_jax.update import advantages, count_totals, refresh_buffers, shuffles, update_epochs

__all__ = [  # the trainer's API; the state pytrees and stages live in the modules named above
    "Trainer", "make_trainer", "make_train", "effective_spec", "eval_key", "EVAL_STREAM",
    "SEED_AXES", "MAX_REDRAWS", "TrainState", "EnvCarry", "Totals", "Best", "LagrangeState",
    "Transition", "Action", "EnvStep", "ChunkMetrics", "Health", "finite_checks",
]

Array = jax.Array
EVAL_STREAM = 0x5EED


class Trainer(NamedTuple):
    """The pieces of a training run; `make_train` composes them into one function."""

    config: Config
    init: Callable[[Array], TrainState]
    iteration: Callable[[TrainState], TrainState]
    evaluate: Callable[..., dict[str, Array]]  # (ts, key, num_episodes=None)
    run_chunk: Callable[[TrainState], tuple[TrainState, ChunkMetrics]]
    metrics: Callable[[TrainState], ChunkMetrics]  # evaluation and totals at a state
    collect: Callable[[TrainState, Array], tuple[EnvCarry, Transition]]
    act: Callable[..., Action]  # (params, stats, state, key, iteration=None, cert_buffers=None)
    env_step: Callable[..., EnvStep]  # (ts, state, key or None): act, then env.step
    selected: Callable[[TrainState], TrainState]  # the state with its best evaluation's parameters
    confirm_best: Callable[..., TrainState]  # (ts, best_ev, last_ev): keep_best's choice tested again
    train_iters: Callable[[TrainState], TrainState]  # run_chunk's iterations alone
    close_chunk: Callable[..., tuple[TrainState, ChunkMetrics]]  # (ts, evaluation) -> run_chunk's output
    parts: Parts  # what the stages are bound to


def eval_key(ts: TrainState) -> Array:
    """The key of the evaluation that closes a chunk: fold_in gives it a stream apart from the
    iterations' splits."""
    return jax.random.fold_in(ts.key, EVAL_STREAM)


def filter_view(parts: Parts, bufs):
    """What the filter reads of the certificate buffers (`Best.filter_view`)."""
    if not parts.experience:
        return None
    return {"stats": bufs.stats, "unsafe_seen": bufs.unsafe_seen, "accuracy": bufs.accuracy}


# ---------------------------------------------------------------------------- init
def init_params(parts: Parts, keys: tuple[Array, ...], env_state):
    """The networks at the start of training and the certificate buffers (None without a
    learned barrier): (params, bufs, barrier redraws (int32)). The model-labelled barrier is
    pretrained (`pretraining`), its buffers warm-started first where cert_warm_start > 0."""
    config, spec = parts.config, parts.spec
    k_pi, k_v, k_vc, k_cert, k_pre, k_buf = keys
    dummy = jnp.zeros(parts.obs_size)
    params = {POLICY: parts.policy_net.init(k_pi, dummy), VALUE: parts.value_net.init(k_v, dummy)}
    if spec.lagrangian:
        params[COST_VALUE] = parts.value_net.init(k_vc, dummy)
    bufs, redraws = None, jnp.zeros((), jnp.int32)
    if parts.experience:
        params[BARRIER] = parts.xcerts.init(k_cert)
        bufs = parts.xcerts.init_buffers(observe(parts, env_state))
    elif parts.uses_certs:
        cert_params = parts.certs.init(k_cert)
        if spec.learns_barrier:
            params[BARRIER] = cert_params[BARRIER]
            bufs = parts.certs.init_buffers(k_buf)
            if config.cert_warm_start > 0:
                bufs = warm_start(parts, bufs, env_state, jax.random.fold_in(k_buf, 1))
            params, redraws = pretrain_alive(parts, params, k_pre, bufs)
        if spec.learns_lyapunov:
            params[LYAPUNOV] = cert_params[LYAPUNOV]
    return params, bufs, redraws


def init_state(parts: Parts, key: Array) -> TrainState:
    """The TrainState before the first iteration, from one seed's key."""
    config, E = parts.config, parts.config.num_envs
    k_pi, k_v, k_vc, k_cert, k_env, k_pre, k_buf, key = jax.random.split(key, 8)
    env_state = parts.shard(jax.vmap(parts.env.reset)(jax.random.split(k_env, E)), E)
    params, bufs, redraws = init_params(parts, (k_pi, k_v, k_vc, k_cert, k_pre, k_buf), env_state)
    lagrange = None
    if parts.spec.lagrangian:
        value = jnp.asarray(config.lagrange_init, jnp.float32)
        lagrange = LagrangeState(value, parts.opts.lagrange.init(value), jnp.zeros(()))
    ts = TrainState(
        params=params,
        opt_state=init_opt(parts.opts, params),
        obs_stats=init_stats(parts.obs_size),
        env=EnvCarry(env_state, jnp.zeros(E, jnp.int32), jnp.zeros(E), jnp.zeros(E)),
        cert_buffers=bufs,
        lagrange=lagrange,
        key=key,
        iteration=jnp.zeros((), jnp.int32),
        totals=Totals.zeros(redraws),
        loss_metrics={},
        best=None,
        health=None,
    )
    if config.keep_best:
        ts = ts.replace(best=Best(params, ts.obs_stats, filter_view(parts, bufs), jnp.asarray(-jnp.inf),
                                  jnp.asarray(jnp.inf), jnp.zeros((), jnp.int32), jnp.asarray(False)))
    # Give the metrics dict and the health flags their final structure so that scans see a fixed carry.
    metrics, flags = jax.eval_shape(lambda t: (lambda n: (n.loss_metrics, n.health.flags))(iteration(parts, t)),
                                    ts.replace(loss_metrics=None))
    return ts.replace(loss_metrics=jax.tree.map(jnp.zeros_like, metrics),
                      health=Health(jnp.asarray(-1, jnp.int32), jax.tree.map(jnp.zeros_like, flags)))


# ---------------------------------------------------------------------------- one iteration
def iteration(parts: Parts, ts: TrainState) -> TrainState:
    """One rollout and the update on it (the module docstring's stages 1-5)."""
    config, spec = parts.config, parts.spec
    key, k_roll, k_sgd, k_rep = jax.random.split(ts.key, 4)
    env_carry, traj = collect(parts, ts, k_roll)
    flat, lagrange = advantages(parts, ts, traj)
    lagrange_value = lagrange.value if spec.lagrangian else jnp.zeros(())
    perms, k_mb = shuffles(k_sgd, config.num_epochs, traj.cost.size, config.shuffle)
    bufs = refresh_buffers(parts, ts, traj, flat, perms[0], k_rep)
    params, opt_state, metrics, loss_flags = update_epochs(parts, ts, flat, perms, k_mb, bufs, k_rep, lagrange_value)
    if parts.experience:  # what arms the filter (`arm_accuracy`)
        bufs = bufs.replace(accuracy=jnp.minimum(
            metrics["barrier/safe_accuracy"], metrics["barrier/unsafe_accuracy"]))
    if spec.lagrangian:
        metrics["lagrange/lambda"] = lagrange.value
        metrics["lagrange/episode_cost"] = lagrange.episode_cost
    lagrange_terms = {name: ~jnp.isfinite(v) for name, v in metrics.items() if name.startswith("lagrange/")}
    flags = finite_checks(ts.params, traj, {**loss_flags, **lagrange_terms}, params)
    health = ts.health.record(ts.iteration, flags) if ts.health is not None else Health(ts.iteration, flags)
    return TrainState(
        params=params,
        opt_state=opt_state,
        obs_stats=update_stats(ts.obs_stats, traj.obs),
        env=env_carry,
        cert_buffers=bufs,
        lagrange=lagrange,
        key=key,
        iteration=ts.iteration + 1,
        totals=count_totals(ts.totals, traj),
        loss_metrics=metrics,
        best=ts.best,
        health=health,
    )


def finite_checks(params_in, traj: Transition, loss_flags: dict[str, Array], params_out) -> dict[str, Array]:
    """name -> whether that quantity of one iteration holds a non-finite number, for what the
    iteration starts from (its parameters), what the env gave it (observations, rewards, costs),
    what it computed (`loss_flags`: each loss term and the gradient norm at the update's first
    failing step, `update.first_failing_step`, and the Lagrange terms) and what it leaves (the
    updated parameters); `train_state.HEALTH_ORDER` is the order in which it meets them."""
    bad = lambda tree: ~jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))  # noqa: E731
    return {
        **{f"parameters/{k}": bad(v) for k, v in params_in.items()},
        "observation": bad((traj.obs, traj.next_obs)), "reward": bad(traj.reward), "cost": bad(traj.cost),
        **{f"loss/{k}": v for k, v in loss_flags.items()},
        **{f"updated parameters/{k}": bad(v) for k, v in params_out.items()},
    }


def train_iters(parts: Parts, ts: TrainState) -> TrainState:
    """`iters_per_eval` iterations: a chunk without its evaluation."""
    return jax.lax.fori_loop(0, parts.config.iters_per_eval, lambda _, t: iteration(parts, t), ts)


# ---------------------------------------------------------------------------- chunks, keep_best
def evaluation_score(ev: dict[str, Array]) -> tuple[Array, Array, Array]:
    """What keep_best ranks an evaluation by: its mean episode return, its mean episode cost,
    and whether no episode had a cost."""
    return jnp.mean(ev["return"]), jnp.mean(ev["cost"]), jnp.all(ev["cost_steps"] == 0)


def keep_best(parts: Parts, ts: TrainState, ev: dict[str, Array], candidate=True) -> Best:
    """ts.best, replaced by ts's parameters where the evaluation `ev` beats it.

    The filter as configured at the end of training (the soft Lyapunov term past its warm-up)
    is the one the final evaluation runs, so only evaluations under it are candidates."""
    settled_from = parts.warmup_iters if parts.spec.lyapunov == "soft" else 0
    cost_limit = parts.config.cost_limit if parts.spec.needs_cost else None
    ret, cost, clean = evaluation_score(ev)
    wins = better_evaluation(ret, cost, ts.best.ret, ts.best.cost, cost_limit)
    if violation_free_first(parts):
        wins = jnp.where(clean != ts.best.violation_free, clean, wins)
    wins = wins & (ts.iteration >= settled_from) & candidate
    new = Best(ts.params, ts.obs_stats, filter_view(parts, ts.cert_buffers), ret, cost, ts.totals.env_steps, clean)
    return jax.tree.map(lambda n, b: jnp.where(wins, n, b), new, ts.best)


def confirm_best(parts: Parts, ts: TrainState, best_ev: dict[str, Array], last_ev: dict[str, Array]) -> TrainState:
    """ts with keep_best's choice put to a second, paired test: the last parameters replace the
    kept ones where, on the same fresh episodes (`best_ev` of `selected(ts)`, `last_ev` of ts,
    common keys), they do at least as well by keep_best's order (ties to the last).

    The kept evaluation is the best of many noisy ones, so its score is biased upward: on the
    unicycle a seed kept from an evaluation that read 1.000 reached the goal on 0.993 of 1,024
    fresh episodes where its last parameters, settled by the learning-rate decay, reached it on all.
    A regression late in training still loses to the kept parameters, which is what keep_best
    is for. Without keep_best, ts as it is."""
    if ts.best is None:
        return ts
    ret, cost, clean = evaluation_score(best_ev)
    rescored = ts.best.replace(ret=ret, cost=cost, violation_free=clean)
    return ts.replace(best=keep_best(parts, ts.replace(best=rescored), last_ev))


def violation_free_first(parts: Parts) -> bool:
    """Whether keep_best ranks a violation-free evaluation first (`keep_best_violation_free`;
    auto: where the barrier is learned from the cost alone)."""
    mode = parts.config.keep_best_violation_free
    return parts.experience if mode == "auto" else mode == "on"


def close_chunk(parts: Parts, ts: TrainState, ev: dict[str, Array], candidate=True) -> tuple[TrainState, ChunkMetrics]:
    """The chunk's metrics from its evaluation `ev` (of `evaluate(ts, eval_key(ts))`), and
    ts with keep_best's candidate updated by it where `candidate` (a bool, traced or not)."""
    metrics = ChunkMetrics(eval=ev, totals=ts.totals, loss=ts.loss_metrics, health=ts.health)
    if parts.config.keep_best:
        ts = ts.replace(best=keep_best(parts, ts, ev, candidate))
    return ts, metrics


def run_chunk(parts: Parts, ts: TrainState) -> tuple[TrainState, ChunkMetrics]:
    """`iters_per_eval` iterations, then one evaluation: the unit between checkpoints.

    Equal to train_iters, evaluate and close_chunk in turn; the runner calls those three as
    separate programs so that the evaluation is compiled once, not again inside the chunk."""
    ts = train_iters(parts, ts)
    return close_chunk(parts, ts, evaluate(parts, ts, eval_key(ts)))


def chunk_metrics(parts: Parts, ts: TrainState) -> ChunkMetrics:
    """The metrics of an evaluation at ts that is no keep_best candidate (before training)."""
    return close_chunk(parts, ts, evaluate(parts, ts, eval_key(ts)), False)[1]


def selected(parts: Parts, ts: TrainState) -> TrainState:
    """ts with the networks and observation statistics of its best evaluation: the state
    itself without keep_best, its initial parameters before any evaluation was a candidate
    (the last evaluation always is). Field replacement only, so it applies as it is to a
    state with a leading seed axis."""
    if ts.best is None:
        return ts
    bufs = ts.cert_buffers
    if parts.experience:
        bufs = bufs.replace(**ts.best.filter_view)
    return ts.replace(params=ts.best.params, obs_stats=ts.best.obs_stats, cert_buffers=bufs)


# ---------------------------------------------------------------------------- composition
def make_trainer(config: Config, env: Env, mesh: Mesh | None = None) -> Trainer:
    """The stages of a run of `config.algo` on `env`, bound to its `Parts`.

    With a device `mesh` (`nblc_jax.sharding.make_mesh`), every env-batch array is sharded
    over its "env" axis (data parallelism); vmap seeds with `sharding.seed_vmap(fn, mesh)`,
    giving `SEED_AXES` for TrainState arguments and results.
    """
    use_xla_linalg()  # before anything is lowered: jaxlib 0.10.x batched LAPACK can deadlock (cpu_linalg)
    parts = build_parts(config, env, mesh)

    def bound(stage):
        return functools.partial(stage, parts)

    return Trainer(
        config=config, init=bound(init_state), iteration=bound(iteration), evaluate=bound(evaluate),
        run_chunk=bound(run_chunk), metrics=bound(chunk_metrics), collect=bound(collect),
        act=bound(act), env_step=bound(env_step), selected=bound(selected), confirm_best=bound(confirm_best),
        train_iters=bound(train_iters), close_chunk=bound(close_chunk), parts=parts,
    )


def make_train(config: Config, env: Env, mesh: Mesh | None = None) -> Callable[[Array], tuple[TrainState, ChunkMetrics]]:
    """train(key) -> (final TrainState, metrics stacked over the num_evals + 1 evaluations).

    Pure and jittable; `jax.vmap(make_train(config, env))(keys)` trains one seed per key.
    """
    trainer = make_trainer(config, env, mesh)

    def train(key: Array):
        ts = trainer.init(key)
        first = trainer.metrics(ts)
        ts, rest = jax.lax.scan(lambda t, _: trainer.run_chunk(t), ts, None, length=config.num_evals)
        metrics = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)
        return ts, metrics

    return train
