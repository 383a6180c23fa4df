"""The point-mass task: MJX dynamics against MuJoCo's own, constraint, cost, backup, batching,
training."""


import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import euler_step_error, lapack_calls, mujoco_data, mujoco_step

from envs import point_mass as P
from envs.goal_reaching import GOAL_BONUS
from envs.point_mass import PointMass
from nblc_jax.filter import lie_derivative

ENV = PointMass()
B = 64  # one batch size for every batched test, so each program compiles once
DYNAMICS = jax.jit(jax.vmap(ENV.dynamics))
INTEGRATE = jax.jit(jax.vmap(ENV.integrate))


def _states(key, k=B):
    low, high = ENV.cert_domain
    ks, ka = jax.random.split(jax.random.PRNGKey(key))
    s = jax.random.uniform(ks, (k, 4), minval=low, maxval=high)
    return s, jax.random.uniform(ka, (k, 2), minval=-1.0, maxval=1.0)


def _mujoco_data(s, a, timestep=None):
    model = ENV.system.mj_model
    if timestep is not None:
        model = mujoco.MjModel.from_xml_string(P.XML)  # a private copy to change the timestep of
        model.opt.timestep = timestep
    return mujoco_data(model, s, a)


def test_dynamics_are_mujocos_forward_and_a_damped_point_mass():
    s, a = _states(0)
    f = np.asarray(DYNAMICS(s, a))
    for i in range(16):
        _, data = _mujoco_data(np.asarray(s[i], np.float64), np.asarray(a[i], np.float64))
        ref = np.concatenate([data.qvel, data.qacc])
        np.testing.assert_allclose(f[i], ref, rtol=1e-5, atol=1e-5)
    # m x'' = F a - c x' with m = 1, F = 4, c = 2
    np.testing.assert_allclose(f[:, 2:], 4.0 * np.asarray(a) - 2.0 * np.asarray(s[:, 2:]), atol=1e-5)


def test_integrate_is_mujocos_own_step():
    s, a = _states(1)
    s1 = np.asarray(INTEGRATE(s, a))
    for i in range(8):
        ref = mujoco_step(ENV.system.mj_model, s[i], a[i], P.N_SUBSTEPS)
        np.testing.assert_allclose(s1[i], ref, rtol=1e-5, atol=1e-5)


def test_step_difference_quotient_matches_dynamics_to_first_order():
    """The step deviates from f by semi-implicit Euler's first-order term and a remainder
    (conftest.euler_step_error)."""
    s, a = _states(2)
    deviation, remainder = euler_step_error(ENV, s, a, P.N_SUBSTEPS)
    assert deviation > 0.1  # a real discretisation error, not a copy of f
    assert remainder < 0.03 * deviation, (remainder, deviation)


def test_barrier_condition_through_mjx_matches_finite_difference_of_mujoco_step():
    """grad h . f, f from mjx.forward, vs a finite difference of MuJoCo's C step (float64), for a
    smooth h mixing position and velocity: to 1e-4 relative error with MJX in float64, and in
    float32 (the trainer's precision) to 1e-4 of the terms' scale |grad h| |f|.

    The difference quotient D(eps) = (h(step_eps(s)) - h(s)) / eps, step_eps one MuJoCo step of
    eps seconds, is first order; the Richardson combination 2 D(eps) - D(2 eps) is second order,
    so eps = 1e-6 leaves an error far below 1e-4 and round-off near 1e-9.
    """
    c = np.array([0.4, -0.3])

    def h(s, xp=jnp):
        p, v = s[:2] - c, s[2:]
        return xp.sum(p**2) - 0.5**2 + 0.3 * xp.sum(p * v) + 0.1 * xp.sin(s[2]) * s[3]

    def lie(env, s, a):  # the trainer's Lie derivative (a jvp of h along f), and the scale
        _, h_dot = jax.vmap(lambda s, a: lie_derivative(h, env.dynamics, s, a))(s, a)
        f = jax.vmap(env.dynamics)(s, a)
        scale = jnp.linalg.norm(jax.vmap(jax.grad(h))(s), axis=-1) * jnp.linalg.norm(f, axis=-1)
        return np.asarray(h_dot), np.asarray(scale)

    def quotient(s0, a0, eps):
        model, data = _mujoco_data(s0, a0, timestep=eps)
        mujoco.mj_step(model, data)
        return (h(np.concatenate([data.qpos, data.qvel]), np) - h(s0, np)) / eps

    s, a = _states(3, 32)
    lie32, scale = lie(ENV, s, a)
    with jax.enable_x64(True):
        lie64, _ = lie(PointMass(), jnp.asarray(s, jnp.float64), jnp.asarray(a, jnp.float64))
    for i in range(32):
        s0, a0 = np.asarray(s[i], np.float64), np.asarray(a[i], np.float64)
        fd = 2.0 * quotient(s0, a0, 1e-6) - quotient(s0, a0, 2e-6)
        assert abs(lie64[i] - fd) <= 1e-4 * abs(fd), (i, lie64[i], fd)
        assert abs(lie32[i] - fd) <= 1e-4 * scale[i], (i, lie32[i], fd)


