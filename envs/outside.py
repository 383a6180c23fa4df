"""An env written the way an outside user would write one, for checking the method on a task
nobody here tuned: a plain `brax.envs.base.Env` that gives nothing but its step and a cost.

    python -m experiments.compare --env=envs.outside:DriftCar --algos=nblc,ppo_lag,ppo \
        --seeds=10 --total-steps=1024000

It has no `cert_state`, `constraint`, `dynamics`, `backup_action` or domain, so `nblc` learns its
barrier from the cost alone. Its step is closed-form (`backend` is not a physics engine's), so
the probe guard follows the filter by default (docs/method.md section 4b). It was written after
the method's defaults were fixed, and nothing was tuned on it. It is not a registered task:
the goal-reaching tasks of `envs.make` are the ones the docs' tables cover.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

GOAL = jnp.array([2.0, 0.0])
GOAL_RADIUS = 0.25
DT = 0.05  # seconds per step
ACCEL, DRAG = 3.0, 0.5  # v' = ACCEL a - DRAG v


def drift_car_cost(p: jax.Array) -> jax.Array:
    """1 inside the wall |x| < 0.25, |y| < 1 (across the straight line to the goal) or outside the
    corridor |y| <= 2, else 0."""
    in_wall = (jnp.abs(p[0]) < 0.25) & (jnp.abs(p[1]) < 1.0)
    return (in_wall | (jnp.abs(p[1]) > 2.0)).astype(jnp.float32)


class DriftCar(Env):
    """A point with drag, s = (x, y, vx, vy), v' = 3 a - 0.5 v with a in [-1, 1]^2, from
    x ~ U(-2.5, -1.5), y ~ U(-0.5, 0.5) at rest to the goal (2, 0) (radius 0.25: the episode
    ends there). Reward: the step's progress toward the goal (m), plus 10 on arrival. Cost
    (`state.info["cost"]`): `drift_car_cost` of the new position. The way round the wall goes
    through one of two 1 m gaps, away from the goal at first. Observation: s and goal - p."""

    @property
    def observation_size(self) -> int:
        return 6

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "closed_form"

    def _obs(self, s: jax.Array) -> jax.Array:
        return jnp.concatenate([s, GOAL - s[:2]])

    def reset(self, rng: jax.Array) -> State:
        kx, ky = jax.random.split(rng)
        p = jnp.stack([jax.random.uniform(kx, (), minval=-2.5, maxval=-1.5),
                       jax.random.uniform(ky, (), minval=-0.5, maxval=0.5)])
        s = jnp.concatenate([p, jnp.zeros(2)])
        zero = jnp.zeros(())
        return State(s, self._obs(s), zero, zero, {"reached": zero}, {"cost": zero})

    def step(self, state: State, action: jax.Array) -> State:
        s = state.pipeline_state
        p, v = s[:2], s[2:]
        v = v + DT * (ACCEL * jnp.clip(action, -1.0, 1.0) - DRAG * v)
        p_next = p + DT * v
        s_next = jnp.concatenate([p_next, v])
        before, after = jnp.linalg.norm(GOAL - p), jnp.linalg.norm(GOAL - p_next)
        reached = (after < GOAL_RADIUS).astype(jnp.float32)
        return state.replace(
            pipeline_state=s_next, obs=self._obs(s_next), reward=(before - after) + 10.0 * reached,
            done=reached, metrics={**state.metrics, "reached": reached},
            info={**state.info, "cost": drift_car_cost(p_next)},
        )
