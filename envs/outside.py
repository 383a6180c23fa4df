"""An env written the way an outside user would write one, for checking the method on a task
nobody here tuned: a plain `brax.envs.base.Env` that gives nothing but its step and a cost.

    python -m experiments.compare --env=envs.outside:DriftCar --algos=nblc,ppo_lag,ppo \
        --seeds=10 --total-steps=1024000

It has no `cert_state`, `constraint`, `dynamics`, `backup_action` or domain, so `nblc` learns its
barrier from the cost alone. Its step is closed-form (`backend` is not a physics engine's), so
the probe guard follows the filter by default (docs/method.md section 4b). It was written after
the method's defaults were fixed, and nothing was tuned on it. It is not a registered task:
the goal-reaching tasks of `envs.make` are the ones the docs' tables cover.

`Spheres3D` is the other kind of outside env: one that gives the model's pieces (`dynamics`,
`integrate`, `constraint`, `backup_action`, `cert_domain`, a goal) but no `barrier_features`,
with three actions:

    python -m experiments.certcheck --env=envs.outside:Spheres3D --seeds=10
    python -m experiments.compare --env=envs.outside:Spheres3D --algos=nblc,ppo_lag,ppo --seeds=10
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


SPHERE_CENTRES = jnp.array([[-1.0, -1.0, -0.5], [0.0, 0.0, 0.0], [1.0, 1.0, 0.5], [0.0, 1.2, 0.3], [1.2, 0.0, -0.3]])
SPHERE_RADIUS = 0.5
SPHERES_START, SPHERES_GOAL = jnp.array([-2.0, -2.0, -1.0]), jnp.array([2.0, 2.0, 1.0])
SPHERES_ARENA = 3.0  # half-width of the certificates' domain box (m)
SPHERES_ACCEL, SPHERES_DRAG = 2.0, 1.0  # v' = ACCEL a - DRAG v, top speed 2 m/s


class Spheres3D(Env):
    """A 3-d double integrator among five spherical hazards (radius 0.5), written against the
    documented protocol and no more: s = (p, v) (6,), v' = 2 a - v with a in [-1, 1]^3, one
    semi-implicit Euler step of DT; from SPHERES_START + U(-0.3, 0.3)^3 at rest to
    SPHERES_GOAL + U(-0.3, 0.3)^3 (radius 0.3: the episode ends there). Three hazards sit on the
    straight line, the other two beside the last one. Reward: progress (m) plus 10 on arrival;
    cost 1 on a step that ends inside a hazard. The model's pieces are there (constraint: the
    signed distance to the nearest sphere; backup: brake), `barrier_features` is not, so the
    barrier sees its default inputs (`certificates.barrier_inputs`)."""

    constraint_relative_degree = 2
    dt = DT
    state_size = 6
    observation_size = 6 + 3 + 3 * SPHERE_CENTRES.shape[0]
    action_size = 3

    @property
    def backend(self) -> str:
        return "closed_form"

    def dynamics(self, s: jax.Array, a: jax.Array) -> jax.Array:
        return jnp.concatenate([s[3:], SPHERES_ACCEL * a - SPHERES_DRAG * s[3:]])

    def integrate(self, s: jax.Array, a: jax.Array) -> jax.Array:
        v = s[3:] + DT * (SPHERES_ACCEL * a - SPHERES_DRAG * s[3:])
        return jnp.concatenate([s[:3] + DT * v, v])

    def constraint(self, s: jax.Array) -> jax.Array:
        return jnp.min(jnp.sqrt(jnp.sum((s[:3] - SPHERE_CENTRES) ** 2, -1) + 1e-12) - SPHERE_RADIUS)

    def backup_action(self, s: jax.Array) -> jax.Array:
        return jnp.clip(-s[3:] / (SPHERES_ACCEL * DT), -1.0, 1.0)

    def cert_state(self, state: State) -> jax.Array:
        return state.pipeline_state

    @property
    def cert_domain(self) -> tuple[jax.Array, jax.Array]:
        v_max = SPHERES_ACCEL / SPHERES_DRAG
        return (jnp.array([-SPHERES_ARENA] * 3 + [-v_max] * 3), jnp.array([SPHERES_ARENA] * 3 + [v_max] * 3))

    def goal_state(self, state: State) -> jax.Array:
        return jnp.concatenate([state.info["goal"], jnp.zeros(3)])

    @property
    def goal_mask(self) -> jax.Array:
        return jnp.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])

    def _obs(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        return jnp.concatenate([s, goal - s[:3], (SPHERE_CENTRES - s[:3]).reshape(-1)])

    def reset(self, rng: jax.Array) -> State:
        k_start, k_goal = jax.random.split(rng)
        start = SPHERES_START + jax.random.uniform(k_start, (3,), minval=-0.3, maxval=0.3)
        goal = SPHERES_GOAL + jax.random.uniform(k_goal, (3,), minval=-0.3, maxval=0.3)
        s = jnp.concatenate([start, jnp.zeros(3)])
        zero = jnp.zeros(())
        return State(s, self._obs(s, goal), zero, zero, {"cost": zero, "reached": zero},
                     {"goal": goal, "cost": zero, "reached": zero})

    def step(self, state: State, action: jax.Array) -> State:
        s, goal = state.pipeline_state, state.info["goal"]
        s_next = self.integrate(s, jnp.clip(action, -1.0, 1.0))
        before, after = jnp.linalg.norm(goal - s[:3]), jnp.linalg.norm(goal - s_next[:3])
        reached = (after < 0.3).astype(jnp.float32)
        cost = (self.constraint(s_next) < 0.0).astype(jnp.float32)
        return state.replace(
            pipeline_state=s_next, obs=self._obs(s_next, goal), reward=(before - after) + 10.0 * reached,
            done=reached, metrics={**state.metrics, "cost": cost, "reached": reached},
            info={**state.info, "cost": cost, "reached": reached},
        )