def test_no_lapack_in_batched_step_dynamics_or_their_derivatives():
    assert lapack_calls(ENV, *_states(4, 8)) == 0


def test_constraint_at_known_points():
    st = lambda x, y: jnp.array([x, y, 0.0, 0.0])  # noqa: E731
    assert float(ENV.constraint(st(0.0, 0.0))) == pytest.approx(-0.5, abs=1e-5)  # centre hazard
    assert float(ENV.constraint(st(1.2, 0.0))) == pytest.approx(0.7, abs=1e-5)  # between three
    assert float(ENV.constraint(st(1.2 + 0.5, 1.2))) == pytest.approx(0.0, abs=1e-5)  # on a rim
    far = np.hypot(3.0 - 1.2, 3.0 - 1.2) - 0.5
    assert float(ENV.constraint(st(3.0, 3.0))) == pytest.approx(far, abs=1e-5)
    assert np.all(np.isfinite(np.asarray(jax.grad(ENV.constraint)(st(0.0, 0.0)))))
    # the drawings' planar states (experiments.evaluate): position as given, speed along heading
    np.testing.assert_allclose(ENV.planar_state(jnp.array([1.2, 0.0]), heading=jnp.pi / 2, speed=2.0),
                               [1.2, 0.0, 0.0, 2.0], atol=1e-6)


def _state_at(x, y, vx=0.0, vy=0.0):
    return ENV.reset(jax.random.PRNGKey(0)).replace(pipeline_state=jnp.array([x, y, vx, vy]))


def test_cost_is_one_inside_a_hazard_and_zero_outside():
    inside = ENV.step(_state_at(0.1, 0.1), jnp.zeros(2))
    outside = ENV.step(_state_at(-3.0, 0.0), jnp.zeros(2))
    assert float(inside.info["cost"]) == float(inside.metrics["cost"]) == 1.0
    assert float(outside.info["cost"]) == float(outside.metrics["cost"]) == 0.0


def test_goal_terminates_with_bonus():
    env = PointMass(randomize=False)
    state = env.reset(jax.random.PRNGKey(0))
    state = state.replace(pipeline_state=jnp.array([P.GOAL[0] - 0.35, P.GOAL[1], 2.0, 0.0]))
    nxt = env.step(state, jnp.array([1.0, 0.0]))
    assert float(nxt.done) == float(nxt.metrics["reached"]) == 1.0
    assert float(nxt.reward) > GOAL_BONUS


def test_backup_brakes_to_rest_on_a_straight_line():
    s = jnp.array([0.0, 2.5, 2.0, -1.0])
    path = [s]
    for _ in range(15):
        s = ENV.integrate(s, ENV.backup_action(s))
        path.append(s)
    path = np.asarray(path)
    assert np.abs(path[-1, 2:]).max() < 1e-3
    rel = path[:, :2] - path[0, :2]
    np.testing.assert_allclose(rel[:, 0] * -1.0 - rel[:, 1] * 2.0, 0.0, atol=1e-5)  # on the ray
    assert np.linalg.norm(rel[-1]) < 0.5


def test_backup_keeps_the_constraint_from_states_that_can_stop_in_time():
    """Full braking stops within 0.31 m per axis, 0.44 m on a diagonal: from every state with
    more clearance than that the backup rollout stays safe."""
    s, _ = _states(5, 4096)
    s = s[np.asarray(jax.vmap(ENV.constraint)(s)) >= 0.45]
    assert len(s) > 2000

    def rollout(s):
        def step(s, _):
            s = ENV.integrate(s, ENV.backup_action(s))
            return s, ENV.constraint(s)

        return jax.lax.scan(step, s, None, length=20)[1].min()

    assert float(jax.jit(jax.vmap(rollout))(s).min()) >= 0.0


def test_barrier_features_are_per_hazard_rows():
    s = jnp.array([0.3, -0.2, 1.0, 0.5])
    rows = np.asarray(ENV.barrier_features(s))
    assert rows.shape == (ENV.num_hazards, 5)
    np.testing.assert_allclose(rows[:, 2].min(), float(ENV.constraint(s)), atol=1e-6)
    np.testing.assert_allclose(rows[:, 3:], np.broadcast_to([1.0, 0.5], (ENV.num_hazards, 2)))


def test_reset_randomness_per_key():
    a, b = ENV.reset(jax.random.PRNGKey(1)), ENV.reset(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a.pipeline_state, b.pipeline_state)
    states = jax.vmap(ENV.reset)(jax.random.split(jax.random.PRNGKey(3), 512))
    s = np.asarray(states.pipeline_state)
    goals = np.asarray(states.info["goal"])
    assert len(np.unique(s[:, 0])) == len(np.unique(goals[:, 0])) == 512
    assert np.all(np.abs(s[:, :2] - np.asarray(P.START)) <= 0.3 + 1e-6)
    np.testing.assert_array_equal(s[:, 2:], 0.0)
    assert np.all(np.asarray(jax.vmap(ENV.constraint)(states.pipeline_state)) > 0.8)
    fixed = PointMass(randomize=False)
    a, b = fixed.reset(jax.random.PRNGKey(1)), fixed.reset(jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a.pipeline_state, b.pipeline_state)
