"""Saving and restoring the whole training state with orbax.

The TrainState pytree (all networks, optimiser states, observation statistics, Lagrange
multipliers, replay buffer, env states, RNG keys, counters) is written as one orbax checkpoint
per step, atomically: orbax writes to a temporary directory and renames it when complete, so an
interrupted save never leaves a half-written checkpoint behind.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    """Keeps the newest `max_to_keep` checkpoints of a run under `directory`."""

    def __init__(self, directory: str, max_to_keep: int = 2):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, extra: dict[str, Any] | None = None) -> None:
        """Writes `state` (a pytree of arrays) and a JSON-able `extra` dict as checkpoint `step`."""
        args = {"state": ocp.args.StandardSave(state)}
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
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        restored = self._manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), extra=ocp.args.JsonRestore()
            ),
        )
        return restored["state"], dict(restored["extra"] or {})

    def close(self) -> None:
        self._manager.close()
