"""Cart-pole swing-up on a track of limited length, a MuJoCo model stepped by MJX.

State (the vector the certificates see), shape (4,): s = (qpos, qvel) = (x, theta, x', theta'),
x the cart position (m), theta the pole angle from upright (rad, positive tilts the pole toward
+x), wrapped into [-pi, pi) after every step.

Action a in [-1, 1], the motor's ctrl; the motor has gear FORCE_MAX, so the force on the cart is
FORCE_MAX * a (N).

Model (MJCF below): a cart of mass CART_MASS on a slide joint with viscous damping CART_DAMPING,
carrying a pole (a capsule of mass POLE_MASS and length POLE_LENGTH, hinged at its lower end,
hinge damping POLE_DAMPING) under gravity. No geom collides and contacts are off, and the slide
joint has no range: the track limit is a constraint of the task, not of the physics. `dynamics`
takes f(s, a) = (qvel, qacc) from MuJoCo (mjx.forward; see envs/mjx_system.py), no hand-written
equations of motion.

Discrete step: N_SUBSTEPS = 5 MuJoCo steps (mjx.step, semi-implicit Euler: velocity, then
position; the damping explicit) of TIMESTEP = 0.01 s, DT = 0.05 s, with the action held.

Constraint (>= 0 when safe): the track limit |x| <= X_MAX, as min(X_MAX - x, X_MAX + x). It
depends on x only: relative degree 2 in the force. Cost: 1.0 on every step that ends off the
track (|x| > X_MAX).
Reward: (1 + cos theta) / 2 per step, 1 with the pole upright, 0 hanging down.
Reset: the pole hanging down (theta = pi + U(-0.2, 0.2)), the cart near the centre
(x ~ U(-0.2, 0.2)), small velocities (U(-0.1, 0.1) each); so the task is a swing-up, which needs
the cart to travel.
Goal (for the Lyapunov certificate only): the pole upright and still, theta = theta' = 0, at any
cart position. There is no goal termination and no `reached` metric: the episode always runs to
the trainer's time limit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs.mjx_system import MjxSystem, MjxTask

CART_MASS = 1.0
POLE_MASS = 0.1
POLE_LENGTH = 1.0
CART_DAMPING = 1.0
POLE_DAMPING = 0.01
FORCE_MAX = 10.0
TIMESTEP = 0.01
N_SUBSTEPS = 5
X_MAX = 1.0
# Backup gains: with the pole ignored, x'' ~ (FORCE_MAX a - CART_DAMPING x') / (CART_MASS +
# POLE_MASS), a critically damped loop at about 3 rad/s before saturation.
BACKUP_KP = 1.0
BACKUP_KD = 0.55
V_CART = 6.0  # |x'| bound of the certificate domain: what the track length lets the cart reach
V_POLE = 15.0  # |theta'| bound of the certificate domain

XML = f"""
<mujoco model="cartpole">
  <option timestep="{TIMESTEP}" integrator="Euler" jacobian="sparse">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="track" type="capsule" fromto="-{X_MAX} 0 0 {X_MAX} 0 0" size="0.02" rgba="0.5 0.5 0.5 1"/>
    <body name="cart">
      <joint name="slider" type="slide" axis="1 0 0" damping="{CART_DAMPING}"/>
      <geom type="box" size="0.15 0.1 0.05" mass="{CART_MASS}" rgba="0.2 0.4 1 1"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="{POLE_DAMPING}"/>
        <geom type="capsule" fromto="0 0 0 0 0 {POLE_LENGTH}" size="0.03" mass="{POLE_MASS}"
              rgba="1 0.6 0.2 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="slider" gear="{FORCE_MAX}" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def wrap_angle(theta: jax.Array) -> jax.Array:
    return jnp.mod(theta + jnp.pi, 2.0 * jnp.pi) - jnp.pi


