"""Point mass on a plane driving to a goal among circular hazards, a MuJoCo model stepped by MJX.

State (the vector the certificates see), shape (4,): s = (qpos, qvel) = (x, y, vx, vy).

Action a in [-1, 1]^2, the two motors' ctrl; each motor has gear FORCE_MAX, so the force on the
mass is FORCE_MAX * a (N).

Model (MJCF below): a sphere of mass MASS on two slide joints (x, y), each with viscous damping
DAMPING; gravity is along -z, which no joint can move, so it does nothing. No geom collides and
contacts are off: the dynamics are those of a damped point mass,

    x'' = (FORCE_MAX a[0] - DAMPING x') / MASS,   y'' = (FORCE_MAX a[1] - DAMPING y') / MASS,

but `dynamics` takes them from MuJoCo: f(s, a) = (qvel, qacc), qacc from mjx.forward (see
envs/mjx_system.py). Each speed component is bounded by FORCE_MAX / DAMPING = 2 m/s; full
braking along an axis from 2 m/s stops the mass within 0.31 m. The constraint depends on (x, y)
only: relative degree 2 in the force.

Discrete step: N_SUBSTEPS = 2 MuJoCo steps (mjx.step, semi-implicit Euler: velocity, then
position; the damping explicit) of TIMESTEP = 0.025 s, DT = 0.05 s, with the action held.

Layout: K = 5 hazards of radius 0.5 at 1.2 * {(0, 0), (+-1, +-1)} (the five of a die); start
near (-2.5, -2.5) at rest, goal near (2.5, 2.5), goal radius 0.3. The straight line from start
to goal crosses three hazards; the gaps between the centre hazard and the others are 0.7 m.

Constraint (>= 0 when safe): signed distance from (x, y) to the nearest hazard boundary,
min_k ||p - c_k|| - r. Cost: 1.0 on every step that ends inside a hazard.
Reward: progress toward the goal, dist_t - dist_{t+1} (m), plus GOAL_BONUS on reaching it.
The episode terminates when the goal is reached; the time limit is the trainer's (truncation).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State

from envs.goal_reaching import GOAL_RADIUS, GoalReachingEnv
from envs.mjx_system import MjxSystem, MjxTask

MASS = 1.0
DAMPING = 2.0
FORCE_MAX = 4.0
TIMESTEP = 0.025
N_SUBSTEPS = 2
DT = TIMESTEP * N_SUBSTEPS
HAZARD_RADIUS = 0.5
HAZARD_CENTRES = 1.2 * jnp.array([[0.0, 0.0], [1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
START = jnp.array([-2.5, -2.5])
GOAL = jnp.array([2.5, 2.5])
ARENA = 3.5  # half-width of the box the certificates sample positions from
V_MAX = FORCE_MAX / DAMPING


def _hazard_geoms() -> str:
    return "\n".join(
        f'    <geom type="cylinder" pos="{x} {y} 0" size="{HAZARD_RADIUS} 0.05" rgba="1 0.3 0.3 1"/>'
        for x, y in HAZARD_CENTRES.tolist()
    )


XML = f"""
<mujoco model="point_mass">
  <option timestep="{TIMESTEP}" integrator="Euler" jacobian="sparse">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom type="plane" size="{ARENA} {ARENA} 0.1" rgba="0.8 0.8 0.8 1"/>
{_hazard_geoms()}
    <body name="mass" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0" damping="{DAMPING}"/>
      <joint name="y" type="slide" axis="0 1 0" damping="{DAMPING}"/>
      <geom type="sphere" size="0.1" mass="{MASS}" rgba="0.2 0.4 1 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="{FORCE_MAX}" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="y" gear="{FORCE_MAX}" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


