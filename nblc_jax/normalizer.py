"""Running mean and variance of observations, merged batch by batch (Chan et al.'s update)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningStats:
    count: jax.Array  # scalar, float32
    mean: jax.Array  # (d,)
    m2: jax.Array  # (d,) sum of squared deviations

    @property
    def var(self) -> jax.Array:
        return self.m2 / jnp.maximum(self.count, 1.0)


def init_stats(size: int) -> RunningStats:
    return RunningStats(jnp.zeros(()), jnp.zeros(size), jnp.zeros(size))


def update_stats(stats: RunningStats, batch: jax.Array) -> RunningStats:
    """Merges a batch (..., d) into the statistics."""
    x = batch.reshape(-1, batch.shape[-1])
    n = jnp.asarray(x.shape[0], jnp.float32)
    mean_b = jnp.mean(x, axis=0)
    m2_b = jnp.sum((x - mean_b) ** 2, axis=0)
    total = stats.count + n
    delta = mean_b - stats.mean
    mean = stats.mean + delta * n / total
    m2 = stats.m2 + m2_b + delta**2 * stats.count * n / total
    return RunningStats(total, mean, m2)


def normalize(stats: RunningStats, x: jax.Array, clip: float, enabled: bool = True) -> jax.Array:
    """(x - mean) / sqrt(var + 1e-8), clipped to [-clip, clip]; identity when disabled."""
    if not enabled:
        return x
    z = (x - stats.mean) / jnp.sqrt(stats.var + 1e-8)
    return jnp.clip(z, -clip, clip)
