"""The notebooks in notebooks/ run top to bottom at the tiny scale (TACMAE_NOTEBOOK_SCALE=tiny).

Each runs in a fresh kernel (this interpreter) in its own temporary folder, so nothing is
written into the repository; the folder is seeded with the session's tiny simulated data set,
under the name 01_quickstart's first cell gives it (the folders are named after the settings
they hold), which is what the notebooks' `sim.synthesize` call would make (it keeps a matching
data set), and 03_your_data is given the session's tiny pretraining run as its saved encoder.
The folder naming, and 03_your_data's refusal of an encoder path that holds no encoder, are
checked by running the first code cell alone (its parameters), without the notebook's work.
Kernels inherit the environment, so the session's persistent XLA cache (conftest) is shared.
"""

import json
import os
import shutil
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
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


def first_cell(name, monkeypatch, runs, edit=(), scale="tiny", encoder=""):
    """Run the first code cell of notebook `name` (its parameters) in this interpreter, with its
    outputs under `runs`, and return the variables it sets; `edit` holds (old, new) pairs that
    change its source first, as a user would."""
    nb = nbformat.read(NOTEBOOK_DIR / f"{name}.ipynb", as_version=4)
    source = next(c.source for c in nb.cells if c.cell_type == "code")
    for old, new in edit:
        assert old in source, old
        source = source.replace(old, new)
    with monkeypatch.context() as m:
        m.setenv("TACMAE_NOTEBOOK_SCALE", scale)
        m.setenv("TACMAE_NOTEBOOK_RUNS", str(runs))
        m.setenv("TACMAE_NOTEBOOK_ENCODER", str(encoder))
        m.delenv("TACMAE_NOTEBOOK_SRC", raising=False)
        variables = {}
        exec(compile(source, f"{name}, first cell", "exec"), variables)
    return variables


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
    data_dir = first_cell("01_quickstart", monkeypatch, tmp_path / "runs")["DATA_DIR"]
    shutil.copytree(tiny_data_dir, data_dir)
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


QUICKSTART_OVERRIDES = 'OVERRIDES = ["train.steps=30"]'


def test_folders_are_named_after_the_settings(tmp_path, monkeypatch):
    """Editing the settings in 01_quickstart's first cell gets new folders (a data set of other
    settings would be refused, a run of another config too); the same settings reuse them, and
    02_mask_ratio shares 01_quickstart's data set where the data settings are the same."""
    runs = tmp_path / "runs"

    def folders(name, edit=(), scale="tiny"):
        v = first_cell(name, monkeypatch, runs, edit, scale)
        return v["DATA_DIR"], v.get("RUN_DIR", v.get("WORKDIR"))

    data_dir, run_dir = folders("01_quickstart")
    assert data_dir.parent == runs and data_dir.name.startswith("fabrics_tiny_")
    assert folders("01_quickstart") == (data_dir, run_dir)
    classes = folders("01_quickstart", [(QUICKSTART_OVERRIDES, QUICKSTART_OVERRIDES.replace(
        '"]', '", "data.synth.num_classes=3"]'))])
    assert classes[0] != data_dir and classes[1] != run_dir
    steps = folders("01_quickstart", [(QUICKSTART_OVERRIDES, 'OVERRIDES = ["train.steps=31"]')])
    assert steps[0] == data_dir and steps[1] != run_dir
    sweep = folders("02_mask_ratio")
    assert sweep[0] == data_dir and sweep[1] not in (run_dir, steps[1])
    sweep_steps = folders("02_mask_ratio", [("(0.5, 0.7), 2, 30", "(0.5, 0.7), 2, 31")])
    assert sweep_steps[0] == data_dir and sweep_steps[1] != sweep[1]
    full = [folders(name, scale="full")[0] for name in ("01_quickstart", "02_mask_ratio")]
    assert full[0] == full[1] != data_dir


def test_your_data_picks_the_newest_quickstart_encoder(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    assert first_cell("03_your_data", monkeypatch, runs)["ENCODER_RUN"] is None
    for i, key in enumerate(("bbbb", "aaaa")):  # the second written is the newest
        model = runs / "01_quickstart_tiny" / f"pretrain_{key}" / "export" / "model.json"
        model.parent.mkdir(parents=True)
        model.write_text("{}")
        os.utime(model, (1e9 + i, 1e9 + i))
    newest = runs / "01_quickstart_tiny" / "pretrain_aaaa"
    assert first_cell("03_your_data", monkeypatch, runs)["ENCODER_RUN"] == newest


@pytest.mark.parametrize(
    "kind, message",
    [
        ("missing", "no such run or export folder"),
        ("empty", "holds no exported model (no model.json); has training finished?"),
        ("unfinished", "a run that has not finished"),
    ],
)
def test_your_data_refuses_an_encoder_path_without_one(tmp_path, monkeypatch, kind, message):
    """A TACMAE_NOTEBOOK_ENCODER that holds no exported encoder is an error naming the path and
    what it is (the library's words), never a cue to pretrain one instead."""
    from tacmae_jax import TacMAEError

    path = tmp_path / "given"
    if kind != "missing":
        path.mkdir()
    if kind == "unfinished":
        (path / "checkpoints").mkdir()
    with pytest.raises(TacMAEError, match="given") as e:
        first_cell("03_your_data", monkeypatch, tmp_path / "runs", encoder=path)
    assert message in str(e.value)


def test_your_data_refuses_an_experiment_folder(tmp_path, monkeypatch, kernel_dir):
    """The whole notebook, as a user runs it, given an experiment folder as its encoder: it
    stops in its first cell, saying which of the folder's runs to give, and trains nothing."""
    experiment = tmp_path / "experiment"
    (experiment / "runs" / "tacmae" / "seed0").mkdir(parents=True)
    monkeypatch.setenv("TACMAE_NOTEBOOK_SCALE", "tiny")
    monkeypatch.setenv("TACMAE_NOTEBOOK_ENCODER", str(experiment))
    monkeypatch.setenv("JUPYTER_PATH", str(kernel_dir))
    for var in ("TACMAE_NOTEBOOK_RUNS", "TACMAE_NOTEBOOK_SRC"):
        monkeypatch.delenv(var, raising=False)
    nb = nbformat.read(NOTEBOOK_DIR / "03_your_data.ipynb", as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT_S,
        kernel_name=KERNEL,
        resources={"metadata": {"path": str(tmp_path)}},
    )
    with pytest.raises(nbclient.exceptions.CellExecutionError) as e:
        client.execute()
    assert e.value.ename == "TacMAEError"
    assert e.value.evalue == (
        f"{experiment}: an experiment folder; load one of its runs, e.g. "
        f"{experiment / 'runs' / 'tacmae' / 'seed0'}"
    )
    first = next(i for i, c in enumerate(nb.cells) if c.cell_type == "code")
    assert [o.output_type for o in nb.cells[first].outputs] == ["error"]
    assert not (tmp_path / "runs").exists()  # nothing simulated, prepared or pretrained
