"""TensorBoard scalars beside the CSVs (tensorboardX; optional at run time)."""

from __future__ import annotations


class TensorBoard:
    """Scalars to `logdir`; writes nothing where logdir is None (a process other than 0)."""

    def __init__(self, logdir: str | None):
        if logdir is None:
            self._writer = None
            return
        try:
            from tensorboardX import SummaryWriter
        except ImportError:  # logging is a convenience; a run never fails for it
            self._writer = None
        else:
            self._writer = SummaryWriter(logdir)

    def scalars(self, values: dict[str, float], step: int) -> None:
        if self._writer is None:
            return
        for k, v in values.items():
            if v == v:  # skip NaN
                self._writer.add_scalar(k, v, step)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
