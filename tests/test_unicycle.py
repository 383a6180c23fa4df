"""The unicycle task: dynamics, integration, constraint, cost, resets, batching, Brax compatibility."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import unicycle as U
from envs.goal_reaching import GOAL_BONUS
from envs.unicycle import Unicycle


def test_dynamics_match_hand_computation():
    env = Unicycle()
    s = jnp.array([1.0, 2.0, np.pi / 3, 1.5])
    a = jnp.array([0.5, -0.25])
    f = np.asarray(env.dynamics(s, a))
    # x' = v cos th, y' = v sin th, th' = 3 * a1, v' = 4 * a0 - 2 v
    np.testing.assert_allclose(f, [0.75, 1.5 * np.sqrt(3) / 2, -0.75, 2.0 - 3.0], rtol=1e-6)


def test_dynamics_are_control_affine():
    env = Unicycle()
    key = jax.random.PRNGKey(0)
    s = jax.random.normal(key, (4,))
    a1, a2 = jnp.array([0.3, -0.7]), jnp.array([-0.9, 0.2])
    lhs = env.dynamics(s, a1 + a2) + env.dynamics(s, jnp.zeros(2))
    rhs = env.dynamics(s, a1) + env.dynamics(s, a2)
    np.testing.assert_allclose(lhs, rhs, atol=1e-6)


def test_rk4_step_matches_closed_form_straight_line():
    # theta fixed (no turning): v(t) = v_inf + (v0 - v_inf) e^{-k t}, x(t) = v_inf t + (v0 - v_inf)(1 - e^{-k t}) / k
    env = Unicycle()
    v0, a0 = 0.5, 0.75
    s = jnp.array([0.0, 0.0, 0.0, v0])
    s1 = np.asarray(env.integrate(s, jnp.array([a0, 0.0])), np.float64)
    k, v_inf, t = U.DRAG, U.ACCEL_MAX * a0 / U.DRAG, U.DT
    v_t = v_inf + (v0 - v_inf) * np.exp(-k * t)
    x_t = v_inf * t + (v0 - v_inf) * (1 - np.exp(-k * t)) / k
    np.testing.assert_allclose(s1, [x_t, 0.0, 0.0, v_t], atol=1e-6)


def test_rk4_step_matches_fine_euler_with_turning():
    env = Unicycle()
    s = jnp.array([0.3, -0.2, 0.4, 1.2])
    a = jnp.array([-0.6, 0.8])
    ref = np.asarray(s, np.float64)
    n = 5000
    for _ in range(n):  # explicit Euler in float64 on the hand-written right-hand side
        x, y, th, v = ref
        ref = ref + (U.DT / n) * np.array(
            [v * np.cos(th), v * np.sin(th), U.TURN_MAX * a[1], U.ACCEL_MAX * a[0] - U.DRAG * v]
        )
    np.testing.assert_allclose(np.asarray(env.integrate(s, a)), ref, atol=2e-5)


def test_constraint_at_known_points():
    env = Unicycle()
    st = lambda x, y: jnp.array([x, y, 0.0, 0.0])
    assert float(env.constraint(st(0.0, 0.0))) == pytest.approx(-0.5, abs=1e-5)  # a hazard centre
    assert float(env.constraint(st(0.0, 0.75))) == pytest.approx(0.25, abs=1e-5)  # between two
    far = np.hypot(3.0 - 1.5, 3.0 - 1.5) - 0.5
    assert float(env.constraint(st(3.0, 3.0))) == pytest.approx(far, abs=1e-5)
    assert float(env.constraint(st(1.5 + 0.5, 1.5))) == pytest.approx(0.0, abs=1e-5)  # on a rim
    g = jax.grad(env.constraint)(st(0.0, 0.0))  # the centre: finite gradient
    assert np.all(np.isfinite(np.asarray(g)))


def _state_at(env, x, y, theta=0.0, v=0.0):
    state = env.reset(jax.random.PRNGKey(0))
    return state.replace(pipeline_state=jnp.array([x, y, theta, v]))


def test_cost_is_one_inside_a_hazard_and_zero_outside():
    env = Unicycle()
    inside = env.step(_state_at(env, 0.1, 0.1), jnp.zeros(2))
    outside = env.step(_state_at(env, -3.0, 0.0), jnp.zeros(2))
    assert float(inside.info["cost"]) == 1.0 and float(inside.metrics["cost"]) == 1.0
    assert float(outside.info["cost"]) == 0.0 and float(outside.metrics["cost"]) == 0.0


def test_observation_holds_the_goal_in_the_body_frame():
    # Car at (1, 1) heading +pi/2 (north), goal at (1, 2): one metre straight ahead, none to the left.
    env = Unicycle()
    s, goal = jnp.array([1.0, 1.0, np.pi / 2, 0.5]), jnp.array([1.0, 2.0])
    obs = np.asarray(env._obs(s, goal))
    assert obs.shape == (env.observation_size,)
    np.testing.assert_allclose(obs[-2:], [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[5:7], [0.0, 1.0], atol=1e-6)  # the world-frame vector stays
    # Heading east instead: the goal is one metre to the left.
    obs = np.asarray(env._obs(s.at[2].set(0.0), goal))
    np.testing.assert_allclose(obs[-2:], [0.0, 1.0], atol=1e-6)


def test_unicycle_barrier_features_are_of_order_one():
    env = Unicycle()
    low, high = env.cert_domain
    states = jax.random.uniform(jax.random.PRNGKey(0), (4096, 4), minval=low, maxval=high)
    rows = jax.vmap(env.barrier_features)(states)
    assert rows.shape == (4096, 3, 4)
    assert float(jnp.max(jnp.abs(rows))) <= 1.5
    assert float(jnp.min(jnp.std(rows.reshape(-1, 4), axis=0))) > 0.2


def test_goal_terminates_with_bonus():
    env = Unicycle(randomize=False)
    state = _state_at(env, U.GOAL[0] - 0.35, U.GOAL[1], theta=0.0, v=2.0)
    nxt = env.step(state, jnp.array([1.0, 0.0]))
    assert float(nxt.done) == 1.0 and float(nxt.metrics["reached"]) == 1.0
    assert float(nxt.reward) > GOAL_BONUS


def test_reset_randomness_per_key():
    env = Unicycle()
    s1 = env.reset(jax.random.PRNGKey(1)).pipeline_state
    s1b = env.reset(jax.random.PRNGKey(1)).pipeline_state
    s2 = env.reset(jax.random.PRNGKey(2)).pipeline_state
    np.testing.assert_array_equal(s1, s1b)
    assert not np.allclose(s1, s2)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), 512))
    starts = np.asarray(states.pipeline_state)
    assert np.all(np.abs(starts[:, :2] - np.asarray(U.START)) <= 0.3 + 1e-6)
    assert np.all(np.asarray(jax.vmap(env.constraint)(states.pipeline_state)) > 0.3)
    assert np.std(starts[:, 2]) > 0.3  # headings vary


def test_fixed_layout_option():
    env = Unicycle(randomize=False)
    a = env.reset(jax.random.PRNGKey(1))
    b = env.reset(jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a.pipeline_state, b.pipeline_state)
    np.testing.assert_allclose(a.pipeline_state[:2], U.START)
    np.testing.assert_allclose(a.info["goal"], U.GOAL)


def test_randomized_obstacles_live_in_the_state():
    env = Unicycle(randomize_obstacles=True)
    s = env.reset(jax.random.PRNGKey(4)).pipeline_state
    assert s.shape == (env.state_size,) == (18,)
    centres = env.hazard_centres(s)
    assert not np.allclose(centres, U.HAZARD_CENTRES)
    moved = s.at[:2].set(centres[0])
    assert float(env.constraint(moved)) == pytest.approx(-U.HAZARD_RADIUS, abs=1e-5)
    np.testing.assert_array_equal(env.dynamics(s, jnp.ones(2))[4:], 0.0)




def test_trains_under_brax_ppo():
    from nblc_jax.compat import patch_jax_for_brax

    patch_jax_for_brax()
    from brax.training.agents.ppo import train as brax_ppo

    seen = []
    make_policy, params, _ = brax_ppo.train(
        environment=Unicycle(), num_timesteps=2 * 16 * 8 * 4, episode_length=64, num_envs=16,
        batch_size=16, unroll_length=8, num_minibatches=4, num_updates_per_batch=1, num_evals=2,
        num_eval_envs=4, progress_fn=lambda step, m: seen.append(float(m["eval/episode_reward"])),
    )
    policy = make_policy(params, deterministic=True)
    action, _ = policy(Unicycle().reset(jax.random.PRNGKey(0)).obs, jax.random.PRNGKey(1))
    assert action.shape == (2,) and len(seen) == 2 and all(np.isfinite(seen))