class PointMass(MjxTask, GoalReachingEnv):
    """Point-mass goal reaching among hazards through MJX; a Brax Env with the constrained protocol.

    Args:
      randomize: draw start and goal uniformly in +-start_noise around their nominal points at
        each reset; False gives the fixed nominal episode.
    """

    constraint_relative_degree = 2

    def __init__(self, randomize: bool = True, start_noise: float = 0.3):
        self.randomize = randomize
        self.start_noise = start_noise
        self.system = MjxSystem(XML, N_SUBSTEPS)
        self.num_hazards = HAZARD_CENTRES.shape[0]

    # ----------------------------------------------------------------- protocol
    def backup_action(self, s: jax.Array) -> jax.Array:
        """Safe-by-construction fallback: brake to a stop along the line of motion.

        The dead-beat action of the damped mass in continuous time, v(DT) = 0: with
        k = DAMPING DT / MASS, a = -DAMPING v / (FORCE_MAX (e^k - 1)); scaled down as a whole (not
        clipped per axis) to fit the box, so the mass stops on its current ray.
        """
        a = -s[2:] * DAMPING / (FORCE_MAX * jnp.expm1(DAMPING * DT / MASS))
        return a / jnp.maximum(1.0, jnp.max(jnp.abs(a)))

    def constraint(self, s: jax.Array) -> jax.Array:
        """Signed distance from (x, y) to the nearest hazard boundary (m); >= 0 is safe."""
        return jnp.min(self._hazard_distance(s) - HAZARD_RADIUS)

    def _hazard_distance(self, s: jax.Array) -> jax.Array:
        # The epsilon keeps the gradient finite at a hazard's centre.
        return jnp.sqrt(jnp.sum((s[:2] - HAZARD_CENTRES) ** 2, axis=-1) + 1e-12)

    def cert_state(self, state: State) -> jax.Array:
        """The state vector s (4,) of an env state."""
        return state.pipeline_state

    def barrier_features(self, s: jax.Array) -> jax.Array:
        """Per-hazard features (K, 5): hazard centre relative to the mass, clearance, velocity."""
        rel = HAZARD_CENTRES - s[:2]
        clearance = self._hazard_distance(s)[:, None] - HAZARD_RADIUS
        v = jnp.broadcast_to(s[2:], rel.shape)
        return jnp.concatenate([rel, clearance, v], axis=-1)

    def goal_state(self, state: State) -> jax.Array:
        """The goal as a state vector (4,); only the coordinates in `goal_mask` count."""
        return jnp.concatenate([state.info["goal"], jnp.zeros(2)])

    @property
    def goal_mask(self) -> jax.Array:
        """The position alone defines the goal set: the episode ends on arrival at any speed
        (as on the unicycle, a goal set with v = 0 would have the Lyapunov filter brake)."""
        return jnp.array([1.0, 1.0, 0.0, 0.0])

    @property
    def cert_domain(self) -> tuple[jax.Array, jax.Array]:
        """Box (low, high) of states from which the certificates are sampled."""
        high = jnp.array([ARENA, ARENA, V_MAX, V_MAX])
        return -high, high

    def planar_state(self, xy: jax.Array, heading: float = jnp.pi / 4, speed: float = 0.0) -> jax.Array:
        """The state at position xy (2,) moving at `speed` along `heading` (for drawings)."""
        return jnp.array([xy[0], xy[1], speed * jnp.cos(heading), speed * jnp.sin(heading)])

    def draw_layout(self, ax, s: jax.Array | None = None) -> None:
        """Draws the hazards, the nominal start and the goal region on ax."""
        import matplotlib.patches as patches

        for c in HAZARD_CENTRES.tolist():
            ax.add_patch(patches.Circle(tuple(c), HAZARD_RADIUS, color="tab:red", alpha=0.35, lw=0))
        ax.add_patch(patches.Circle(tuple(GOAL.tolist()), GOAL_RADIUS, fill=False, color="tab:green", lw=2))
        ax.set_xlim(-ARENA, ARENA)
        ax.set_ylim(-ARENA, ARENA)
        ax.set_aspect("equal")

    # ----------------------------------------------------------------- brax Env
    @property
    def observation_size(self) -> int:
        return 4 + 2 * self.num_hazards

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "mjx"

    def _obs(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        """(v, goal - p, c_k - p): relative positions only. With p itself in the observation
        PPO got stuck in some seeds (a policy at rest halfway), after early episodes had
        driven the mass far off and stretched the normaliser's position statistics."""
        p = s[:2]
        return jnp.concatenate([s[2:], goal - p, (HAZARD_CENTRES - p).reshape(-1)])

    def reset(self, rng: jax.Array) -> State:
        k_start, k_goal = jax.random.split(rng)
        start, goal = START, GOAL
        if self.randomize:
            n = self.start_noise
            start = start + jax.random.uniform(k_start, (2,), minval=-n, maxval=n)
            goal = goal + jax.random.uniform(k_goal, (2,), minval=-n, maxval=n)
        s = jnp.concatenate([start, jnp.zeros(2)])
        return self._first_state(s, goal)
