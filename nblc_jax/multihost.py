"""Several processes of one run (`jax.distributed`): start-up, who writes, host copies of arrays.

Every process runs the same program on its own devices; `jax.devices()` lists all processes'
devices, and the mesh of `nblc_jax.sharding` spans them. An array sharded over that mesh is then
*global*: each process holds (addresses) only the shards on its own devices, so `jax.device_get`
of it fails. The host-side code of a run goes through the helpers here, which are the plain
single-process operations when there is one process:

    to_host(tree)   numpy copies of whole arrays, in every process (an all-gather across them);
    is_main()       process 0, the one that writes the run's files and prints progress;
    barrier(name)   every process waits here until all have arrived.

Every process must call `to_host` and `barrier` at the same points, in the same order, like any
other collective.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

# What `initialize` reads when it is not given the values (the launcher sets them; JAX itself
# reads only the coordinator's address, or a cluster manager's variables).
ENV_COORDINATOR, ENV_NUM_PROCESSES, ENV_PROCESS_ID = "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"


class DistributedError(RuntimeError):
    """The processes of a run could not be connected: reported in one line."""


def _env_int(name: str) -> int | None:
    raw = os.environ.get(name)
    if raw in (None, ""):
        return None
    try:
        return int(raw)
    except ValueError:
        raise DistributedError(f"${name}={raw!r} is not an integer") from None


def initialize(heartbeat_s: int | None = None, init_timeout_s: int = 300) -> None:
    """`jax.distributed.initialize` from $JAX_COORDINATOR_ADDRESS, $JAX_NUM_PROCESSES and
    $JAX_PROCESS_ID where set, the rest (or all of it) from a cluster manager JAX detects
    (SLURM, Open MPI, Kubernetes, Cloud TPU). Call it before anything touches a device.

    heartbeat_s: a process whose heartbeats stop for this long is declared dead and the others
    are stopped with an error (JAX's default, 100 s, where None). On CPU the collectives across
    processes are gloo's (jax 0.10's default `jax_cpu_collectives_implementation`). Every process
    compiles its own programs: `jax_share_binary_between_hosts` (process 0 compiles, the others
    fetch the binary) left process 1 waiting for a key process 0 never wrote, on jax 0.10.2 CPU.
    """
    kwargs: dict[str, Any] = {"initialization_timeout": init_timeout_s}
    if heartbeat_s is not None:
        kwargs["heartbeat_timeout_seconds"] = heartbeat_s
    try:
        jax.distributed.initialize(
            os.environ.get(ENV_COORDINATOR) or None, _env_int(ENV_NUM_PROCESSES), _env_int(ENV_PROCESS_ID), **kwargs)
    except (ValueError, TypeError, RuntimeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "should be defined" in first or "must be defined" in first:
            first += (f" (set ${ENV_COORDINATOR}, ${ENV_NUM_PROCESSES} and ${ENV_PROCESS_ID}, or run under a "
                      "cluster manager JAX detects, e.g. SLURM's srun)")
        raise DistributedError(f"jax.distributed.initialize failed: {first}") from None


def process_count() -> int:
    return jax.process_count()


def is_main() -> bool:
    """Whether this is process 0 (always, with one process)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process has reached `barrier(name)` (nothing with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _identity(tree):
    return tree


def _replicated(sharding) -> NamedSharding:
    if isinstance(sharding, NamedSharding):
        return sharding.update(spec=P())
    raise TypeError(f"to_host: a global array with a {type(sharding).__name__}; expected a NamedSharding")


def to_host(tree: Any) -> Any:
    """The pytree with every array leaf a numpy copy of the whole array, in every process.

    With one process (every array addressable) this is `jax.device_get`. Otherwise the leaves
    that span other processes' devices are gathered by one compiled identity whose outputs are
    replicated over their mesh (an all-gather; what
    `jax.experimental.multihost_utils.process_allgather(leaf, tiled=True)` does leaf by leaf, as
    one program for the whole tree), and each process reads its own replica. A collective:
    every process must call it with a tree of the same structure and shapes.
    """
    leaves, treedef = jax.tree.flatten(tree)
    spread = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array) and not x.is_fully_addressable]
    if not spread:
        return jax.device_get(tree)
    gathered = jax.jit(_identity, out_shardings=[_replicated(leaves[i].sharding) for i in spread])(
        [leaves[i] for i in spread])
    whole = dict(zip(spread, (np.asarray(g.addressable_data(0)) for g in gathered)))
    return jax.tree.unflatten(treedef, [whole[i] if i in whole else jax.device_get(x) for i, x in enumerate(leaves)])
