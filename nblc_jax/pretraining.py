"""The model-labelled barrier before training: its buffers' warm start and its pretraining,
drawn again while it comes out dead. Run once, by `trainer.init_state`; no env step counts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from nblc_jax.certificates import DEAD_BELOW, CertBuffers
from nblc_jax.param_keys import BARRIER
from nblc_jax.parts import Parts
from nblc_jax.rollout import observe

Array = jax.Array
MAX_REDRAWS = 3  # new draws of a pretrained barrier that comes out dead (`pretrain_alive`)


def warm_start(parts: Parts, bufs: CertBuffers, env_state, key: Array) -> CertBuffers:
    """The model barrier's buffers with the states of `cert_warm_start` steps of uniformly
    random actions from the reset states (E envs, labelled by the model as they enter), so
    that the pretraining sees the region training starts in, not only the uniform domain."""
    E, m = parts.config.num_envs, parts.env.action_size

    def random_step(state, k_step):
        a = jax.random.uniform(k_step, (E, m), minval=-1.0, maxval=1.0)
        nxt = jax.vmap(parts.env.step)(state, a)
        return nxt, observe(parts, nxt)

    k_run, k_pick, k_add = jax.random.split(key, 3)
    _, visited = jax.lax.scan(random_step, env_state, jax.random.split(k_run, parts.config.cert_warm_start))
    visited = visited.reshape((-1, visited.shape[-1]))
    n_new = min(visited.shape[0], parts.config.replay_size)
    pick = jax.random.choice(k_pick, visited.shape[0], (n_new,), replace=False)
    return parts.certs.update_buffers(bufs, k_add, visited[pick])


def pretrain_certificates(parts: Parts, params, key: Array, bufs: CertBuffers):
    """`cert_pretrain_steps` Adam steps of L_CBF on the labelled uniform domain states (and,
    after a `warm_start`, half of each batch from its states).

    This is the barrier's warm-up: it takes no env steps, and the filter trusts h from the
    first step of training on. V needs transitions and starts untrained. No state has been
    visited yet, so each step draws the domain half of a batch only: the other half would
    repeat its states, and the mean loss is the same without them, at half the cost.
    """
    config, certs = parts.config, parts.certs
    if config.cert_pretrain_steps == 0:
        return params
    tx = optax.adam(config.cert_lr)

    def pretrain_step(carry, k_batch):
        p, opt = carry
        batch = certs.sample_batch(k_batch, bufs, config.cert_warm_start > 0)
        grads = jax.grad(lambda p: certs.barrier_loss(p, *batch)[0])(p)
        updates, opt = tx.update(grads, opt, p)
        return (optax.apply_updates(p, updates), opt), None

    p = params[BARRIER]
    (p, _), _ = jax.lax.scan(
        pretrain_step, (p, tx.init(p)), jax.random.split(key, config.cert_pretrain_steps)
    )
    return {**params, BARRIER: p}


def pretrain_alive(parts: Parts, params, key: Array, bufs: CertBuffers):
    """Pretrains the barrier, and while it is dead (it certifies less than DEAD_BELOW of the
    domain buffer's safe-labelled states) draws it again from a new key and pretrains that,
    at most MAX_REDRAWS times; of the draws, the one that certifies most is kept. Returns
    (params, redraws (int32)). A barrier alive at the first draw is the one
    `pretrain_certificates` gives; vmapped seeds redraw each on its own.
    """
    certs = parts.certs
    first = params[BARRIER]

    def attempt(carry):
        best, best_frac, n = carry
        k_new, k_pre = jax.random.split(jax.random.fold_in(key, n))
        start = jax.tree.map(
            lambda a, b: jnp.where(n == 0, a, b), first, certs.init(k_new)[BARRIER]
        )
        k_draw = jnp.where(n == 0, key, k_pre)  # the first draw pretrains as it always did
        p = pretrain_certificates(parts, {BARRIER: start}, k_draw, bufs)[BARRIER]
        frac = certs.certified(p, bufs.domain)
        better = frac > best_frac
        best = jax.tree.map(lambda a, b: jnp.where(better, a, b), p, best)
        return best, jnp.maximum(frac, best_frac), n + 1

    def again(carry):
        _, frac, n = carry
        return (n == 0) | ((frac < DEAD_BELOW) & (n <= MAX_REDRAWS))

    init_carry = (first, jnp.asarray(-1.0), jnp.zeros((), jnp.int32))
    p, _, n = jax.lax.while_loop(again, attempt, init_carry)
    return {**params, BARRIER: p}, n - 1
