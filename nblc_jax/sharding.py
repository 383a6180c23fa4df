"""Data parallelism over devices with `jax.sharding`: seeds and envs split across a device mesh.

The mesh has two axes, `("seed", "env")`, of sizes (S, D) with S * D devices:

    seeds   the vmapped seed axis is sharded over "seed" (`jax.vmap(..., spmd_axis_name="seed")`);
    envs    within a seed, every array whose leading axis is the env batch (E envs, or T * E
            transitions) is constrained to be sharded over "env" (`with_sharding_constraint`).

Nothing else changes: the losses are means over the batch and the observation statistics sums
over it, so XLA's SPMD partitioner turns them into all-reduces across the "env" axis (gradients
averaged over the data-parallel shards, normaliser statistics combined); parameters and
optimiser states stay replicated. A mesh of one device is the same program with trivial
constraints. Results agree with the unsharded program up to float reduction order.

Multi-host: call `jax.distributed.initialize()` in every process before building the mesh (see
docs/performance.md for the commands); `jax.devices()` then lists every host's devices and the
same code shards over all of them.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

SEED_AXIS, ENV_AXIS = "seed", "env"


def make_mesh(seeds: int = 1, devices: list | None = None) -> Mesh:
    """A ("seed", "env") mesh over `devices` (default: all): as many devices on the seed axis
    as divide both the device count and `seeds`, the rest on the env axis."""
    devices = jax.devices() if devices is None else list(devices)
    n = len(devices)
    s = math.gcd(n, seeds)
    return Mesh(np.asarray(devices).reshape(s, n // s), (SEED_AXIS, ENV_AXIS))


def check_divisible(mesh: Mesh, num_envs: int) -> None:
    """Raises ValueError when the env batch does not split evenly over the env axis."""
    d = mesh.shape[ENV_AXIS]
    if num_envs % d:
        raise ValueError(f"num_envs={num_envs} does not split over {d} devices on the env axis")


def env_constraint(mesh: Mesh | None):
    """tree, n -> tree with every leaf of leading size n sharded over the "env" axis.

    Identity without a mesh, and for leaves whose leading size does not divide evenly.
    """
    if mesh is None:
        return lambda tree, n: tree
    d = mesh.shape[ENV_AXIS]
    sharding = NamedSharding(mesh, P(ENV_AXIS))

    def constrain(tree: Any, n: int) -> Any:
        if n % d:
            return tree

        def one(x):
            if getattr(x, "ndim", 0) >= 1 and x.shape[0] == n:
                return jax.lax.with_sharding_constraint(x, sharding)
            return x

        return jax.tree.map(one, tree)

    return constrain


def seed_vmap(fn, mesh: Mesh | None, in_axes: Any = 0, out_axes: Any = 0):
    """jax.vmap over seeds, the seed axis sharded over the mesh's "seed" axis when given.

    For a trainer's functions pass `trainer.SEED_AXES` for their TrainState arguments and
    results (the iteration counter is shared by the seeds).
    """
    if mesh is None:
        return jax.vmap(fn, in_axes=in_axes, out_axes=out_axes)
    return jax.vmap(fn, in_axes=in_axes, out_axes=out_axes, spmd_axis_name=SEED_AXIS)


def shard_seeds(keys: jax.Array, mesh: Mesh) -> jax.Array:
    """Places per-seed keys (S, ...) with the seed axis split over the mesh's "seed" axis."""
    return jax.device_put(keys, NamedSharding(mesh, P(SEED_AXIS)))


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding of a value every device holds whole (a scalar flag, say)."""
    return NamedSharding(mesh, P())


def seed_shardings(tree: Any, axes: Any, mesh: Mesh) -> Any:
    """Shardings for a vmapped-over-seeds pytree: leaves under an `axes` entry of 0 split over
    the "seed" axis, those under None replicated. `axes` is a prefix of `tree` (for a training
    state, `trainer.SEED_AXES`).

    Pinning a program's input and output to these keeps the state's placement a fixed point of
    the training loop; left to XLA, init may replicate a leaf (a zero bias) that the training
    chunk then returns split, and the next call rejects the state.
    """
    split, whole = NamedSharding(mesh, P(SEED_AXIS)), NamedSharding(mesh, P())
    return jax.tree.map(
        lambda ax, sub: jax.tree.map(lambda _: whole if ax is None else split, sub),
        axes, tree, is_leaf=lambda x: x is None,
    )
