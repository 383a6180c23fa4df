"""GAE against an independent NumPy reference, and the PPO losses against hand computations."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nblc_jax import losses
from nblc_jax.param_keys import COST_VALUE, POLICY, VALUE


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


class _Linear:
    """A stand-in network with flax's `apply(params, obs)`: the policy's (obs W, log_std) or the
    value's obs w, so that the trainer's losses can be computed by hand."""

    def __init__(self, policy):
        self.policy = policy

    def apply(self, p, obs):
        return (obs @ p["W"], p["log_std"]) if self.policy else obs @ p["w"]


def _minibatch(rng, B=6, o=3, m=2):
    f = lambda *shape: jnp.asarray(rng.normal(size=shape), jnp.float32)  # noqa: E731
    params = {POLICY: {"W": 0.3 * f(o, m), "log_std": 0.2 * f(m)}, VALUE: {"w": f(o)},
              COST_VALUE: {"w": f(o)}}
    mb = {"obs": f(B, o), "a_raw": f(B, m), "logp": f(B) - 2.0, "adv": f(B), "target": f(B),
          "adv_c": f(B), "target_c": f(B)}
    return params, mb


def _np_logp(a, mean, log_std):
    return np.sum(-0.5 * ((a - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)


@pytest.mark.parametrize("lagrangian,clip", [(False, 0.2), (True, 0.2), (False, None)])
def test_ppo_loss_on_a_hand_built_minibatch(lagrangian, clip):
    from nblc_jax.config import Config

    rng = np.random.default_rng(3)
    params, mb = _minibatch(rng)
    cfg = Config(value_coef=0.7, entropy_coef=0.05, normalize_advantage=True, clip_eps=0.2)
    lam = jnp.asarray(0.5)
    loss = functools.partial(
        losses.ppo_loss, policy_net=_Linear(True), value_net=_Linear(False),
        normalize_obs=lambda stats, obs: obs, clip_eps=clip, config=cfg, lagrangian=lagrangian,
    )
    total, metrics = loss(params, None, mb, lam)
    np.testing.assert_allclose(jax.jit(loss)(params, None, mb, lam)[0], total, rtol=1e-6)
    n = {k: np.asarray(v, np.float64) for k, v in mb.items()}
    P = {k: np.asarray(v, np.float64) for k, v in params[POLICY].items()}
    logp = _np_logp(n["a_raw"], n["obs"] @ P["W"], P["log_std"])
    ratio = np.exp(logp - n["logp"])
    adv = (n["adv"] - n["adv"].mean()) / (n["adv"].std() + 1e-8)
    if lagrangian:
        adv = (adv - 0.5 * (n["adv_c"] - n["adv_c"].mean())) / 1.5
    surrogate = ratio * adv if clip is None else np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv)
    l_v = 0.5 * np.mean((n["obs"] @ np.asarray(params[VALUE]["w"]) - n["target"]) ** 2)
    entropy = np.sum(P["log_std"] + 0.5 * np.log(2 * np.pi * np.e))
    expect = -surrogate.mean() + 0.7 * l_v - 0.05 * entropy
    if lagrangian:
        expect += 0.7 * 0.5 * np.mean((n["obs"] @ np.asarray(params[COST_VALUE]["w"]) - n["target_c"]) ** 2)
    np.testing.assert_allclose(total, expect, rtol=1e-5)
    np.testing.assert_allclose(metrics["ppo/policy_loss"], -surrogate.mean(), rtol=1e-5)
    np.testing.assert_allclose(metrics["ppo/clip_fraction"], np.mean(np.abs(ratio - 1) > 0.2))
    assert ("ppo/cost_value_loss" in metrics) == lagrangian


def test_joint_loss_adds_the_weighted_certificate_terms():
    ppo = lambda p, stats, mb, lam: (jnp.asarray(1.0), {"ppo/x": jnp.asarray(1.0)})  # noqa: E731
    barrier = lambda p, mb, batch: (p["b"] * batch, {"barrier/acc": jnp.asarray(0.5)})  # noqa: E731
    lyapunov = lambda p, mb: (p["l"] ** 2, {})  # noqa: E731
    params = {"b": jnp.asarray(2.0), "l": jnp.asarray(3.0)}
    total, m = losses.joint_loss(params, None, {}, 4.0, 0.0, ppo=ppo, barrier_term=barrier,
                                 lyapunov_term=lyapunov, lambda_b=0.5, lambda_l=0.1)
    np.testing.assert_allclose(total, 1.0 + 0.5 * 8.0 + 0.1 * 9.0, rtol=1e-6)
    assert set(m) == {"ppo/x", "barrier/acc", "barrier/loss", "lyapunov/loss"}
    # each certificate's gradient is its own term's, weighted (Eq. 7 on disjoint parameters)
    g = jax.grad(lambda p: losses.joint_loss(p, None, {}, 4.0, 0.0, ppo=ppo, barrier_term=barrier,
                                             lyapunov_term=lyapunov, lambda_b=0.5, lambda_l=0.1)[0])(params)
    np.testing.assert_allclose([g["b"], g["l"]], [0.5 * 4.0, 0.1 * 6.0], rtol=1e-6)
    alone, m = losses.joint_loss(params, None, {}, 4.0, 0.0, ppo=ppo)
    assert float(alone) == 1.0 and set(m) == {"ppo/x"}


def test_certificate_terms_read_their_network_and_the_first_rows_of_the_minibatch():
    """The terms `parts.build_parts` binds into joint_loss: each passes its own network's
    parameters and (the model-labelled ones) the minibatch's first `rows` transitions."""
    from nblc_jax.param_keys import BARRIER, LYAPUNOV

    class Certs:  # records what each loss is given
        def barrier_loss(self, p, *args):
            return p, args

        lyapunov_loss = barrier_loss

    mb = {name: jnp.arange(10.0) + i for i, name in enumerate(("s", "s_next", "s_goal", "a_exec"))}
    params = {BARRIER: "h", LYAPUNOV: "V"}
    p, args = losses.model_barrier_term(params, mb, ("states", "g"), certs=Certs(), rows=3)
    assert p == "h" and args[:2] == ("states", "g")
    np.testing.assert_array_equal(args[2], [0, 1, 2])
    np.testing.assert_array_equal(args[3], [3, 4, 5])
    p, args = losses.experience_barrier_term(params, mb, ("stats", "batch"), xcerts=Certs())
    assert p == "h" and args == ("stats", "batch")
    p, args = losses.lyapunov_term(params, mb, certs=Certs(), rows=4)
    assert p == "V" and [np.asarray(a).tolist() for a in args] == [[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5], [1, 1, 1, 1]]
