"""Shared fixtures: tiny configs and models (dims 16-32, 1-2 layers, small images)."""

import os
import sys
import tempfile
from pathlib import Path

import pytest

# One persistent XLA cache for the whole session, inherited by the subprocess tests: the same
# tiny programs compile once instead of once per test.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="tacmae-xla-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))  # tests/arrays.py


@pytest.fixture(scope="session")
def tiny_cfg():
    from tacmae_jax import config

    return config.load_config(ROOT / "configs" / "tiny.py")


@pytest.fixture(scope="session")
def configs_dir():
    return ROOT / "configs"


# --- data (test_synth, test_prepare, test_loader) -----------------------------------------


@pytest.fixture(scope="session")
def tiny_data_dir(tmp_path_factory, tiny_cfg):
    """The tiny config's simulated data set, synthesized once per session (about 10 s)."""
    from tacmae_jax import sim

    return sim.synthesize(tiny_cfg, tmp_path_factory.mktemp("tinydata") / "ds", progress=False)
