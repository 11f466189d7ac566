"""TensorBoard events beside metrics.jsonl: the loop's logged scalars, read back from the file
(a whole `tacmae pretrain` is checked the same way in test_end_to_end)."""

import jax.numpy as jnp
import pytest

from tacmae_jax import config
from tacmae_jax.train import loop, tblog


def test_metrics_log_writes_the_jsonl_scalars_as_events(tmp_path):
    tb = tblog.open_writer(tmp_path, 0, enabled=True)
    log = loop._MetricsLog(tmp_path / loop.METRICS_FILE, 2, 16, 4, None, tb)
    for step in range(1, 5):
        log.push(step, {"loss": jnp.float32(1.0 / step), "lr": jnp.float32(1e-3 * step)})
    log.flush()
    tb.close()
    rows = loop.read_metrics(tmp_path)
    got = {(tag, step): v for tag, step, v in tblog.read_scalars(tmp_path / tblog.EVENTS_DIR)}
    assert [r["step"] for r in rows] == [1, 2, 4]
    for r in rows:
        for name in ("loss", "lr"):
            assert got[(f"train/{name}", r["step"])] == pytest.approx(r[name], rel=1e-6)
    assert ("train/images_per_s", 1) not in got  # None on the first line: not logged
    assert got[("train/images_per_s", 4)] == pytest.approx(rows[-1]["images_per_s"], rel=1e-6)
    assert ("train/loss", 3) not in got  # not a logging step


def test_tensorboard_switch_off_opens_no_writer(tiny_cfg, tmp_path):
    assert tiny_cfg.train.tensorboard and config.TrainConfig().tensorboard  # on by default
    assert tblog.open_writer(tmp_path, 0, enabled=False) is None
    assert not (tmp_path / tblog.EVENTS_DIR).exists()
