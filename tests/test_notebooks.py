"""The notebooks (notebooks/*.ipynb) run top to bottom at their "test" budget.

No Jupyter kernel is started: each notebook's code cells are exec'd in order in a fresh namespace
of this process (matplotlib's Agg backend), so the imports, the XLA flags and JAX's compilation
cache of the session (tests/conftest.py) are shared. All notebooks run in one temporary working
directory, in order, so a later one finds the run directory an earlier one wrote (02 and 03 reuse
01's run), as a user's would; each one, run alone, trains what it needs itself.
"""

import json
import linecache
import pathlib
import warnings

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# One unit on one xdist worker (with --dist loadgroup), in order: 02 and 03 then reuse 01's run.
with warnings.catch_warnings():  # the mark is xdist's: unregistered under -p no:xdist
    warnings.simplefilter("ignore", pytest.PytestUnknownMarkWarning)
    pytestmark = pytest.mark.xdist_group("notebooks")
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def code_cells(path):
    nb = json.loads(path.read_text())
    return [c for c in nb["cells"] if c["cell_type"] == "code"]


def source(cell) -> str:
    return "".join(cell["source"])


def test_the_notebooks_are_stored_without_outputs_and_are_plain_python():
    assert [p.name[:3] for p in NOTEBOOKS] == ["01_", "02_", "03_", "04_", "05_"]
    for path in NOTEBOOKS:
        for i, cell in enumerate(code_cells(path)):
            assert cell["outputs"] == [] and cell["execution_count"] is None, f"{path.name} cell {i}: outputs stored"
            magic = [line for line in source(cell).splitlines() if line.lstrip()[:1] in ("!", "%")]
            assert not magic, f"{path.name} cell {i}: shell or IPython magic {magic[0]!r}"
            compile(source(cell), f"{path.name} cell {i}", "exec")
        assert 'os.environ.get("NBLC_NOTEBOOK_BUDGET"' in source(code_cells(path)[0]), path.name


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("notebooks")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_a_notebook_runs_top_to_bottom_at_the_test_budget(path, workdir, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    monkeypatch.chdir(workdir)
    monkeypatch.setenv("NBLC_NOTEBOOK_BUDGET", "test")
    namespace = {"__name__": "__main__"}
    for i, cell in enumerate(code_cells(path)):
        name = f"<{path.name} code cell {i}>"
        src = source(cell)
        linecache.cache[name] = (len(src), None, src.splitlines(True), name)  # readable tracebacks
        try:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*non-interactive.*")  # plt.show() under Agg
                exec(compile(src, name, "exec"), namespace)
        except Exception as e:
            raise AssertionError(f"{path.name}: code cell {i} failed: {type(e).__name__}: {e}") from e
        finally:
            plt.close("all")
