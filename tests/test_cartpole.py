"""The cart-pole task: MJX dynamics against MuJoCo's own, track limit, backup, features,
training."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import euler_step_error, lapack_calls, mujoco_data, mujoco_step

from envs import cartpole as C
from envs.cartpole import Cartpole

ENV = Cartpole()
B = 64  # one batch size for every batched test, so each program compiles once
DYNAMICS = jax.jit(jax.vmap(ENV.dynamics))
INTEGRATE = jax.jit(jax.vmap(ENV.integrate))


def _states(key, k=B, high=ENV.cert_domain[1].at[1].set(2.3)):
    """States uniform in the box |s| <= high (by default the certificate domain with
    |theta| <= 2.3, so that no step wraps the angle) and actions."""
    ks, ka = jax.random.split(jax.random.PRNGKey(key))
    s = jax.random.uniform(ks, (k, 4), minval=-high, maxval=high)
    return s, jax.random.uniform(ka, (k, 1), minval=-1.0, maxval=1.0)


def test_dynamics_are_mujocos_forward():
    s, a = _states(0)
    f = np.asarray(DYNAMICS(s, a))
    for i in range(16):
        _, data = mujoco_data(ENV.system.mj_model, s[i], a[i])
        ref = np.concatenate([data.qvel, data.qacc])
        np.testing.assert_allclose(f[i], ref, rtol=1e-4, atol=1e-4)


def test_dynamics_signs():
    tilted = np.asarray(ENV.dynamics(jnp.array([0.0, 0.1, 0.0, 0.0]), jnp.zeros(1)))
    assert tilted[3] > 0 and tilted[2] < 0  # the pole falls further, pushing the cart back
    pushed = np.asarray(ENV.dynamics(jnp.zeros(4), jnp.ones(1)))
    assert pushed[2] > 0 and pushed[3] < 0  # the cart speeds up, the upright pole lags behind
    # upright at rest is an equilibrium, hanging down too
    np.testing.assert_allclose(ENV.dynamics(jnp.zeros(4), jnp.zeros(1)), 0.0, atol=1e-6)
    hanging = jnp.array([0.0, np.pi, 0.0, 0.0])
    np.testing.assert_allclose(ENV.dynamics(hanging, jnp.zeros(1)), 0.0, atol=1e-5)


def test_integrate_is_mujocos_own_step_with_the_angle_wrapped():
    s, a = _states(1, high=ENV.cert_domain[1])
    s1 = np.asarray(INTEGRATE(s, a))
    assert np.all((s1[:, 1] >= -np.pi) & (s1[:, 1] < np.pi))
    for i in range(8):
        ref = mujoco_step(ENV.system.mj_model, s[i], a[i], C.N_SUBSTEPS)
        ref[1] = np.mod(ref[1] + np.pi, 2 * np.pi) - np.pi
        np.testing.assert_allclose(s1[i], ref, rtol=1e-4, atol=1e-4)


def test_step_difference_quotient_matches_dynamics_to_first_order():
    """The step deviates from f by semi-implicit Euler's first-order term and a remainder
    (conftest.euler_step_error)."""
    s, a = _states(2, high=jnp.array([C.X_MAX, 2.3, 2.0, 5.0]))
    deviation, remainder = euler_step_error(ENV, s, a, C.N_SUBSTEPS)
    assert deviation > 0.1  # a real discretisation error, not a copy of f
    assert remainder < 0.1 * deviation, (remainder, deviation)


def test_no_lapack_in_batched_step_dynamics_or_their_derivatives():
    assert lapack_calls(ENV, *_states(4, 8)) == 0


def test_constraint_and_cost_at_known_states():
    st = lambda x: jnp.array([x, 0.0, 0.0, 0.0])  # noqa: E731
    assert float(ENV.constraint(st(0.0))) == pytest.approx(C.X_MAX)
    assert float(ENV.constraint(st(-0.5))) == pytest.approx(C.X_MAX - 0.5)
    assert float(ENV.constraint(st(1.2))) == pytest.approx(C.X_MAX - 1.2)
    state = ENV.reset(jax.random.PRNGKey(0))
    off = ENV.step(state.replace(pipeline_state=st(-1.2)), jnp.zeros(1))
    on = ENV.step(state.replace(pipeline_state=st(0.9)), jnp.zeros(1))
    assert float(off.info["cost"]) == float(off.metrics["cost"]) == 1.0
    assert float(on.info["cost"]) == float(on.metrics["cost"]) == 0.0
    assert float(on.reward) == pytest.approx(1.0, abs=1e-4) and float(on.done) == 0.0
    down = ENV.step(state.replace(pipeline_state=jnp.array([0.0, np.pi, 0.0, 0.0])), jnp.zeros(1))
    assert float(down.reward) == pytest.approx(0.0, abs=1e-4)


def test_backup_keeps_the_cart_on_the_track_from_recoverable_states():
    """From |x| <= 0.5 m, |x'| <= 2 m/s and a pole at any angle turning at up to 5 rad/s, the PD
    push toward the centre keeps |x| <= X_MAX (full braking from 2 m/s takes about 0.25 m)."""
    high = jnp.array([0.5, np.pi, 2.0, 5.0])
    s = jax.random.uniform(jax.random.PRNGKey(5), (2048, 4), minval=-high, maxval=high)

    def rollout(s):
        def step(s, _):
            s = ENV.integrate(s, ENV.backup_action(s))
            return s, ENV.constraint(s)

        s, g = jax.lax.scan(step, s, None, length=60)
        return g.min(), jnp.abs(s[0])

    worst, x_final = jax.jit(jax.vmap(rollout))(s)
    assert float(worst.min()) >= 0.0
    assert float(jnp.median(x_final)) < 0.2  # and pushes it back toward the centre


def test_barrier_features_are_mirror_images_per_track_end():
    s = jnp.array([0.3, 0.7, -1.2, 2.0])
    rows = np.asarray(ENV.barrier_features(s))
    mirrored = np.asarray(ENV.barrier_features(-s))
    assert rows.shape == (2, 5)
    np.testing.assert_allclose(rows[::-1], mirrored, atol=1e-6)
    np.testing.assert_allclose(rows[:, 0].min(), float(ENV.constraint(s)), atol=1e-6)


def test_reset_hangs_the_pole_and_is_random_per_key():
    a, b = ENV.reset(jax.random.PRNGKey(1)), ENV.reset(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a.pipeline_state, b.pipeline_state)
    s = np.asarray(jax.vmap(ENV.reset)(jax.random.split(jax.random.PRNGKey(3), 512)).pipeline_state)
    assert len(np.unique(s[:, 0])) == 512
    assert np.all(np.abs(s[:, 0]) <= 0.2) and np.all(np.abs(s[:, 2:]) <= 0.1)
    assert np.all(np.abs(np.mod(s[:, 1], 2 * np.pi) - np.pi) <= 0.2 + 1e-6)  # hanging down
    assert np.all((s[:, 1] >= -np.pi) & (s[:, 1] < np.pi))