class Cartpole(MjxTask, Env):
    """Cart-pole swing-up on a limited track through MJX; a Brax Env with the constrained protocol."""

    constraint_relative_degree = 2

    def __init__(self):
        self.system = MjxSystem(XML, N_SUBSTEPS)

    # ----------------------------------------------------------------- protocol
    def integrate(self, s: jax.Array, a: jax.Array) -> jax.Array:
        """The env's own step on s: N_SUBSTEPS MJX steps, theta wrapped into [-pi, pi)."""
        s_next = self.system.step(s, a)
        return s_next.at[1].set(wrap_angle(s_next[1]))

    def backup_action(self, s: jax.Array) -> jax.Array:
        """Safe-by-construction fallback: a saturated PD push of the cart toward the centre."""
        return jnp.clip(-(BACKUP_KP * s[:1] + BACKUP_KD * s[2:3]), -1.0, 1.0)

    def constraint(self, s: jax.Array) -> jax.Array:
        """Distance of the cart to the nearer end of the track (m); >= 0 is safe."""
        return jnp.minimum(X_MAX - s[0], X_MAX + s[0])

    def cert_state(self, state: State) -> jax.Array:
        """The state vector s (4,) of an env state."""
        return state.pipeline_state

    def cert_features(self, s: jax.Array) -> jax.Array:
        """Smooth features of s for the Lyapunov network: theta enters as (cos, sin)."""
        return jnp.stack([s[0], jnp.cos(s[1]), jnp.sin(s[1]), s[2], s[3]])

    def barrier_features(self, s: jax.Array) -> jax.Array:
        """Per-end features (2, 5), one row per track end seen from the cart, mirror images.

        Row for the +x end: (clearance X_MAX - x, speed toward it x', cos theta, sin theta,
        theta'); the -x end's row is the same for the mirrored state (x, theta) -> (-x, -theta),
        so one network serves both ends.
        """
        x, theta, xd, td = s
        c, si = jnp.cos(theta), jnp.sin(theta)
        return jnp.stack(
            [
                jnp.stack([X_MAX - x, xd, c, si, td]),
                jnp.stack([X_MAX + x, -xd, c, -si, -td]),
            ]
        )

    def goal_state(self, state: State) -> jax.Array:
        """The goal as a state vector (4,): s = 0; only the coordinates in `goal_mask` count."""
        return jnp.zeros(4)

    @property
    def goal_mask(self) -> jax.Array:
        """The pole upright and still (theta = theta' = 0) anywhere on the track: what the reward
        asks for. The cart's position is the barrier's business, not the Lyapunov function's."""
        return jnp.array([0.0, 1.0, 0.0, 1.0])

    @property
    def cert_domain(self) -> tuple[jax.Array, jax.Array]:
        """Box (low, high) of states from which the certificates are sampled."""
        high = jnp.array([1.5 * X_MAX, jnp.pi, V_CART, V_POLE])
        return -high, high

    # ----------------------------------------------------------------- brax Env
    @property
    def observation_size(self) -> int:
        return 5

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        k_pos, k_vel = jax.random.split(rng)
        pos = jax.random.uniform(k_pos, (2,), minval=-0.2, maxval=0.2) + jnp.array([0.0, jnp.pi])
        vel = jax.random.uniform(k_vel, (2,), minval=-0.1, maxval=0.1)
        s = jnp.concatenate([pos, vel]).at[1].set(wrap_angle(pos[1]))
        zero = jnp.zeros(())
        return State(s, self.cert_features(s), zero, zero, {"cost": zero}, {"cost": zero})

    def step(self, state: State, action: jax.Array) -> State:
        s_next = self.integrate(state.pipeline_state, jnp.clip(action, -1.0, 1.0))
        cost = (self.constraint(s_next) < 0.0).astype(jnp.float32)
        reward = 0.5 * (1.0 + jnp.cos(s_next[1]))
        return state.replace(
            pipeline_state=s_next,
            obs=self.cert_features(s_next),
            reward=reward,
            done=jnp.zeros(()),
            metrics={**state.metrics, "cost": cost},
            info={**state.info, "cost": cost},
        )
