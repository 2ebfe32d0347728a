"""The notebooks in docs/notebooks/ run headless from top to bottom and show their results.

Each runs with nbclient in a fresh kernel, in a scratch copy of ``docs/notebooks/`` next to
the repository's ``experiments/`` (the notebooks read ``../../experiments/quick.toml``), so
nothing is written into the checkout.
"""

import json
from pathlib import Path

import nbclient
import nbformat
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "docs" / "notebooks"


def execute(name: str, tmp_path: Path, report: str):
    """Run the notebook, then one added cell that prints ``report`` (an expression over the
    notebook's variables) as JSON; return the executed notebook and that report."""
    folder = tmp_path / "docs" / "notebooks"
    folder.mkdir(parents=True)
    (tmp_path / "experiments").symlink_to(ROOT / "experiments")
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    notebook.cells.append(nbformat.v4.new_code_cell(
        f"import json as _json\nprint('REPORT' + _json.dumps({report}))"))
    nbclient.NotebookClient(notebook, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(folder)}}).execute()
    printed = "".join(o.get("text", "") for o in notebook.cells[-1].outputs)
    return notebook, json.loads(printed.split("REPORT", 1)[1])


def shown(notebook, mime: str) -> list:
    """Every displayed output of the notebook's own cells of one MIME type."""
    return [o["data"][mime] for c in notebook.cells[:-1] if c.cell_type == "code"
            for o in c.outputs if mime in o.get("data", {})]


@pytest.mark.parametrize("name", ["quickstart.ipynb", "gradients.ipynb"])
def test_notebooks_are_committed_without_outputs(name):
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    assert all(not c.get("outputs") for c in notebook.cells if c.cell_type == "code"), (
        f"docs/notebooks/{name}: clear its outputs before committing")


@pytest.mark.integration
def test_quickstart_trains_and_shows_the_table_and_the_loops(tmp_path):
    notebook, report = execute("quickstart.ipynb", tmp_path, (
        '{"cycles": results.header["cycles_done"], "members": results.header["members"], '
        '"n": table.index.tolist(), "areas": table["area_mean"].tolist(), '
        '"saved": __import__("os").path.exists("quickstart_out/results.npz")}'))
    assert report["cycles"] == 3 and report["members"] == 2 and report["saved"]
    # the DataFrame: one row per cycle n = 1, 2, 3 (ensemble means), positive loop areas
    assert report["n"] == [1, 2, 3] and all(a > 0 for a in report["areas"])
    # the Results and the DataFrame show as HTML tables, the two figures as images
    tables = [h for h in shown(notebook, "text/html") if "<table" in h]
    assert len(tables) >= 2, "the Results and the DataFrame should display as tables"
    assert len(shown(notebook, "image/png")) >= 2, "the loops and A_n should show inline"


@pytest.mark.integration
def test_gradients_notebook_gives_a_nonzero_dA_dmu_that_finite_differences_confirm(tmp_path):
    """The notebook's loop has contacts held sliding at their Coulomb limit (so dA/dmu is
    not zero), and the quasi-static tangent agrees with central differences of its map."""
    notebook, report = execute("gradients.ipynb", tmp_path, (
        '{"tangent": float(tangents["d_area"][0, 0]), "fd": finite_difference, '
        '"sliding": float(tangents["sliding"][0, 0]), "area": float(tangents["area"][0, 0])}'))
    assert report["area"] > 0 and report["sliding"] > 0
    assert abs(report["tangent"]) > 1e-3 * report["area"]  # a derivative, not round-off
    np.testing.assert_allclose(report["tangent"], report["fd"], rtol=1e-4)  # 9.5e-6 measured
    assert len(shown(notebook, "image/png")) == 1
