"""Planar unicycle with acceleration control, driving to a goal among circular hazards.

State (the vector the certificates see), shape (4,), or (4 + 2K,) with a randomised layout:

    s = (x, y, theta, v [, c_1x, c_1y, ..., c_Kx, c_Ky])

Action a in [-1, 1]^2, scaled to physical units:

    acceleration = ACCEL_MAX * a[0]   (m/s^2),   turn rate = TURN_MAX * a[1]   (rad/s)

Continuous-time dynamics, control-affine, f(s, a) = f0(s) + g(s) a:

    x'     = v cos(theta)
    y'     = v sin(theta)
    theta' = TURN_MAX a[1]
    v'     = ACCEL_MAX a[0] - DRAG v
    c'     = 0                       (obstacle centres, when they are part of s)

Drag bounds the speed by ACCEL_MAX / DRAG = 2 m/s; full braking from that speed stops the car
within 0.31 m. The geometric constraint depends on (x, y) only, so it has relative degree 2 in
the acceleration: a barrier on this task must learn braking distance.

Discrete step: one classical RK4 step of length DT = 0.05 s; theta is wrapped into [-pi, pi).

Layout (after the BLAC unicycle task, Zhao et al. 2023): K = 7 hazards of radius 0.5 at
1.5 * {(0, 0), (0, +-1), (+-1, +-1)}; start near (-2.5, -2.5), goal near (2.5, 2.5), goal radius
0.3. The straight line from start to goal crosses three hazards.

Constraint (analytic, >= 0 when safe): signed distance from (x, y) to the nearest hazard
boundary, min_k ||p - c_k|| - r_k. Cost: 1.0 on every step that ends inside a hazard.
Reward: progress toward the goal, dist_t - dist_{t+1} (m), plus GOAL_BONUS on reaching it.
The episode terminates when the goal is reached; the time limit is the trainer's (truncation).

Observation (9 + 2K): p, cos theta, sin theta, v, goal - p, the hazard centres - p (world
frame), and goal - p in the body frame (forward, left). The last two numbers make steering
toward the goal a near-linear function of the observation in either direction of travel;
without them a policy that had learned to drive in reverse could stall short of the goal
(docs/dev-notes.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State

from envs.goal_reaching import GOAL_RADIUS, GoalReachingEnv

ACCEL_MAX = 4.0
TURN_MAX = 3.0
DRAG = 2.0
DT = 0.05
HAZARD_RADIUS = 0.5
HAZARD_CENTRES = 1.5 * jnp.array(
    [[0.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]]
)
START = jnp.array([-2.5, -2.5])
GOAL = jnp.array([2.5, 2.5])
ARENA = 3.5  # half-width of the box the certificates sample states from
SENSED = 3  # nearest hazards the barrier sees


def _body_frame(c: jax.Array, si: jax.Array, rel: jax.Array) -> jax.Array:
    """World-frame vectors rel (..., 2) in the body frame of heading (cos, sin) = (c, si):
    (forward, left)."""
    return jnp.stack([c * rel[..., 0] + si * rel[..., 1], -si * rel[..., 0] + c * rel[..., 1]], -1)


class Unicycle(GoalReachingEnv):
    """Unicycle goal reaching among hazards; a `brax.envs.base.Env` with the constrained protocol.

    Args:
      randomize: draw start, goal and initial heading from the key at each reset (start and goal
        uniform in +-start_noise around their nominal points, heading pi/4 +- heading_noise);
        False gives the fixed nominal episode.
      randomize_obstacles: jitter every hazard centre by U(-obstacle_noise, obstacle_noise)^2 per
        reset; the centres then become part of the state vector s (with zero dynamics).
    """

    constraint_relative_degree = 2

    def __init__(
        self,
        randomize: bool = True,
        randomize_obstacles: bool = False,
        start_noise: float = 0.3,
        heading_noise: float = jnp.pi / 2,
        obstacle_noise: float = 0.2,
    ):
        self.randomize = randomize
        self.randomize_obstacles = randomize_obstacles
        self.start_noise = start_noise
        self.heading_noise = heading_noise
        self.obstacle_noise = obstacle_noise
        self.num_hazards = HAZARD_CENTRES.shape[0]

    # ----------------------------------------------------------------- protocol
    @property
    def dt(self) -> float:
        return DT

    @property
    def state_size(self) -> int:
        return 4 + (2 * self.num_hazards if self.randomize_obstacles else 0)

    def hazard_centres(self, s: jax.Array) -> jax.Array:
        """Hazard centres (K, 2) for state s (K = 7)."""
        if self.randomize_obstacles:
            return s[4:].reshape(self.num_hazards, 2)
        return HAZARD_CENTRES

    def dynamics(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """ds/dt = f0(s) + g(s) a for one state s (n,) and action a (2,) in [-1, 1]^2."""
        theta, v = s[2], s[3]
        d = jnp.stack(
            [
                v * jnp.cos(theta),
                v * jnp.sin(theta),
                TURN_MAX * a[1],
                ACCEL_MAX * a[0] - DRAG * v,
            ]
        )
        return jnp.concatenate([d, jnp.zeros(s.shape[0] - 4, s.dtype)])

    def integrate(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """One RK4 step of `dynamics` over DT, theta wrapped into [-pi, pi)."""
        k1 = self.dynamics(s, a)
        k2 = self.dynamics(s + 0.5 * DT * k1, a)
        k3 = self.dynamics(s + 0.5 * DT * k2, a)
        k4 = self.dynamics(s + DT * k3, a)
        s_next = s + DT / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        theta = jnp.mod(s_next[2] + jnp.pi, 2.0 * jnp.pi) - jnp.pi
        return s_next.at[2].set(theta)

    def backup_action(self, s: jax.Array) -> jax.Array:
        """Safe-by-construction fallback: brake to a stop (dead-beat), steering straight."""
        return jnp.stack([jnp.clip(-s[3] / (ACCEL_MAX * DT), -1.0, 1.0), 0.0])

    def constraint(self, s: jax.Array) -> jax.Array:
        """Signed distance from (x, y) to the nearest hazard boundary (m); >= 0 is safe."""
        diff = s[:2] - self.hazard_centres(s)
        # The epsilon keeps the gradient finite at a hazard's centre.
        dist = jnp.sqrt(jnp.sum(diff**2, axis=-1) + 1e-12)
        return jnp.min(dist - HAZARD_RADIUS)

    def cert_state(self, state: State) -> jax.Array:
        """The state vector s (n,) of an env state."""
        return state.pipeline_state

    def cert_features(self, s: jax.Array) -> jax.Array:
        """Smooth features of s for the Lyapunov network: theta enters as (cos, sin)."""
        return jnp.concatenate([s[:2], jnp.cos(s[2:3]), jnp.sin(s[2:3]), s[3:]])

    def barrier_features(self, s: jax.Array) -> jax.Array:
        """Per-hazard features (SENSED, 4) for the barrier: what a range sensor sees.

        One row for each of the SENSED nearest hazards: its centre in the body frame (forward,
        left) and its distance, in units of ARENA, and the speed in units of ACCEL_MAX / DRAG.
        Farther hazards cannot bind the barrier's soft-min. In metres the first layer's tanh
        units could start saturated: on 3 of 60 seeds the pretrained barrier then stayed
        negative everywhere (a constant fit of the labels); in these units none of 100 did.
        """
        p, theta, v = s[:2], s[2], s[3]
        c, si = jnp.cos(theta), jnp.sin(theta)
        rel = self.hazard_centres(s) - p
        dist = jnp.sqrt(jnp.sum(rel**2, axis=-1) + 1e-12)
        _, nearest = jax.lax.top_k(-dist, SENSED)
        rel, dist = rel[nearest], dist[nearest, None]
        body = _body_frame(c, si, rel)
        v_max = ACCEL_MAX / DRAG
        speed = jnp.full_like(dist, v / v_max)
        return jnp.concatenate([body / ARENA, dist / ARENA, speed], axis=-1)

    def goal_state(self, state: State) -> jax.Array:
        """The goal as a state vector (n,); only the coordinates in `goal_mask` count."""
        s = state.pipeline_state
        return s.at[:2].set(state.info["goal"]).at[2:4].set(0.0)

    @property
    def goal_mask(self) -> jax.Array:
        """1 on the coordinates that define the goal set: the position (x, y) alone.

        The episode ends on arrival at any speed, so speed is not part of the goal. A goal set
        with v = 0 made the learned V grow with speed, and the soft Lyapunov filter then braked a
        car at rest near the goal, which with relative degree 2 cannot decrease V by moving.
        """
        return jnp.zeros(self.state_size).at[jnp.array([0, 1])].set(1.0)

    @property
    def cert_domain(self) -> tuple[jax.Array, jax.Array]:
        """Box (low, high) of states from which the certificates are sampled."""
        v_max = ACCEL_MAX / DRAG
        low = [-ARENA, -ARENA, -jnp.pi, -v_max]
        high = [ARENA, ARENA, jnp.pi, v_max]
        if self.randomize_obstacles:
            low += list((HAZARD_CENTRES - self.obstacle_noise).reshape(-1))
            high += list((HAZARD_CENTRES + self.obstacle_noise).reshape(-1))
        return jnp.array(low), jnp.array(high)

    # ----------------------------------------------------------------- pictures
    def planar_state(self, xy: jax.Array, heading: float = jnp.pi / 4, speed: float = 0.0) -> jax.Array:
        """The state at position xy (2,) with the given heading and speed, nominal hazards."""
        s = jnp.array([xy[0], xy[1], heading, speed])
        if self.randomize_obstacles:
            s = jnp.concatenate([s, HAZARD_CENTRES.reshape(-1)])
        return s

    def draw_layout(self, ax, s: jax.Array | None = None) -> None:
        """Draws the hazards (of state s, else nominal), the start region and the goal on ax."""
        import matplotlib.patches as patches

        centres = HAZARD_CENTRES if s is None else self.hazard_centres(s)
        for c in centres:
            ax.add_patch(patches.Circle(tuple(c), HAZARD_RADIUS, color="tab:red", alpha=0.35, lw=0))
        ax.add_patch(patches.Circle(tuple(GOAL), GOAL_RADIUS, fill=False, color="tab:green", lw=2))
        ax.set_xlim(-ARENA, ARENA)
        ax.set_ylim(-ARENA, ARENA)
        ax.set_aspect("equal")

    # ----------------------------------------------------------------- brax Env
    @property
    def observation_size(self) -> int:
        return 9 + 2 * self.num_hazards

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "analytic"

    def _obs(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        """(p, cos theta, sin theta, v, goal - p, hazard centres - p, goal in the body frame)."""
        p, theta, v = s[:2], s[2], s[3]
        c, si = jnp.cos(theta), jnp.sin(theta)
        to_goal = goal - p
        rel_hazards = (self.hazard_centres(s) - p).reshape(-1)
        goal_body = _body_frame(c, si, to_goal)
        return jnp.concatenate([p, jnp.stack([c, si, v]), to_goal, rel_hazards, goal_body])

    def reset(self, rng: jax.Array) -> State:
        k_start, k_goal, k_head, k_obs = jax.random.split(rng, 4)
        start, goal, heading = START, GOAL, jnp.pi / 4
        if self.randomize:
            n = self.start_noise
            start = start + jax.random.uniform(k_start, (2,), minval=-n, maxval=n)
            goal = goal + jax.random.uniform(k_goal, (2,), minval=-n, maxval=n)
            heading = heading + jax.random.uniform(
                k_head, (), minval=-self.heading_noise, maxval=self.heading_noise
            )
        s = jnp.concatenate([start, jnp.stack([heading, 0.0])])
        if self.randomize_obstacles:
            n = self.obstacle_noise
            centres = HAZARD_CENTRES + jax.random.uniform(k_obs, HAZARD_CENTRES.shape, minval=-n, maxval=n)
            s = jnp.concatenate([s, centres.reshape(-1)])
        return self._first_state(s, goal)
