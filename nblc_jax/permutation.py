"""A sort-free random permutation: a keyed Feistel bijection on the index bits.

`jax.random.permutation(key, n)` sorts n random keys (on XLA:CPU two or three single-threaded
comparator sorts, about a fifth of a PPO iteration on two cores). A permutation needs no sort:

    F_k : [0, 2^b) -> [0, 2^b),  b = 2 ceil(log2(n) / 2),

four balanced Feistel rounds on the two b/2-bit halves (L, R) -> (R, L xor f(R, k_r)), each
round a bijection whatever the round function f, so F_k is one. Its values below n, listed in
the order of their arguments i = 0, 1, ..., 2^b - 1, are each of 0..n-1 exactly once: a
permutation of [0, n), compacted by a cumulative sum and a scatter (no sort, no loop).

The round function is a 32-bit integer hash (multiply, xor-shift) of the half and the round's
key: four rounds in the manner of Luby and Rackoff's construction, of statistical (not
cryptographic) quality, which is what a minibatch shuffle needs; tests/test_stages.py checks
that each value lands in each position about equally often. Shapes: key (2,) uint32 or a typed
key -> (n,) int32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

ROUNDS = 4


def _hash(x: Array, k: Array) -> Array:
    """A 32-bit avalanche hash of x (uint32) keyed by k (uint32 scalar) (lowbias32's mixer)."""
    x = x ^ k
    x = (x ^ (x >> 16)) * jnp.uint32(0x7FEB352D)
    x = (x ^ (x >> 15)) * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def feistel(key: Array, i: Array, half_bits: int) -> Array:
    """F_k(i) for i (uint32) in [0, 2^(2 half_bits)): a bijection of that range for each key."""
    mask = jnp.uint32((1 << half_bits) - 1)
    round_keys = jax.random.bits(key, (ROUNDS,), jnp.uint32)
    left, right = i >> half_bits, i & mask
    for r in range(ROUNDS):
        left, right = right, left ^ (_hash(right, round_keys[r]) & mask)
    return (left << half_bits) | right


def permutation(key: Array, n: int) -> Array:
    """A keyed pseudo-random permutation of [0, n), without sorting: (n,) int32."""
    if n < 1:
        raise ValueError(f"permutation of {n} elements")
    half_bits = max(1, -(-max(n - 1, 1).bit_length() // 2))
    image = feistel(key, jnp.arange(1 << (2 * half_bits), dtype=jnp.uint32), half_bits)
    keep = image < n
    slot = jnp.where(keep, jnp.cumsum(keep) - 1, n)  # n: dropped by the scatter
    return jnp.zeros((n,), jnp.int32).at[slot].set(image.astype(jnp.int32), mode="drop")
