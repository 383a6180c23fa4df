"""The learning half of an iteration, stage by stage, on the rollout's Transitions (T, E):

  `advantages`       GAE on the trained reward (and on the cost, with lambda's step:
                     `lagrange_step`), flattened to the update's batch of T E rows;
  `refresh_buffers`  the learned barrier's training data take in this rollout's states;
  `update_epochs`    `num_epochs` shuffled passes of `num_minibatches` gradient steps on the
                     joint loss (paper Eq. 7, `losses.joint_loss`), then on L_PPO alone,
                     with the loss terms of its first step that met a non-finite number
                     (`first_failing_step`);
  `count_totals`     the training counters after the rollout.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax

from nblc_jax import losses, permutation
from nblc_jax.experience import cost_labels
from nblc_jax.optimisers import apply_grads, split_params, step_certs
from nblc_jax.param_keys import BARRIER, COST_VALUE, VALUE
from nblc_jax.parts import Parts
from nblc_jax.rollout import Transition, mean_action
from nblc_jax.train_state import LagrangeState, Totals, TrainState

Array = jax.Array
Batch = dict[str, Array]  # the update's data: arrays of leading shape (T E,)


def flatten(tree: Any) -> Any:
    """(T, E, ...) leaves to (T E, ...)."""
    return jax.tree.map(lambda x: x.reshape((x.shape[0] * x.shape[1],) + x.shape[2:]), tree)


# ---------------------------------------------------------------------------- advantages
def lagrange_step(lag: LagrangeState, traj: Transition, *, tx, cost_limit: float) -> LagrangeState:
    """Gradient ascent on lambda (J_c - cost_limit), J_c the mean cost of the episodes that
    finished in this rollout (the previous estimate where none did); lambda stays >= 0."""
    n_done = jnp.sum(traj.done)
    ep_cost = jnp.where(
        n_done > 0, jnp.sum(traj.ep_cost_done) / jnp.maximum(n_done, 1.0), lag.episode_cost
    )
    grad = -(ep_cost - cost_limit)
    update, opt_state = tx.update(grad, lag.opt_state, lag.value)
    value = jnp.maximum(0.0, lag.value + update)
    return LagrangeState(value, opt_state, ep_cost)


def advantages(parts: Parts, ts: TrainState, traj: Transition) -> tuple[Batch, LagrangeState | None]:
    """GAE on the trained reward (and, with the Lagrangian, on the cost, with lambda's step):
    (the update's data, flattened to (T E, ...), and the new LagrangeState or None).

    The data: obs, a_raw, logp, adv, target; with certificates s, s_next, s_goal, a_exec; with
    the Lagrangian adv_c, target_c (`losses.gae`, reward scaled by config.reward_scaling).
    """
    config = parts.config

    def values(net_params):
        v = parts.value_net.apply(net_params, parts.normalize_obs(ts.obs_stats, traj.obs))
        v_next = parts.value_net.apply(net_params, parts.normalize_obs(ts.obs_stats, traj.next_obs))
        return v, v_next

    v, v_next = values(ts.params[VALUE])
    reward = config.reward_scaling * traj.train_reward
    adv, target = losses.gae(
        reward, v, v_next, traj.term, traj.done, config.gamma, config.gae_lambda
    )
    data = {"obs": traj.obs, "a_raw": traj.a_raw, "logp": traj.logp, "adv": adv, "target": target}
    if parts.uses_certs:
        data.update(s=traj.s, s_next=traj.s_next, s_goal=traj.s_goal, a_exec=traj.a_exec)
    lagrange = ts.lagrange
    if parts.spec.lagrangian:
        vc, vc_next = values(ts.params[COST_VALUE])
        adv_c, target_c = losses.gae(
            traj.cost, vc, vc_next, traj.term, traj.done, config.gamma, config.gae_lambda
        )
        data.update(adv_c=adv_c, target_c=target_c)
        lagrange = lagrange_step(ts.lagrange, traj, tx=parts.opts.lagrange, cost_limit=config.cost_limit)
    return parts.shard(flatten(data), traj.cost.size), lagrange


# ---------------------------------------------------------------------------- certificate buffers
def refresh_buffers(parts: Parts, ts: TrainState, traj: Transition, flat: Batch, perm: Array, key: Array):
    """The certificate buffers with this rollout's states: the experience barrier's labelled
    transitions (`cost_labels`), or a uniform draw of the visited states for the model
    barrier; None without a learned barrier. `perm` is the first epoch's shuffle (T E,)."""
    config, bufs = parts.config, ts.cert_buffers
    batch = traj.cost.size
    if parts.experience:
        _, safe, danger = jax.vmap(
            lambda c, te, d: cost_labels(c, te, d, parts.xcerts.horizon), in_axes=1, out_axes=1
        )(traj.cost, traj.term, traj.done)
        rollout = {
            "env_state": flatten(traj.env_state), "s": flat["s"], "s_next": flat["s_next"],
            "a_exec": flat["a_exec"], "a_nom": jnp.clip(flat["a_raw"], -1.0, 1.0),
            "cost": traj.cost.reshape(batch),
            "safe": safe.reshape(batch), "danger": danger.reshape(batch),
        }
        return parts.xcerts.update_buffers(bufs, key, rollout, perm, policy=mean_action(parts, ts))
    if bufs is not None:
        # The first epoch's shuffle also picks the visited states that join the barrier's
        # buffer: a uniform draw without replacement, at no cost of its own (a shuffle of
        # the batch is a sort, which on CPU costs as much as several minibatch steps).
        n_new = min(batch, config.replay_size // 32)
        return parts.certs.update_buffers(bufs, key, flat["s"][perm[:n_new]])
    return bufs


# ---------------------------------------------------------------------------- update epochs
def shuffles(key: Array, num_epochs: int, batch: int, method: str = "sort") -> tuple[Array, Array]:
    """One shuffle of the batch per epoch, drawn up front: (permutations (num_epochs, batch),
    the epochs' minibatch keys (num_epochs, 2)). method: `Config.shuffle`."""
    epoch_keys = jax.random.split(key, num_epochs)
    k_perm, k_mb = jnp.moveaxis(jax.vmap(jax.random.split)(epoch_keys), 1, 0)
    permute = jax.random.permutation if method == "sort" else permutation.permutation
    return jax.vmap(lambda k: permute(k, batch))(k_perm), k_mb


PRESAMPLED_ROWS = 1 << 15  # replayed rows `barrier_steps` draws at once, at most


def barrier_steps(parts: Parts, params, opt_state, bufs, key: Array):
    """`cert_extra_steps` steps of the experience barrier's L_CBF alone (its optimiser):
    (params, opt_state) after them.

    The steps' batches are drawn ahead of them, in one vmap over the steps' keys per group of
    steps (the same draws as one per step; a group holds at most PRESAMPLED_ROWS rows), so that
    the chain of dependent steps runs only the loss, its gradient and the optimiser."""
    config, xcerts = parts.config, parts.xcerts
    n = config.cert_extra_steps
    if not n:
        return params, opt_state

    def barrier_step(carry, batch):  # the certificates and their optimiser state: all that moves
        cert, cert_state = carry

        def loss(cert):
            return xcerts.barrier_loss(cert[BARRIER], bufs.stats, batch)[0]

        return step_certs(parts.opts, cert, cert_state, jax.grad(loss)(cert)), None

    def group(carry, keys):
        batches = jax.vmap(lambda k: xcerts.sample_batch(k, bufs))(keys)
        return jax.lax.scan(barrier_step, carry, batches)[0], None

    fits = max(PRESAMPLED_ROWS, config.cert_batch)
    per_group = max(d for d in range(1, n + 1) if n % d == 0 and d * config.cert_batch <= fits)
    keys = jax.random.split(jax.random.fold_in(key, 1), n)
    keys = keys.reshape((n // per_group, per_group) + keys.shape[1:])
    carry = (split_params(params)[1], opt_state["cert"])
    cert, cert_state = jax.lax.scan(group, carry, keys)[0]
    return {**params, **cert}, {**opt_state, "cert": cert_state}


def minibatch_step(parts: Parts, obs_stats, bufs, lagrange_value: Array, with_certs: bool, carry, xs):
    """One gradient step on a minibatch: of the joint loss (its certificate batch drawn from
    `bufs` with the step's key) where `with_certs`, else of L_PPO alone, the certificates and
    their optimiser state left as they are. carry = (params, opt_state), xs = (mb, key of its certificate batch)."""
    params, opt_state = carry
    mb, k_batch = xs
    if with_certs:
        loss = parts.joint_loss
        if parts.experience:
            cert_batch = (bufs.stats, parts.xcerts.sample_batch(k_batch, bufs))
        else:
            cert_batch = parts.certs.sample_batch(k_batch, bufs) if parts.spec.learns_barrier else None
        args = (params, obs_stats, mb, cert_batch, lagrange_value)
    else:
        loss = parts.ppo_loss
        args = (params, obs_stats, mb, lagrange_value)
    (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(*args)
    params, opt_state = apply_grads(parts.opts, params, opt_state, grads, with_certs)
    return (params, opt_state), {**metrics, "update/grad_norm": optax.global_norm(grads)}


def epoch(sgd_step, num_minibatches: int, flat: Batch, carry, xs):
    """One pass of `sgd_step` (`minibatch_step`, bound) over the batch `flat` in the order of
    xs = (perm (T E,), key): num_minibatches minibatches of T E / num_minibatches rows."""
    perm, k_mb = xs
    mb_size = perm.shape[0] // num_minibatches  # explicit: a (T E, 0) leaf takes no -1
    mbs = jax.tree.map(lambda x: x[perm].reshape((num_minibatches, mb_size) + x.shape[1:]), flat)
    keys = jax.random.split(k_mb, num_minibatches)
    return jax.lax.scan(sgd_step, carry, (mbs, keys))


def update_epochs(parts: Parts, ts: TrainState, flat: Batch, perms: Array, k_mb: Array, bufs,
                  k_rep: Array, lagrange_value: Array):
    """`num_epochs` shuffled passes over the batch: the joint loss (Eq. 7) in the first
    `cert_epochs`, L_PPO alone after, preceded for the experience barrier by its
    barrier-only steps. Returns (params, opt_state, metrics averaged over the steps, and for
    each metric whether it was non-finite at the first step where any was: `first_failing_step`)."""
    config = parts.config
    params0, opt0 = ts.params, ts.opt_state
    if parts.experience:
        params0, opt0 = barrier_steps(parts, params0, opt0, bufs, k_rep)

    def passes(with_certs, carry, xs):
        sgd_step = functools.partial(minibatch_step, parts, ts.obs_stats, bufs, lagrange_value, with_certs)
        return jax.lax.scan(functools.partial(epoch, sgd_step, config.num_minibatches, flat), carry, xs)

    # Certificates step with PPO in the first `cert_epochs` epochs (Eq. 7's joint loss),
    # then PPO alone: the certificate losses are the expensive part of an update.
    cert_epochs = config.cert_epochs or (config.num_epochs if parts.experience else 1)
    n_cert = min(cert_epochs, config.num_epochs) if parts.uses_certs else 0
    carry, metrics, failed, flags = (params0, opt0), {}, jnp.asarray(False), {}
    if n_cert:
        carry, metrics = passes(True, carry, (perms[:n_cert], k_mb[:n_cert]))
        failed, flags = first_failing_step(metrics)
    if config.num_epochs > n_cert:
        carry, ppo_metrics = passes(False, carry, (perms[n_cert:], k_mb[n_cert:]))
        _, ppo_flags = first_failing_step(ppo_metrics)
        flags = {name: jnp.where(failed, flags.get(name, False), ppo_flags.get(name, False))
                 for name in {**flags, **ppo_flags}}
        metrics = {**ppo_metrics, **{name: v for name, v in metrics.items() if name not in ppo_metrics}}
    params, opt_state = carry
    return params, opt_state, jax.tree.map(jnp.mean, metrics), flags


def first_failing_step(metrics: dict[str, Array]) -> tuple[Array, dict[str, Array]]:
    """For metrics stacked over the steps of a pass (each (epochs, minibatches), in time order):
    whether any step met a non-finite value, and which metrics were non-finite at the first such
    step. A NaN gradient at step k makes every later step's loss NaN too; this names the cause."""
    bad = {name: ~jnp.isfinite(v).reshape(-1) for name, v in metrics.items()}
    any_bad = jnp.any(jnp.stack(list(bad.values())), axis=0)
    first = jnp.argmax(any_bad)
    return jnp.any(any_bad), {name: b[first] for name, b in bad.items()}


# ---------------------------------------------------------------------------- totals
def count_totals(totals: Totals, traj: Transition) -> Totals:
    """The training counters after this rollout (its T E env steps)."""
    info = traj.filter_info
    return Totals(
        env_steps=totals.env_steps + traj.cost.size,
        cost_steps=totals.cost_steps + jnp.sum(traj.cost > 0).astype(jnp.int32),
        episodes=totals.episodes + jnp.sum(traj.done).astype(jnp.int32),
        return_sum=totals.return_sum + jnp.sum(traj.ep_return_done),
        episode_cost_sum=totals.episode_cost_sum + jnp.sum(traj.ep_cost_done),
        reached=totals.reached + jnp.sum(traj.reached_done).astype(jnp.int32),
        interventions=totals.interventions + jnp.sum(info["intervened"]).astype(jnp.int32),
        infeasible=totals.infeasible + jnp.sum(1.0 - info["feasible"]).astype(jnp.int32),
        correction_sum=totals.correction_sum + jnp.sum(info["correction"]),
        guarded=totals.guarded + jnp.sum(info["guarded"]).astype(jnp.int32),
        barrier_redraws=totals.barrier_redraws,
    )
