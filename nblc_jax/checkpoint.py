"""Saving and restoring the whole training state with orbax.

The TrainState pytree (all networks, optimiser states, observation statistics, Lagrange
multipliers, replay buffer, env states, RNG keys, counters) is written as one orbax checkpoint
per step, atomically: orbax writes to a temporary directory and renames it when complete, so an
interrupted save never leaves a half-written checkpoint behind.

Orbax refuses arrays of size zero (MJX data has some, e.g. `act` of a model without actuator
state), so the state is saved as the list of its non-empty leaves; restoring rebuilds the tree
from a state of the same structure, whose empty leaves carry no data anyway.

Under several processes (jax.distributed) every process calls save and restore with its part of
the global arrays: orbax writes each process's shards (state/ocdbt.process_<i>) and the
metadata from process 0, and restores each process's shards onto its devices; the directory
must be one that every process sees (one machine, or a shared file system).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp


class CheckpointMismatch(ValueError):
    """A checkpoint that does not fit the training state it is restored into."""


def _size(x) -> int:
    return int(getattr(x, "size", 1))


def _non_empty(tree: Any) -> list:
    return [x for x in jax.tree.leaves(tree) if _size(x) > 0]


class Checkpointer:
    """Keeps the newest `max_to_keep` checkpoints of a run under `directory`."""

    def __init__(self, directory: str, max_to_keep: int = 2):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, extra: dict[str, Any] | None = None) -> None:
        """Writes `state` (a pytree of arrays) and a JSON-able `extra` dict as checkpoint `step`."""
        args = {"state": ocp.args.StandardSave(_non_empty(state))}
        if extra is not None:
            args["extra"] = ocp.args.JsonSave(extra)
        self._manager.save(step, args=ocp.args.Composite(**args))
        self._manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def restore(self, like: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
        """Restores checkpoint `step` (default: newest) into the structure of `like`."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _non_empty(like))
        try:
            restored = self._manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), extra=ocp.args.JsonRestore()
                ),
            )
            fits = len(restored["state"]) == len(abstract) and all(
                x.shape == a.shape and x.dtype == a.dtype for x, a in zip(restored["state"], abstract)
            )
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; the user needs one line
            raise CheckpointMismatch(self._mismatch(step, str(e).splitlines()[0][:120] if str(e) else type(e).__name__)) from None
        if not fits:
            raise CheckpointMismatch(self._mismatch(step, "its arrays differ in number or shape"))
        leaves, treedef = jax.tree.flatten(like)
        full = iter(restored["state"])
        leaves = [x if _size(x) == 0 else next(full) for x in leaves]
        return jax.tree.unflatten(treedef, leaves), dict(restored["extra"] or {})

    def _mismatch(self, step: int, why: str) -> str:
        return (f"checkpoint {step} under {self.directory} does not fit this run's training state "
                f"(written by another version of the code, or for another config or env): {why}")

    def close(self) -> None:
        self._manager.close()


def load_arrays(directory: str, step: int) -> list:
    """The non-empty leaves of checkpoint `step` under `directory` (a run's checkpoints/), as
    numpy arrays in the order of the state's leaves: for comparing runs, whatever devices or
    processes wrote them."""
    import numpy as np

    path = os.path.join(os.path.abspath(directory), str(step), "state")
    reader = ocp.PyTreeCheckpointer()
    tree = reader.metadata(path).item_metadata.tree
    return reader.restore(path, restore_args=jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree))
