"""TensorBoard scalars beside the CSVs (tensorboardX; optional at run time)."""

from __future__ import annotations

import sys


def summary_writer_class():
    """tensorboardX's SummaryWriter, imported without torch.

    tensorboardX's writer imports torch wherever it is installed, only to accept torch tensors,
    which these scalars never are: 6.3 s of the default command's 28 s warm process on a GPU
    machine with torch installed (as on Colab). Unless the process already holds torch, the
    import runs with torch marked absent (`sys.modules["torch"] = None` makes `import torch`
    raise ImportError), and the mark is removed after, so a later `import torch` works as usual.
    """
    blocked = "torch" not in sys.modules
    if blocked:
        sys.modules["torch"] = None  # type: ignore[assignment]
    try:
        from tensorboardX import SummaryWriter
    finally:
        if blocked and sys.modules.get("torch", 0) is None:
            del sys.modules["torch"]
    return SummaryWriter


class TensorBoard:
    """Scalars to `logdir`; writes nothing where logdir is None (a process other than 0)."""

    def __init__(self, logdir: str | None):
        if logdir is None:
            self._writer = None
            return
        try:
            writer = summary_writer_class()
        except ImportError:  # logging is a convenience; a run never fails for it
            self._writer = None
        else:
            self._writer = writer(logdir)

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
