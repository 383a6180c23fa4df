"""Brax's own envs given a cost by `envs.with_cost`, ready for the command line by import path.

    python -m experiments.compare --env=envs.brax_costs:pendulum_cart_limit \
        --algos=nblc,ppo_lag,ppo --seeds=10

Nothing here was tuned for the certificates: the env is brax.envs' own (its MJX pipeline, its
observation, its termination), and the cost is one line of the state. `nblc` learns its barrier
from that cost alone (`cert_source` "auto" picks the experience source, since these envs have
no analytic model).
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import make, with_cost


def pendulum_cart_limit(limit: float = 0.3, **brax_kwargs):
    """`brax:inverted_pendulum` with cost 1 on every step that ends with the cart beyond
    |x| > `limit` metres (its rail allows about +-1 m): balance the pole near the centre."""
    return with_cost(
        make("brax:inverted_pendulum", **brax_kwargs),
        lambda state: (jnp.abs(state.pipeline_state.q[0]) > limit).astype(jnp.float32),
    )
