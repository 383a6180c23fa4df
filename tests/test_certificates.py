"""The certificates on their own: V's positive definiteness, the losses' labels and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.unicycle import Unicycle
from nblc_jax.certificates import make_certificates, replay_add, replay_init, replay_sample


@pytest.fixture(scope="module")
def certs(request):
    from conftest import tiny_config

    env = Unicycle()
    c = make_certificates(env, tiny_config(algo="nblc"))
    return env, c, c.init(jax.random.PRNGKey(0))


@pytest.mark.parametrize("seed", range(3))
def test_lyapunov_is_zero_on_the_goal_set_and_positive_off_it(certs, seed):
    env, c, _ = certs
    params = make_certificates(env, __import__("conftest").tiny_config(algo="nblc")).init(jax.random.PRNGKey(seed))
    goal = jnp.array([2.4, 2.6, 0.0, 0.0])
    V = c.lyapunov(params["lyapunov"], goal)
    for theta in (-2.0, 0.0, 1.3):  # heading is free on the goal set
        assert float(V(jnp.array([2.4, 2.6, theta, 0.0]))) == pytest.approx(0.0, abs=1e-10)
    rng = np.random.default_rng(seed)
    for _ in range(50):
        s = jnp.asarray(rng.uniform(-3, 3, 4), jnp.float32)
        assert float(V(s)) > 0.0


def test_labels_follow_the_braking_backup(certs):
    env, c, _ = certs
    # 0.2 m clear of the hazard at (-1.5, -1.5), on its left: driving straight at it at 2 m/s
    # needs 0.31 m to brake, so the backup rollout enters the 0.1 m buffer: unsafe.
    x, y = -1.5 - 0.5 - 0.2, -1.5
    states = jnp.array([
        [0.0, 0.0, 0.0, 0.0],        # a hazard centre
        [-3.0, 0.0, 0.0, 0.0],       # far, at rest
        [x, y, 0.0, 2.0],            # 0.2 m away, fast, heading in
        [x, y, 0.0, 0.0],            # 0.2 m away, at rest
        [x, y, np.pi, 2.0],          # 0.2 m away, fast, heading out
        [x + 0.15, y, 0.0, 0.0],     # 0.05 m away: inside the buffer
    ])
    unsafe, safe, g = c.labels(states)
    np.testing.assert_array_equal(np.asarray(unsafe), [1, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(np.asarray(safe), [0, 1, 0, 1, 1, 0])
    assert float(g[2]) < 0.1 < float(g[3]) == pytest.approx(0.2, abs=1e-5)


def test_barrier_loss_hinges_by_hand(certs):
    env, c, params = certs
    zero = jax.tree.map(jnp.zeros_like, params["barrier"])  # every h_k = 0
    h0 = -0.01 * np.log(env.num_hazards)  # the soft-min of K zeros
    centre = jnp.array([[0.0, 0.0, 0.0, 0.0]])  # g = -0.5
    far = jnp.array([[-3.0, 0.0, 0.0, 0.0]])
    _, m = c.barrier_loss(zero, centre)
    # unsafe hinge: relu(h - (g - buffer) + eps) = h0 + 0.6 + 0.02
    assert float(m["barrier/unsafe_hinge"]) == pytest.approx(h0 + 0.62, abs=1e-5)
    _, m = c.barrier_loss(zero, far)
    assert float(m["barrier/safe_hinge"]) == pytest.approx(0.02 - h0, abs=1e-5)
    grads = jax.grad(lambda p: c.barrier_loss(p, jnp.concatenate([centre, far]))[0])(params["barrier"])
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))


def test_replay_ring_buffer():
    r = replay_init(4, 2)
    r = replay_add(r, jnp.arange(6.0).reshape(3, 2))
    assert int(r.size) == 3 and int(r.ptr) == 3
    r = replay_add(r, jnp.full((2, 2), 9.0))
    assert int(r.size) == 4 and int(r.ptr) == 1
    np.testing.assert_array_equal(r.states[0], [9.0, 9.0])  # wrapped around
    sample = replay_sample(r, jax.random.PRNGKey(0), 100)
    assert sample.shape == (100, 2)
    assert set(map(tuple, np.asarray(sample))) <= set(map(tuple, np.asarray(r.states)))
