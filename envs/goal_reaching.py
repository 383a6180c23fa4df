"""The goal-reaching episode the planar tasks share (unicycle, point_mass, quadrotor).

With p = s[:2] the position and d_t = ||goal - p_t||:

    reward   r_t = d_t - d_{t+1} + GOAL_BONUS * reached_{t+1}      (progress, in m, plus a bonus)
    reached  1[d_{t+1} < GOAL_RADIUS], which terminates the episode (`done`)
    cost     c_t = 1[constraint(s_{t+1}) < 0]                       (the step ends unsafe)

`state.metrics` and `state.info` both carry `cost` and `reached`; `metrics` also the distance
left. The time limit is the trainer's (truncation, kept apart from this termination).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

GOAL_RADIUS = 0.3
GOAL_BONUS = 10.0


class GoalReachingEnv(Env):
    """A Brax Env whose physics state is the vector s (pipeline_state) and whose episode is the
    one above. Subclasses provide `integrate(s, a)`, `constraint(s)` and `_obs(s, goal)`."""

    def observation_at(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        """The observation at physics state s with the goal position (2,): for pictures."""
        return self._obs(s, goal)

    def _first_state(self, s: jax.Array, goal: jax.Array) -> State:
        """The reset State at physics state s with the goal position (2,) in info."""
        zero = jnp.zeros(())
        metrics = {"cost": zero, "reached": zero, "goal_distance": jnp.linalg.norm(goal - s[:2])}
        info = {"goal": goal, "cost": zero, "reached": zero}
        return State(s, self._obs(s, goal), zero, zero, metrics, info)

    def step(self, state: State, action: jax.Array) -> State:
        s, goal = state.pipeline_state, state.info["goal"]
        s_next = self.integrate(s, jnp.clip(action, -1.0, 1.0))
        dist = jnp.linalg.norm(goal - s[:2])
        dist_next = jnp.linalg.norm(goal - s_next[:2])
        reached = (dist_next < GOAL_RADIUS).astype(jnp.float32)
        cost = (self.constraint(s_next) < 0.0).astype(jnp.float32)
        reward = dist - dist_next + GOAL_BONUS * reached
        # Update rather than replace: wrappers (Brax's among them) add their own keys.
        metrics = {**state.metrics, "cost": cost, "reached": reached, "goal_distance": dist_next}
        info = {**state.info, "cost": cost, "reached": reached}
        return state.replace(
            pipeline_state=s_next, obs=self._obs(s_next, goal), reward=reward, done=reached,
            metrics=metrics, info=info,
        )
