"""The notebooks in notebooks/ run top to bottom at the tiny scale (TACMAE_NOTEBOOK_SCALE=tiny).

Each runs in a fresh kernel (this interpreter) in its own temporary folder, so nothing is
written into the repository; the folder is seeded with the session's tiny simulated data set,
which is what the notebooks' `sim.synthesize` call would make (it keeps a matching data set),
and 03_your_data is given the session's tiny pretraining run as its saved encoder.
Kernels inherit the environment, so the session's persistent XLA cache (conftest) is shared.
"""

import json
import shutil
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))
CELL_TIMEOUT_S = 240
KERNEL = "tacmae-nbtest"


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory):
    """A kernel spec for this interpreter, found first through JUPYTER_PATH."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    spec.joinpath("kernel.json").write_text(
        json.dumps({"argv": argv, "display_name": KERNEL, "language": "python"})
    )
    return root


def test_notebooks_exist_and_are_small():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_quickstart.ipynb", "02_mask_ratio.ipynb", "03_your_data.ipynb"} <= names
    for p in NOTEBOOKS:  # committed outputs: small PNG figures, no embedded megabytes
        assert p.stat().st_size < 400_000, p.name


# 02_mask_ratio (the sweep through the experiment API, which the tiny experiment test runs
# too) is `slow`: deselected by default, run with `-m slow`.
SLOW_NOTEBOOKS = {"02_mask_ratio"}


@pytest.mark.parametrize(
    "path",
    [
        pytest.param(p, id=p.stem, marks=[pytest.mark.slow] if p.stem in SLOW_NOTEBOOKS else [])
        for p in NOTEBOOKS
    ],
)
def test_notebook_runs_at_tiny_scale(
    path, tmp_path, monkeypatch, kernel_dir, tiny_data_dir, tiny_run
):
    monkeypatch.setenv("TACMAE_NOTEBOOK_SCALE", "tiny")
    monkeypatch.setenv("JUPYTER_PATH", str(kernel_dir))
    for var in ("TACMAE_NOTEBOOK_RUNS", "TACMAE_NOTEBOOK_SRC"):
        monkeypatch.delenv(var, raising=False)
    # 03_your_data loads a saved encoder (at full scale 01_quickstart's): the session's tiny
    # pretraining run, the same tiny.py run that 01 makes at this scale.
    monkeypatch.setenv("TACMAE_NOTEBOOK_ENCODER", str(tiny_run[0]))
    shutil.copytree(tiny_data_dir, tmp_path / "runs" / "fabrics_tiny")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name=KERNEL,
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()  # raises CellExecutionError naming the failing cell
    outputs = [o for c in nb.cells for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), "no figure was drawn"
