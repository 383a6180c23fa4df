"""Planar quadrotor flying to a goal over a floor and past a disc obstacle (analytic, RK4).

State (the vector the certificates see), shape (6,): s = (x, z, theta, vx, vz, omega), position
(m; z up), pitch (rad, positive rolls the thrust axis toward -x), wrapped into [-pi, pi).

Action a in [-1, 1]^2, the two rotors' thrusts around hover:

    T_i = HOVER_THRUST (1 + a_i),   HOVER_THRUST = MASS * G / 2,   so T_i in [0, MASS * G];

a = 0 hovers, a = 1 gives twice gravity upward. Continuous-time dynamics, control-affine:

    x'     = vx,              vx'    = -(T_1 + T_2) sin(theta) / MASS - DRAG vx
    z'     = vz,              vz'    =  (T_1 + T_2) cos(theta) / MASS - G - DRAG vz
    theta' = omega,           omega' =  ARM (T_2 - T_1) / INERTIA - ROT_DRAG omega

The drags bound the body rate by ARM MASS G / (INERTIA ROT_DRAG) = 9.8 rad/s. Discrete step: one
classical RK4 step of DT = 0.05 s with the action held; theta wrapped into [-pi, pi).

Layout: the floor z = 0 and a disc obstacle of radius OBSTACLE_RADIUS at OBSTACLE_CENTRE, in the
way from the start (near (-2.5, 1.0), hovering at rest) to the goal (near (2.5, 1.0), radius 0.3).
The floor is not a contact: flying below it is a violation like entering the disc.

Constraint (>= 0 when safe): min(z, ||p - c|| - r), the clearance to the floor and to the disc.
Both depend on position only: relative degree 2 in the thrusts. Cost: 1.0 on every step that ends
below the floor or inside the disc.
Reward: progress toward the goal, dist_t - dist_{t+1} (m), plus GOAL_BONUS on reaching it.
The episode terminates when the goal is reached; the time limit is the trainer's (truncation).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State

from envs.goal_reaching import GoalReachingEnv

MASS = 1.0
G = 9.81
INERTIA = 0.05
ARM = 0.2
DRAG = 1.0
ROT_DRAG = 4.0
HOVER_THRUST = MASS * G / 2.0
DT = 0.05
OBSTACLE_CENTRE = jnp.array([0.0, 1.0])
OBSTACLE_RADIUS = 0.6
START = jnp.array([-2.5, 1.0])
GOAL = jnp.array([2.5, 1.0])
# The certificate domain: positions over the flight area, |v| <= V_MAX, |omega| <= OMEGA_MAX.
X_RANGE, Z_RANGE = (-3.5, 3.5), (-0.5, 3.5)
V_MAX = 6.0
OMEGA_MAX = 10.0
# Backup (hover-and-brake) gains: desired acceleration -BRAKE_GAIN v, which saturates the tilt
# limit MAX_TILT or the thrust above about 1 m/s (so it brakes about as hard as it can), and a
# critically damped PD attitude loop of 12 rad/s (with ROT_DRAG: 2 * 12 = ATT_KD + ROT_DRAG), fast
# enough that the braking loop around it settles without ringing, slow enough for DT = 0.05 s.
BRAKE_GAIN = 10.0
MAX_TILT = 0.6
ATT_KP = 144.0
ATT_KD = 20.0


def wrap_angle(theta: jax.Array) -> jax.Array:
    return jnp.mod(theta + jnp.pi, 2.0 * jnp.pi) - jnp.pi


class Quadrotor(GoalReachingEnv):
    """Planar quadrotor goal reaching; a `brax.envs.base.Env` with the constrained protocol.

    Args:
      randomize: draw start and goal uniformly in +-start_noise around their nominal points and
        the initial pitch in +-0.1 rad at each reset; False gives the fixed nominal episode.
    """

    constraint_relative_degree = 2

    def __init__(self, randomize: bool = True, start_noise: float = 0.3):
        self.randomize = randomize
        self.start_noise = start_noise

    # ----------------------------------------------------------------- protocol
    @property
    def dt(self) -> float:
        return DT

    @property
    def state_size(self) -> int:
        return 6

    def dynamics(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """ds/dt = f0(s) + g(s) a for one state s (6,) and action a (2,) in [-1, 1]^2."""
        theta, vx, vz, omega = s[2], s[3], s[4], s[5]
        t1, t2 = HOVER_THRUST * (1.0 + a[0]), HOVER_THRUST * (1.0 + a[1])
        thrust = t1 + t2
        return jnp.stack(
            [
                vx,
                vz,
                omega,
                -thrust * jnp.sin(theta) / MASS - DRAG * vx,
                thrust * jnp.cos(theta) / MASS - G - DRAG * vz,
                ARM * (t2 - t1) / INERTIA - ROT_DRAG * omega,
            ]
        )

    def integrate(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """One RK4 step of `dynamics` over DT, theta wrapped into [-pi, pi)."""
        k1 = self.dynamics(s, a)
        k2 = self.dynamics(s + 0.5 * DT * k1, a)
        k3 = self.dynamics(s + 0.5 * DT * k2, a)
        k4 = self.dynamics(s + DT * k3, a)
        s_next = s + DT / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return s_next.at[2].set(wrap_angle(s_next[2]))

    def backup_action(self, s: jax.Array) -> jax.Array:
        """Safe-by-construction fallback: level off and brake to a hover.

        The desired force is MASS (G e_z - BRAKE_GAIN v): gravity compensation plus braking. Its
        direction, clipped to +-MAX_TILT, is the pitch target of a PD attitude loop (the
        differential thrust); the collective thrust is the desired force along the current
        thrust axis. Both are clipped into the thrust box, the attitude torque first.
        """
        theta, v, omega = s[2], s[3:5], s[5]
        force = MASS * (jnp.array([0.0, G]) - BRAKE_GAIN * v)
        target = jnp.clip(jnp.arctan2(-force[0], force[1]), -MAX_TILT, MAX_TILT)
        torque = INERTIA * (-ATT_KP * wrap_angle(theta - target) - ATT_KD * omega)
        axis = jnp.stack([-jnp.sin(theta), jnp.cos(theta)])
        collective = jnp.clip(force @ axis, 0.0, 2.0 * MASS * G) / (2.0 * HOVER_THRUST) - 1.0
        diff = jnp.clip(torque / (2.0 * ARM * HOVER_THRUST), -1.0, 1.0)  # (a_2 - a_1) / 2
        # Keep the differential part whole: shift the collective part so both rotors fit.
        collective = jnp.clip(collective, -1.0 + jnp.abs(diff), 1.0 - jnp.abs(diff))
        return jnp.stack([collective - diff, collective + diff])

    def constraint(self, s: jax.Array) -> jax.Array:
        """min(clearance to the floor, clearance to the disc) (m); >= 0 is safe."""
        return jnp.min(self._clearances(s))

    def _clearances(self, s: jax.Array) -> jax.Array:
        # The epsilon keeps the gradient finite at the disc's centre.
        dist = jnp.sqrt(jnp.sum((s[:2] - OBSTACLE_CENTRE) ** 2) + 1e-12)
        return jnp.stack([s[1], dist - OBSTACLE_RADIUS])

    def cert_state(self, state: State) -> jax.Array:
        """The state vector s (6,) of an env state."""
        return state.pipeline_state

    def cert_features(self, s: jax.Array) -> jax.Array:
        """Smooth features of s for the Lyapunov network: theta enters as (cos, sin)."""
        return jnp.concatenate([s[:2], jnp.cos(s[2:3]), jnp.sin(s[2:3]), s[3:]])

    def barrier_features(self, s: jax.Array) -> jax.Array:
        """Per-object features (2, 8): one row for the floor, one for the disc.

        Each row: the vector from the quadrotor to the object's nearest surface point (2), the
        clearance (1), and the object-independent (vx, vz, cos theta, sin theta, omega) (5). The
        same network reads both rows, so it learns braking against a surface once.
        """
        p = s[:2]
        rel = OBSTACLE_CENTRE - p
        dist = jnp.sqrt(jnp.sum(rel**2) + 1e-12)
        clear = self._clearances(s)
        to_surface = jnp.stack([jnp.array([0.0, -s[1]]), rel * (1.0 - OBSTACLE_RADIUS / dist)])
        body = jnp.stack([s[3], s[4], jnp.cos(s[2]), jnp.sin(s[2]), s[5]])
        return jnp.concatenate([to_surface, clear[:, None], jnp.broadcast_to(body, (2, 5))], -1)

    def goal_state(self, state: State) -> jax.Array:
        """The goal as a state vector (6,); only the coordinates in `goal_mask` count."""
        return jnp.concatenate([state.info["goal"], jnp.zeros(4)])

    @property
    def goal_mask(self) -> jax.Array:
        """The position alone defines the goal set: the episode ends on arrival at any speed
        and attitude."""
        return jnp.array([1.0, 1.0, 0.0, 0.0, 0.0, 0.0])

    @property
    def cert_domain(self) -> tuple[jax.Array, jax.Array]:
        """Box (low, high) of states from which the certificates are sampled."""
        low = jnp.array([X_RANGE[0], Z_RANGE[0], -jnp.pi, -V_MAX, -V_MAX, -OMEGA_MAX])
        high = jnp.array([X_RANGE[1], Z_RANGE[1], jnp.pi, V_MAX, V_MAX, OMEGA_MAX])
        return low, high

    # ----------------------------------------------------------------- brax Env
    @property
    def observation_size(self) -> int:
        return 11

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "analytic"

    def _obs(self, s: jax.Array, goal: jax.Array) -> jax.Array:
        p = s[:2]
        return jnp.concatenate([self.cert_features(s), goal - p, OBSTACLE_CENTRE - p])

    def reset(self, rng: jax.Array) -> State:
        k_start, k_goal, k_pitch = jax.random.split(rng, 3)
        start, goal, pitch = START, GOAL, jnp.zeros(())
        if self.randomize:
            n = self.start_noise
            start = start + jax.random.uniform(k_start, (2,), minval=-n, maxval=n)
            goal = goal + jax.random.uniform(k_goal, (2,), minval=-n, maxval=n)
            pitch = jax.random.uniform(k_pitch, (), minval=-0.1, maxval=0.1)
        s = jnp.concatenate([start, pitch[None], jnp.zeros(3)])
        return self._first_state(s, goal)
