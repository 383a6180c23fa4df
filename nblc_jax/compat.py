"""Compatibility shim for running Brax 0.14.2's own trainers on current JAX.

Brax 0.14.2's PPO calls `jax.device_put_replicated`, which JAX removed. `patch_jax_for_brax()`
restores it (stacking copies of each leaf along a new leading device axis and placing them on
the given devices), only if it is missing. It touches nothing this project's trainer uses; it
exists so that the benchmark and the compatibility test can run Brax's trainer side by side.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _device_put_replicated(x, devices):
    devices = list(devices)

    def replicate(leaf):
        stacked = jnp.stack([jnp.asarray(leaf)] * len(devices))
        if len(devices) == 1:
            return jax.device_put(stacked, devices[0])
        mesh = jax.sharding.Mesh(devices, ("d",))
        return jax.device_put(stacked, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d")))

    return jax.tree.map(replicate, x)


def patch_jax_for_brax() -> None:
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = _device_put_replicated
