"""PPO's advantage estimator and losses, on time-major arrays [T, ...] (callers vmap or broadcast),
and the trainer's losses (`ppo_loss`, `joint_loss`: paper Eq. 7, with its certificate terms) as
pure functions.

Names follow rlax: r_t, v_t (value of s_t), v_tp1 (value of the true next state s_{t+1}, before
any auto-reset), term_t (episode terminated at t+1), done_t (terminated or truncated at t+1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from nblc_jax.networks import gaussian_entropy, gaussian_log_prob
from nblc_jax.param_keys import BARRIER, COST_VALUE, LYAPUNOV, POLICY, VALUE


def gae(
    r_t: jax.Array,
    v_t: jax.Array,
    v_tp1: jax.Array,
    term_t: jax.Array,
    done_t: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation with truncation handled by bootstrapping.

        delta_t = r_t + gamma (1 - term_t) v_tp1 - v_t
        A_t     = delta_t + gamma lam (1 - done_t) A_{t+1},   A_T = 0

    A truncated step (done, not terminated) bootstraps from the value of the true final state
    and cuts the recursion; a terminated step does not bootstrap.

    Args: arrays of shape [T, ...]. Returns: (advantages, value targets A_t + v_t), both [T, ...].
    """
    delta = r_t + gamma * (1.0 - term_t) * v_tp1 - v_t
    decay = gamma * lam * (1.0 - done_t)

    def back(acc, x):
        delta_t, decay_t = x
        acc = delta_t + decay_t * acc
        return acc, acc

    _, adv = jax.lax.scan(back, jnp.zeros_like(delta[0]), (delta, decay), reverse=True)
    return adv, adv + v_t


def clipped_surrogate(
    logp: jax.Array, logp_old: jax.Array, adv: jax.Array, clip_eps: float | None
) -> jax.Array:
    """PPO's policy loss, -mean min(rho A, clip(rho, 1-eps, 1+eps) A), rho = exp(logp - logp_old).

    clip_eps=None gives the unclipped importance-weighted surrogate -mean(rho A).
    """
    ratio = jnp.exp(logp - logp_old)
    if clip_eps is None:
        return -jnp.mean(ratio * adv)
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    return -jnp.mean(jnp.minimum(ratio * adv, clipped * adv))


def value_loss(v: jax.Array, target: jax.Array) -> jax.Array:
    """0.5 mean (v - target)^2."""
    return 0.5 * jnp.mean((v - target) ** 2)


def normalize_advantages(adv: jax.Array) -> jax.Array:
    return (adv - jnp.mean(adv)) / (jnp.std(adv) + 1e-8)


# ---------------------------------------------------------------------------- the trainer's losses
# Pure functions of (parameters, minibatch); `parts.build_parts` binds the keyword-only arguments
# (the networks and hyperparameters) with functools.partial. A minibatch `mb` is a dict of arrays of
# leading shape (B,): obs (B, o), a_raw (B, m), logp, adv, target, and with the Lagrangian adv_c
# and target_c; with certificates also s, s_next, s_goal (B, n) and a_exec (B, m).
Loss = tuple[jax.Array, dict[str, jax.Array]]  # (scalar loss, metrics)


