"""GAE against an independent NumPy reference, and the PPO losses against hand computations."""

import jax.numpy as jnp
import numpy as np
import pytest

from nblc_jax import losses


def gae_reference(r, v, v_next, term, done, gamma, lam):
    """A_t = sum_l (gamma lam)^l delta_{t+l}, the sum stopping after the step that ends an episode."""
    T = len(r)
    delta = r + gamma * (1 - term) * v_next - v
    adv = np.zeros(T)
    for t in range(T):
        total, weight = 0.0, 1.0
        for k in range(t, T):
            total += weight * delta[k]
            if done[k]:
                break
            weight *= gamma * lam
        adv[t] = total
    return adv


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_reference_with_truncation(seed):
    rng = np.random.default_rng(seed)
    T = 40
    r, v, v_next = rng.normal(size=(3, T))
    term = (rng.random(T) < 0.1).astype(np.float64)
    trunc = ((rng.random(T) < 0.1) & (term == 0)).astype(np.float64)
    done = np.maximum(term, trunc)
    assert trunc.sum() > 0 and term.sum() > 0
    adv, target = losses.gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, v_next, term, done)), 0.97, 0.9)
    ref = gae_reference(r, v, v_next, term, done, 0.97, 0.9)
    np.testing.assert_allclose(np.asarray(adv), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(target), ref + v, rtol=1e-5, atol=1e-5)


def test_gae_bootstraps_truncated_but_not_terminated_steps():
    # One step, reward 1, next value 10: truncation bootstraps, termination does not.
    one = lambda x: jnp.array([x], jnp.float32)
    adv_trunc, _ = losses.gae(one(1.0), one(0.0), one(10.0), one(0.0), one(1.0), 0.5, 1.0)
    adv_term, _ = losses.gae(one(1.0), one(0.0), one(10.0), one(1.0), one(1.0), 0.5, 1.0)
    assert float(adv_trunc[0]) == pytest.approx(6.0)
    assert float(adv_term[0]) == pytest.approx(1.0)


def test_gae_broadcasts_over_a_batch_axis():
    rng = np.random.default_rng(3)
    arrays = rng.normal(size=(3, 12, 5))
    done = (rng.random((12, 5)) < 0.2).astype(np.float32)
    adv, _ = losses.gae(*(jnp.asarray(a, jnp.float32) for a in arrays), jnp.asarray(done * 0), jnp.asarray(done), 0.9, 0.8)
    for b in range(5):
        ref = gae_reference(*(a[:, b] for a in arrays), done[:, b] * 0, done[:, b], 0.9, 0.8)
        np.testing.assert_allclose(np.asarray(adv[:, b]), ref, rtol=1e-5, atol=1e-5)


def test_clipped_surrogate_hand_computation():
    ratio = np.array([0.5, 1.0, 1.5, 0.5])
    adv = np.array([1.0, -1.0, 2.0, -1.0])
    logp_old = np.array([-1.0, -2.0, -0.5, -1.5])
    logp = logp_old + np.log(ratio)
    # min(rho A, clip(rho) A): 0.5, -1.0, min(3.0, 2.4) = 2.4, min(-0.5, -0.8) = -0.8
    expected = -np.mean([0.5, -1.0, 2.4, -0.8])
    got = losses.clipped_surrogate(jnp.asarray(logp), jnp.asarray(logp_old), jnp.asarray(adv), 0.2)
    assert float(got) == pytest.approx(expected, rel=1e-5)
    unclipped = losses.clipped_surrogate(jnp.asarray(logp), jnp.asarray(logp_old), jnp.asarray(adv), None)
    assert float(unclipped) == pytest.approx(-np.mean(ratio * adv), rel=1e-5)


def test_value_loss_and_advantage_normalisation():
    assert float(losses.value_loss(jnp.array([1.0, 3.0]), jnp.array([0.0, 0.0]))) == pytest.approx(2.5)
    z = losses.normalize_advantages(jnp.array([1.0, 2.0, 3.0, 6.0]))
    assert float(jnp.mean(z)) == pytest.approx(0.0, abs=1e-6)
    assert float(jnp.std(z)) == pytest.approx(1.0, abs=1e-4)
