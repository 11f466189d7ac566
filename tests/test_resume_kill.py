"""A run killed with SIGKILL mid-training resumes to bit-identical params."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
from arrays import ArrayLoader, toy_images

from tacmae_jax import config
from tacmae_jax.train import loop

TESTS = Path(__file__).parent

CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from arrays import ArrayLoader, toy_images
    from tacmae_jax import config
    from tacmae_jax.train import loop

    class SlowLoader(ArrayLoader):
        def batch(self, step):
            if step >= 6:
                time.sleep(0.5)  # leave the parent time to kill us after a checkpoint
            return super().batch(step)

    cfg = config.load_config({cfg!r}, ["train.steps=16", "train.ckpt_every=3"])
    x, y = toy_images(64, seed=4)
    loop.fit(cfg, {workdir!r}, SlowLoader(x, y, 16), image_shape=(32, 32, 3), num_classes=4,
             progress=False)
    """
)


def test_sigkill_then_resume_matches_uninterrupted(tmp_path, configs_dir):
    workdir = tmp_path / "killed"
    script = CHILD.format(tests=str(TESTS), cfg=str(configs_dir / "tiny.py"), workdir=str(workdir))
    proc = subprocess.Popen([sys.executable, "-c", script], env={**os.environ})
    deadline = time.time() + 240
    try:
        while not (workdir / "checkpoints" / "6").is_dir():
            assert proc.poll() is None, "the child exited before it could be killed"
            assert time.time() < deadline, "no checkpoint at step 6 in time"
            time.sleep(0.1)
        time.sleep(0.7)  # now mid-way between checkpoints
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (workdir / "export").exists()

    cfg = config.load_config(configs_dir / "tiny.py", ["train.steps=16", "train.ckpt_every=3"])
    x, y = toy_images(64, seed=4)
    kwargs = dict(image_shape=(32, 32, 3), num_classes=4, progress=False)
    resumed = loop.fit(cfg, workdir, ArrayLoader(x, y, 16), **kwargs)
    assert resumed.resumed_from is not None and resumed.resumed_from >= 6
    full = loop.fit(cfg, tmp_path / "full", ArrayLoader(x, y, 16), **kwargs)
    for a, b in zip(
        jax.tree_util.tree_leaves(full.state), jax.tree_util.tree_leaves(resumed.state)
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
