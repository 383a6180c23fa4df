"""The TensorBoard writer imports tensorboardX without torch, and leaves torch importable."""

import sys

from experiments.tb import TensorBoard, summary_writer_class


def test_tensorboardx_is_imported_without_torch_and_torch_stays_importable(tmp_path, monkeypatch):
    (tmp_path / "torch.py").write_text("IMPORTED = True\n")  # a stand-in torch that would be found
    monkeypatch.syspath_prepend(str(tmp_path))
    for name in [m for m in sys.modules if m == "tensorboardX" or m.startswith("tensorboardX.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.delitem(sys.modules, "torch", raising=False)
    summary_writer_class()
    assert "torch" not in sys.modules  # tensorboardX's writer did not import it
    import torch  # noqa: F401  (the stand-in: the absence mark is gone)

    assert sys.modules["torch"].IMPORTED
    monkeypatch.delitem(sys.modules, "torch")
    tb = TensorBoard(str(tmp_path / "tb"))
    tb.scalars({"eval/return": 1.5, "skipped": float("nan")}, 3)
    tb.close()
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert len(events) == 1 and events[0].stat().st_size > 0
