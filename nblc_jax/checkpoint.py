"""Saving and restoring the whole training state with orbax.

The TrainState pytree (all networks, optimiser states, observation statistics, Lagrange
multipliers, replay buffer, env states, RNG keys, counters) is written as one orbax checkpoint
per step, atomically: orbax writes to a temporary directory and renames it when complete, so an
interrupted save never leaves a half-written checkpoint behind.

Orbax refuses arrays of size zero (MJX data has some, e.g. `act` of a model without actuator
state), so the state is saved as its non-empty leaves; restoring rebuilds the tree from a state
of the same structure, whose empty leaves carry no data anyway.

In one process the leaves are packed, one flat array per dtype, with their shapes and dtypes
(the layout) beside them: orbax's cost is per array, and a training state has about 200 of
them (one save of the unicycle's state, 188 leaves and 2.3 MB: 0.38 s leaf by leaf, 0.06 s
packed, under cProfile on the 2-core CPU). A restore compares the layout with the state it restores into before it reads an array.
Under several processes (jax.distributed) no process holds whole arrays, so each leaf is saved
as it is: every process calls save and restore with its part of the global arrays, orbax
writes each process's shards (state/ocdbt.process_<i>) and the metadata from process 0, and
restores each process's shards onto its devices; the directory must be one that every process
sees (one machine, or a shared file system). Restore reads either form.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import tempfile
import time
import warnings
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointMismatch(ValueError):
    """A checkpoint that does not fit the training state it is restored into."""


class CheckpointWriteError(OSError):
    """A checkpoint could not be written (a full disk, a file size limit, no permission). The
    checkpoints written before it are intact: orbax finalises a step only once all of it is
    written, and deletes older steps only after that."""


class _HeldStderr:
    """Holds what is written to file descriptor 2 (Python's and native code's) while a save runs,
    and writes it out after, unless `drop()`: when a write fails, orbax's and tensorstore's
    writer threads print a traceback per failed write (some from native threads, past Python's
    hooks), and the run reports the failure in one line instead."""

    def __enter__(self):
        sys.stderr.flush()
        self._file = tempfile.TemporaryFile()
        self._saved = os.dup(2)
        os.dup2(self._file.fileno(), 2)
        self._dropped = False
        return self

    def drop(self):
        for name in ("absl", "asyncio"):  # orbax's threads log their failures until they end
            logging.getLogger(name).setLevel(logging.CRITICAL)
        # and the writes they never started are reported at exit
        warnings.filterwarnings("ignore", message="coroutine .* was never awaited", category=RuntimeWarning)
        time.sleep(0.5)  # the writer threads of the failed save finish printing into the file
        self._dropped = True

    def __exit__(self, *exc):
        sys.stderr.flush()
        os.dup2(self._saved, 2)
        os.close(self._saved)
        if not self._dropped:
            self._file.seek(0)
            os.write(2, self._file.read())
        self._file.close()
        return False


def _write_failure(e: Exception) -> str:
    """One line on why orbax's write failed: the OS error where its message carries one."""
    code = re.search(r"os_error_code='?(\d+)", str(e))
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    if code:
        return os.strerror(int(code.group(1)))
    return str(e).splitlines()[0][:160] if str(e) else type(e).__name__


def _size(x) -> int:
    return int(getattr(x, "size", 1))


def _non_empty(tree: Any) -> list:
    return [x for x in jax.tree.leaves(tree) if _size(x) > 0]


def _packable(leaves: list) -> bool:
    """Whether this process holds every leaf whole (one process: the leaves can be packed)."""
    return jax.process_count() == 1 and all(getattr(x, "is_fully_addressable", True) for x in leaves)


def _layout(leaves: list) -> list:
    """[[shape, dtype name], ...] of the leaves, as JSON."""
    return [[list(np.shape(x)), jax.numpy.dtype(x.dtype).name] for x in leaves]


def pack(leaves: list) -> dict[str, np.ndarray]:
    """The leaves on the host, ravelled and concatenated in order, one (N_d,) array per dtype d."""
    host = jax.device_get(leaves)
    groups: dict[str, list] = {}
    for x, (_, name) in zip(host, _layout(host)):
        groups.setdefault(name, []).append(np.ravel(x))
    return {name: np.concatenate(parts) for name, parts in groups.items()}


