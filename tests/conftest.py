"""Shared fixtures: tiny configs and models (dims 16-32, 1-2 layers, small images)."""

import contextlib
import fcntl
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

# One persistent XLA cache for the whole session, inherited by the subprocess tests: the same
# tiny programs compile once instead of once per test.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="tacmae-xla-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
# The suite is mostly XLA compilation of toy models, whose run time does not matter: LLVM -O0
# for every program (configs/tiny.py sets the same for the training programs, which pass their
# own option), inherited by the subprocess tests.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    os.environ["XLA_FLAGS"] = flags.strip()

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))  # tests/arrays.py


@pytest.fixture(scope="session")
def tiny_cfg():
    from tacmae_jax import config

    return config.load_config(ROOT / "configs" / "tiny.py")


@pytest.fixture(scope="session")
def configs_dir():
    return ROOT / "configs"


def _load_bench(name: str):
    """`bench/<name>.py` as a module (registered in `sys.modules`: its dataclasses look
    their module up there), loaded once per session."""
    import importlib.util

    key = f"bench_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, ROOT / "bench" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[key] = mod
        try:
            spec.loader.exec_module(mod)
        except BaseException:
            del sys.modules[key]
            raise
    return sys.modules[key]


@pytest.fixture(scope="session")
def bench_script():
    """Loader of the bench scripts the tests run: `bench_script("dots").main([...])`."""
    return _load_bench


# --- data (test_synth, test_prepare, test_loader) -----------------------------------------


@contextlib.contextmanager
def _once_per_run(tmp_path_factory, name: str):
    """A folder for a session fixture's output, and whether it is still to be made.

    Serially that is a fresh folder. Under pytest-xdist each worker is its own session and
    would make the fixture again: the workers of one run share the parent of their base temp
    folders, so the first worker to ask makes it there (holding a lock the others wait on) and
    the others reuse it. Only for fixtures that the tests read and never change."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        yield tmp_path_factory.mktemp(name), True
        return
    root = tmp_path_factory.getbasetemp().parent
    folder, done = root / f"shared-{name}", root / f"shared-{name}.done"
    with open(root / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if done.exists():
            yield folder, False
            return
        shutil.rmtree(folder, ignore_errors=True)  # left by a worker that failed to make it
        folder.mkdir()
        yield folder, True
        done.touch()


@pytest.fixture(scope="session")
def tiny_data_dir(tmp_path_factory, tiny_cfg):
    """The tiny config's simulated data set, synthesized once per run (about 10 s)."""
    from tacmae_jax import sim

    with _once_per_run(tmp_path_factory, "tinydata") as (folder, make):
        if make:
            sim.synthesize(tiny_cfg, folder / "ds", progress=False)
    return folder / "ds"


# --- runs (test_end_to_end, test_transfer, test_notebooks) ------------------------------------


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, configs_dir):
    """`tacmae pretrain` of the tiny config without --data (it simulates its own data set into
    `<run>/data`), once per session: test_end_to_end checks the run, test_transfer fine-tunes
    and classifies with its encoder, and 03_your_data loads it as the saved encoder.
    Returns the run folder and the argv that made it."""
    from tacmae_jax import cli

    run = tmp_path_factory.mktemp("pretrain") / "run"
    argv = ["pretrain", "--config", str(configs_dir / "tiny.py"), "--workdir", str(run), "--quiet"]
    assert cli.main(argv) == 0
    return run, argv


@pytest.fixture(scope="session")
def easy_data_dir(tmp_path_factory, tiny_cfg):
    """A data set in the on-disk format where learning is certain: 4 classes of presses whose
    contact disk has the class's own colour (red, green, blue, yellow) on a grey gel, 10
    presses per class growing from 5% to 85% of the field, written through the data writer."""
    import numpy as np

    from tacmae_jax.data.writer import DatasetWriter

    colours = [(200, 60, 60), (60, 200, 60), (60, 60, 200), (200, 200, 60)]
    h, w = tiny_cfg.data.image_size
    yy, xx = np.mgrid[:h, :w]
    rng = np.random.default_rng(0)
    out = tmp_path_factory.mktemp("easydata") / "ds"
    names = ["red", "green", "blue", "yellow"]
    with DatasetWriter(out, tiny_cfg, source="prepare", class_names=names) as wr:
        for label, colour in enumerate(colours):
            for e in range(10):
                ref = np.clip(128 + rng.normal(0, 4, (h, w, 3)), 0, 255).astype(np.uint8)
                cy, cx = h / 2 + rng.uniform(-2, 2), w / 2 + rng.uniform(-2, 2)
                frames, fractions = [], []
                for share in (0.05, 0.15, 0.25, 0.35, 0.6, 0.85):
                    disk = (yy - cy) ** 2 + (xx - cx) ** 2 <= share * h * w / np.pi
                    f = ref.copy()
                    f[disk] = np.clip(np.array(colour) + rng.normal(0, 8, (disk.sum(), 3)), 0, 255)
                    frames.append(f)
                    fractions.append(float(disk.mean()))
                wr.add_event(f"{names[label]}_{e:02d}", label, "", ref, frames, fractions)
        return wr.commit()


# Rough seconds of the largest groups below (the sum of their tests' `--durations=0` times on
# 2 workers, a 2-vCPU Zen 3, 2026-12-24: 906 s in all, so about 453 s a worker; the run took
# 468 s). A worker starts them first, so no long group is left to the end while the other
# sits idle.
_GROUP_SECONDS = {
    "test_faults": 126,
    "test_end_to_end": 98,  # the tiny experiment (90-105 s alone)
    "test_evaluation": 86,
    "test_contact": 72,
    "test_train": 70,
    "tiny_run": 59,  # tiny_run, 3 notebooks, the transfer study, pretrain + probe
    "test_distributed": 35,
    "test_tuning": 31,
    "test_core": 30,
    "test_bench": 27,
}


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (pyproject's addopts: `-n 2 --dist loadgroup`) a worker gets whole
    groups: the tests that use the session's tiny pretraining run (`tiny_run`, which a worker
    would otherwise train again, and which some of them run and probe in place) share one
    group, and every other test goes with its module, so module fixtures are made once. On the
    workers the largest groups come first (`--no-loadscope-reorder` keeps this order); a
    serial run (`-n 0`) keeps the collection order."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    groups = {}
    for item in items:
        group = "tiny_run" if "tiny_run" in item.fixturenames else item.module.__name__
        item.add_marker(pytest.mark.xdist_group(group))
        groups[item.nodeid] = group
    if hasattr(config, "workerinput"):  # an xdist worker: every worker sorts alike
        items.sort(key=lambda it: -_GROUP_SECONDS.get(groups[it.nodeid], 0))
