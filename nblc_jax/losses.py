"""PPO's advantage estimator and losses, on time-major arrays [T, ...] (callers vmap or broadcast).

Names follow rlax: r_t, v_t (value of s_t), v_tp1 (value of the true next state s_{t+1}, before
any auto-reset), term_t (episode terminated at t+1), done_t (terminated or truncated at t+1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