def _packed_like(layout: list) -> dict[str, np.ndarray]:
    """Zero arrays of the shapes and dtypes `pack` gives for the leaves of `layout`."""
    sizes: dict[str, int] = {}
    for shape, name in layout:
        sizes[name] = sizes.get(name, 0) + int(np.prod(shape, dtype=np.int64))
    return {name: np.zeros(n, jax.numpy.dtype(name)) for name, n in sizes.items()}


def unpack(packed: dict[str, Any], layout: list) -> list:
    """The leaves of `layout` (`_layout`) from `pack`'s arrays: the inverse of `pack`."""
    offsets = dict.fromkeys(packed, 0)
    leaves = []
    for shape, name in layout:
        n = int(np.prod(shape, dtype=np.int64))
        flat = np.asarray(packed[name])
        leaves.append(flat[offsets[name]:offsets[name] + n].reshape(shape))
        offsets[name] += n
    return leaves


class Checkpointer:
    """Keeps the newest `max_to_keep` checkpoints of a run under `directory`."""

    def __init__(self, directory: str, max_to_keep: int = 2):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, extra: dict[str, Any] | None = None) -> None:
        """Writes `state` (a pytree of arrays) and a JSON-able `extra` dict as checkpoint `step`."""
        leaves = _non_empty(state)
        if _packable(leaves):
            args = {"state": ocp.args.StandardSave(pack(leaves)), "layout": ocp.args.JsonSave(_layout(leaves))}
        else:
            args = {"state": ocp.args.StandardSave(leaves)}
        if extra is not None:
            args["extra"] = ocp.args.JsonSave(extra)
        with _HeldStderr() as held:
            try:
                self._manager.save(step, args=ocp.args.Composite(**args))
                self._manager.wait_until_finished()
            except Exception as e:  # noqa: BLE001 - orbax raises many kinds; the user needs one line
                held.drop()
                raise CheckpointWriteError(f"cannot write checkpoint {step} under {self.directory}: "
                                           f"{_write_failure(e)}") from None

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def restore(self, like: Any, step: int | None = None) -> tuple[Any, dict[str, Any]]:
        """Restores checkpoint `step` (default: newest) into the structure of `like`."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        wanted = _non_empty(like)
        packed = os.path.isdir(os.path.join(self.directory, str(step), "layout"))
        try:
            if packed:
                layout = self._manager.restore(step, args=ocp.args.Composite(layout=ocp.args.JsonRestore()))["layout"]
                if layout != _layout(wanted):
                    raise CheckpointMismatch(self._mismatch(step, "its arrays differ in number or shape"))
                abstract = _packed_like(layout)
            else:
                abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, wanted)
            restored = self._manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), extra=ocp.args.JsonRestore()
                ),
            )
            if packed:  # back on the devices the state lives on
                arrays = [jax.device_put(x, getattr(w, "sharding", None))
                          for x, w in zip(unpack(restored["state"], layout), wanted)]
            else:
                arrays = restored["state"]
            fits = len(arrays) == len(wanted) and all(
                x.shape == w.shape and x.dtype == w.dtype for x, w in zip(arrays, wanted)
            )
        except CheckpointMismatch:
            raise
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds; the user needs one line
            raise CheckpointMismatch(self._mismatch(step, str(e).splitlines()[0][:120] if str(e) else type(e).__name__)) from None
        if not fits:
            raise CheckpointMismatch(self._mismatch(step, "its arrays differ in number or shape"))
        leaves, treedef = jax.tree.flatten(like)
        full = iter(arrays)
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
    processes wrote them (packed or not)."""
    path = os.path.join(os.path.abspath(directory), str(step), "state")
    reader = ocp.PyTreeCheckpointer()
    tree = reader.metadata(path).item_metadata.tree
    arrays = reader.restore(path, restore_args=jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree))
    layout = os.path.join(os.path.dirname(path), "layout")
    if os.path.isdir(layout):
        return unpack(arrays, ocp.Checkpointer(ocp.JsonCheckpointHandler()).restore(layout))
    return arrays
