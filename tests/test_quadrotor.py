"""The planar quadrotor: dynamics, RK4 step, floor and disc constraints, backup, batching,
training."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import quadrotor as Q
from envs.goal_reaching import GOAL_BONUS
from envs.quadrotor import Quadrotor

ENV = Quadrotor()


def _rhs(s, a):
    """The module docstring's equations, in float64 numpy."""
    _, _, th, vx, vz, w = s
    t1, t2 = Q.HOVER_THRUST * (1 + a[0]), Q.HOVER_THRUST * (1 + a[1])
    return np.array([
        vx, vz, w,
        -(t1 + t2) * np.sin(th) / Q.MASS - Q.DRAG * vx,
        (t1 + t2) * np.cos(th) / Q.MASS - Q.G - Q.DRAG * vz,
        Q.ARM * (t2 - t1) / Q.INERTIA - Q.ROT_DRAG * w,
    ])


def test_hover_is_an_equilibrium_and_dynamics_match_the_equations():
    level = jnp.array([0.3, 1.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(ENV.dynamics(level, jnp.zeros(2)), 0.0, atol=1e-6)
    s = np.array([0.3, 1.0, 0.4, -0.5, 0.8, 1.5])
    a = np.array([0.6, -0.2])
    f = ENV.dynamics(jnp.asarray(s), jnp.asarray(a))
    np.testing.assert_allclose(f, _rhs(s, a), rtol=1e-5, atol=1e-5)
    full = np.asarray(ENV.dynamics(level, jnp.ones(2)))
    assert full[4] == pytest.approx(Q.G, rel=1e-5)  # both rotors at full thrust: 2 g up, g net


def test_dynamics_are_control_affine():
    s = jax.random.normal(jax.random.PRNGKey(0), (6,))
    a1, a2 = jnp.array([0.3, -0.7]), jnp.array([-0.9, 0.2])
    lhs = ENV.dynamics(s, a1 + a2) + ENV.dynamics(s, jnp.zeros(2))
    np.testing.assert_allclose(lhs, ENV.dynamics(s, a1) + ENV.dynamics(s, a2), atol=1e-5)


def test_rk4_step_matches_fine_euler():
    s = np.array([0.3, 1.0, 0.4, -0.5, 0.8, 1.5])
    a = np.array([0.6, -0.2])
    ref = s.copy()
    n = 5000
    for _ in range(n):
        ref = ref + (Q.DT / n) * _rhs(ref, a)
    np.testing.assert_allclose(ENV.integrate(jnp.asarray(s), jnp.asarray(a)), ref, atol=5e-5)


def test_constraint_and_cost_at_known_states():
    st = lambda x, z: jnp.array([x, z, 0.0, 0.0, 0.0, 0.0])  # noqa: E731
    assert float(ENV.constraint(st(-2.0, 0.5))) == pytest.approx(0.5, abs=1e-5)  # the floor binds
    assert float(ENV.constraint(st(-2.0, -0.1))) == pytest.approx(-0.1, abs=1e-5)
    assert float(ENV.constraint(st(0.0, 1.0))) == pytest.approx(-Q.OBSTACLE_RADIUS, abs=1e-5)
    assert float(ENV.constraint(st(0.0, 2.0))) == pytest.approx(1.0 - Q.OBSTACLE_RADIUS, abs=1e-5)
    assert np.all(np.isfinite(np.asarray(jax.grad(ENV.constraint)(st(0.0, 1.0)))))
    state = ENV.reset(jax.random.PRNGKey(0))
    for (x, z), cost in [((0.1, 1.1), 1.0), ((-2.0, -0.2), 1.0), ((-2.0, 2.0), 0.0)]:
        nxt = ENV.step(state.replace(pipeline_state=st(x, z)), jnp.zeros(2))
        assert float(nxt.info["cost"]) == float(nxt.metrics["cost"]) == cost


def test_goal_terminates_with_bonus():
    env = Quadrotor(randomize=False)
    state = env.reset(jax.random.PRNGKey(0))
    s = jnp.array([Q.GOAL[0] - 0.35, Q.GOAL[1], 0.0, 2.0, 0.0, 0.0])
    nxt = env.step(state.replace(pipeline_state=s), jnp.zeros(2))
    assert float(nxt.done) == float(nxt.metrics["reached"]) == 1.0
    assert float(nxt.reward) > GOAL_BONUS


def _backup_rollout(s, steps):
    def step(s, _):
        s = ENV.integrate(s, ENV.backup_action(s))
        return s, ENV.constraint(s)

    s, g = jax.lax.scan(step, s, None, length=steps)
    return s, g.min()


def test_backup_levels_off_and_hovers_at_rest():
    s = jnp.array([-2.0, 2.0, 0.5, 1.5, -1.0, 3.0])
    s_end, worst = _backup_rollout(s, 60)
    np.testing.assert_allclose(s_end[2:], 0.0, atol=1e-3)
    assert float(worst) > 0.0
    np.testing.assert_allclose(ENV.backup_action(s_end), 0.0, atol=1e-2)  # a = 0 is hover


def test_backup_keeps_the_constraint_from_recoverable_states():
    """From near-level (|theta| <= 0.3), slow (|v| <= 1 m/s, |omega| <= 1 rad/s) states with 0.3 m
    of clearance, hover-and-brake stays clear of the floor and the disc."""
    low = jnp.array([-3.5, 0.0, -0.3, -1.0, -1.0, -1.0])
    high = jnp.array([3.5, 3.5, 0.3, 1.0, 1.0, 1.0])
    s = jax.random.uniform(jax.random.PRNGKey(5), (4096, 6), minval=low, maxval=high)
    s = s[np.asarray(jax.vmap(ENV.constraint)(s)) >= 0.3]
    assert len(s) > 2000
    _, worst = jax.jit(jax.vmap(lambda s: _backup_rollout(s, 40)))(s)
    assert float(worst.min()) >= 0.0


def test_barrier_features_have_one_row_per_surface():
    s = jnp.array([0.5, 0.4, 0.2, 1.0, -0.5, 0.3])
    rows = np.asarray(ENV.barrier_features(s))
    assert rows.shape == (2, 8)
    np.testing.assert_allclose(rows[:, 2], np.asarray(ENV._clearances(s)), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(rows[:, :2], axis=-1), np.abs(rows[:, 2]), atol=1e-6)
    floor = [0.0, -0.4, 0.4, 1.0, -0.5, np.cos(0.2), np.sin(0.2), 0.3]  # straight down to z = 0
    np.testing.assert_allclose(rows[0], floor, atol=1e-6)
    np.testing.assert_allclose(rows[1, 3:], floor[3:], atol=1e-6)


def test_reset_randomness_per_key():
    a, b = ENV.reset(jax.random.PRNGKey(1)), ENV.reset(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(a.pipeline_state, b.pipeline_state)
    states = jax.vmap(ENV.reset)(jax.random.split(jax.random.PRNGKey(3), 512))
    s = np.asarray(states.pipeline_state)
    assert len(np.unique(s[:, 0])) == len(np.unique(s[:, 2])) == 512
    assert np.all(np.abs(s[:, :2] - np.asarray(Q.START)) <= 0.3 + 1e-6)
    assert np.all(np.abs(s[:, 2]) <= 0.1) and np.all(s[:, 3:] == 0.0)
    assert np.all(np.asarray(jax.vmap(ENV.constraint)(states.pipeline_state)) > 0.6)


def test_backup_guard_keeps_recoverable_actions_and_replaces_the_rest():
    """The guard through the model: cutting both rotors 0.4 m above the floor at 2.5 m/s down
    leaves the backup no way out, so the backup's own action is taken (and it recovers); a
    small climb at hover is kept. Jitted and not, the same."""
    from nblc_jax.safety_layer import backup_guard

    guard = backup_guard(ENV, 40)
    info = {"intervened": jnp.zeros(()), "correction": jnp.zeros(())}
    falling = jnp.array([-2.5, 0.4, 0.0, 0.0, -2.5, 0.0])
    cut = -jnp.ones(2)
    assert float(_backup_rollout(ENV.integrate(falling, cut), 40)[1]) < 0  # the cut dooms it
    for g in (guard, jax.jit(guard)):
        a, out = g(falling, cut, cut, info)
        np.testing.assert_allclose(a, jnp.clip(ENV.backup_action(falling), -1, 1), atol=1e-6)
        assert float(out["intervened"]) == 1.0 and float(out["correction"]) > 0
        assert float(_backup_rollout(ENV.integrate(falling, a), 40)[1]) >= 0
        hover = jnp.array([-2.5, 1.0, 0.0, 0.0, 0.0, 0.0])
        climb = jnp.array([0.1, 0.1])
        a, out = g(hover, climb, climb, info)
        np.testing.assert_array_equal(a, climb)
        assert float(out["intervened"]) == 0.0


def test_backup_guard_is_on_by_default_where_the_model_is_closed_form():
    """auto: on for a learned barrier on an env with a closed-form step and what the guard
    simulates (the model's backup; cost-only, the step itself); off on a physics engine's step
    (the point mass, MJX) and without a learned barrier, where on is an error. Built either way,
    the cost-only barrier counts its probes' unsafe labels as seen only under the guard."""
    import envs
    from nblc_jax.config import Config
    from nblc_jax.safety_layer import uses_backup_guard

    cfg = Config(algo="nblc")
    mjx_env = envs.make("point_mass")
    assert uses_backup_guard(cfg, ENV) and not uses_backup_guard(cfg, mjx_env)
    assert uses_backup_guard(cfg.replace(backup_guard="on"), mjx_env)
    assert not uses_backup_guard(cfg.replace(backup_guard="off"), ENV)
    assert not uses_backup_guard(Config(algo="nblc_no_barrier"), ENV)
    assert uses_backup_guard(cfg, envs.cost_only(ENV)) and not uses_backup_guard(cfg, envs.cost_only(mjx_env))
    with pytest.raises(ValueError, match="backup_guard=on"):
        uses_backup_guard(Config(algo="nblc_no_barrier", backup_guard="on"), ENV)
    with pytest.raises(envs.EnvError, match="backup_guard=on"):  # the same rule, one place
        envs.check_compatible(ENV, Config(algo="nblc_no_barrier").spec, "quadrotor", "auto", "auto", "on")
