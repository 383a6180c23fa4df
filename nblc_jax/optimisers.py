"""The trainer's optimisers: PPO's and the certificates' on disjoint parameter groups, and the
Lagrange multiplier's.

The gradient of paper Eq. 7 with respect to each group is that of its own terms, so one joint
step equals one step of each optimiser. Each network's gradient is clipped on its own: a value
loss scaled by large rewards must not shrink the policy's step through a shared norm.
An optimiser state `opt_state` is {"ppo": PPO's, "cert": the certificates'}.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import optax

from nblc_jax.config import Config
from nblc_jax.param_keys import CERT_KEYS, PPO_KEYS

Params = dict[str, Any]


class Optimisers(NamedTuple):
    ppo: optax.GradientTransformation  # the PPO_KEYS networks
    cert: optax.GradientTransformation  # the CERT_KEYS networks
    lagrange: optax.GradientTransformation  # lambda (gradient ascent on J_c - cost_limit)


def clipped_adam(names, max_norm: float, lr, eps: float) -> optax.GradientTransformation:
    """Adam on a dict of networks, each network's gradient clipped to global norm `max_norm` on
    its own."""
    labels = lambda params: {name: name for name in params}  # noqa: E731
    clip = optax.multi_transform({name: optax.clip_by_global_norm(max_norm) for name in names}, labels)
    return optax.chain(clip, optax.adam(lr, eps=eps))


def make_optimisers(config: Config) -> Optimisers:
    """PPO's Adam (learning rate decayed linearly over every PPO step to lr_end_fraction of it
    when that is not 1), the certificates' Adam at cert_lr, and lambda's at lagrange_lr."""
    ppo_lr = config.learning_rate
    if config.lr_end_fraction != 1.0:  # a linear decay over every PPO step of training
        ppo_lr = optax.linear_schedule(
            config.learning_rate, config.learning_rate * config.lr_end_fraction,
            config.num_iterations * config.num_epochs * config.num_minibatches,
        )
    return Optimisers(
        ppo=clipped_adam(PPO_KEYS, config.max_grad_norm, ppo_lr, 1e-5),
        cert=clipped_adam(CERT_KEYS, 10.0, config.cert_lr, 1e-8),
        lagrange=optax.adam(config.lagrange_lr),
    )


def split_params(params: Params) -> tuple[Params, Params]:
    """(PPO's networks, the certificates') of a parameter (or gradient) dict."""
    ppo = {name: v for name, v in params.items() if name not in CERT_KEYS}
    return ppo, {name: v for name, v in params.items() if name in CERT_KEYS}


def init_opt(opts: Optimisers, params: Params) -> dict[str, Any]:
    ppo, cert = split_params(params)
    return {"ppo": opts.ppo.init(ppo), "cert": opts.cert.init(cert)}


def step_certs(opts: Optimisers, cert: Params, cert_state, g_cert: Params) -> tuple[Params, Any]:
    """One step of the certificates' optimiser: (cert params, its state) after it."""
    upd, cert_state = opts.cert.update(g_cert, cert_state, cert)
    return optax.apply_updates(cert, upd), cert_state


def apply_grads(opts: Optimisers, params: Params, opt_state, grads: Params, with_certs: bool):
    """(params, opt_state) after one step of PPO's optimiser and, where `with_certs`, of the
    certificates' (else those networks and their optimiser state are left as they are)."""
    (ppo, cert), (g_ppo, g_cert) = split_params(params), split_params(grads)
    upd, ppo_state = opts.ppo.update(g_ppo, opt_state["ppo"], ppo)
    ppo = optax.apply_updates(ppo, upd)
    cert_state = opt_state["cert"]
    if with_certs:
        cert, cert_state = step_certs(opts, cert, cert_state, g_cert)
    return {**ppo, **cert}, {"ppo": ppo_state, "cert": cert_state}