def ppo_loss(
    params: dict, stats, mb: dict, lagrange_value: jax.Array, *,
    policy_net, value_net, normalize_obs, clip_eps: float | None, config, lagrangian: bool,
) -> Loss:
    """L_PPO = L_clip + value_coef L_V - entropy_coef H on the minibatch `mb`.

    log pi is that of the stored proposal a_raw under params[POLICY] (the ratio
    rho = exp(log pi - mb["logp"])), observations normalised by `normalize_obs(stats, obs)`.
    With the Lagrangian, the advantage is (A - lambda (A_c - mean A_c)) / (1 + lambda) and the
    cost value's loss is added. clip_eps=None is PPO without its clipping (the ablation);
    `ppo/clip_fraction` still counts |rho - 1| > config.clip_eps.
    """
    obs = normalize_obs(stats, mb["obs"])
    mean, log_std = policy_net.apply(params[POLICY], obs)
    logp = gaussian_log_prob(mb["a_raw"], mean, log_std)
    adv = mb["adv"]
    if config.normalize_advantage:
        adv = normalize_advantages(adv)
    if lagrangian:
        adv_c = mb["adv_c"] - jnp.mean(mb["adv_c"])
        adv = (adv - lagrange_value * adv_c) / (1.0 + lagrange_value)
    l_pi = clipped_surrogate(logp, mb["logp"], adv, clip_eps)
    l_v = value_loss(value_net.apply(params[VALUE], obs), mb["target"])
    entropy = gaussian_entropy(log_std)
    total = l_pi + config.value_coef * l_v - config.entropy_coef * entropy
    ratio = jnp.exp(logp - mb["logp"])
    metrics = {
        "ppo/policy_loss": l_pi,
        "ppo/value_loss": l_v,
        "ppo/entropy": entropy,
        "ppo/approx_kl": jnp.mean((ratio - 1.0) - (logp - mb["logp"])),
        "ppo/clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > config.clip_eps).astype(jnp.float32)),
    }
    if lagrangian:
        l_vc = value_loss(value_net.apply(params[COST_VALUE], obs), mb["target_c"])
        total = total + config.value_coef * l_vc
        metrics["ppo/cost_value_loss"] = l_vc
    return total, metrics


def joint_loss(
    params: dict, stats, mb: dict, cert_batch, lagrange_value: jax.Array, *,
    ppo, barrier_term=None, lyapunov_term=None, lambda_b: float = 1.0, lambda_l: float = 1.0,
) -> Loss:
    """Paper Eq. 7: L = L_PPO + lambda_b L_CBF + lambda_l L_Lyap, on disjoint parameters.

    ppo(params, stats, mb, lagrange_value) is L_PPO (`ppo_loss`, bound);
    barrier_term(params, mb, cert_batch) and lyapunov_term(params, mb) give L_CBF and L_Lyap
    with their metrics (None: the term is absent). The metrics are ppo's, the terms' and
    "barrier/loss", "lyapunov/loss".
    """
    total, metrics = ppo(params, stats, mb, lagrange_value)
    if barrier_term is not None:
        l_b, mb_metrics = barrier_term(params, mb, cert_batch)
        total = total + lambda_b * l_b
        metrics.update(mb_metrics, **{"barrier/loss": l_b})
    if lyapunov_term is not None:
        l_l, mb_metrics = lyapunov_term(params, mb)
        total = total + lambda_l * l_l
        metrics.update(mb_metrics, **{"lyapunov/loss": l_l})
    return total, metrics


# The certificate terms of `joint_loss`, bound by `parts.build_parts` to their certificates. The
# model-labelled terms read the first `rows` transitions of the (shuffled) minibatch.
def model_barrier_term(params: dict, mb: dict, cert_batch, *, certs, rows: int) -> Loss:
    """L_CBF of the model-labelled barrier: cert_batch = (states (B, n), clearance labels (B,))
    from its buffers, and the minibatch's first `rows` transitions (s, a_exec)."""
    return certs.barrier_loss(params[BARRIER], *cert_batch, mb["s"][:rows], mb["a_exec"][:rows])


def experience_barrier_term(params: dict, mb: dict, cert_batch, *, xcerts) -> Loss:
    """L_CBF of the experience-labelled barrier on cert_batch = (its input statistics, a batch
    of its replayed transitions); the minibatch is not used."""
    return xcerts.barrier_loss(params[BARRIER], *cert_batch)


def lyapunov_term(params: dict, mb: dict, *, certs, rows: int) -> Loss:
    """L_Lyap on the minibatch's first `rows` transitions (s, s_next, s_goal), all weighted 1."""
    return certs.lyapunov_loss(
        params[LYAPUNOV], mb["s"][:rows], mb["s_next"][:rows], mb["s_goal"][:rows], jnp.ones(rows),
    )
