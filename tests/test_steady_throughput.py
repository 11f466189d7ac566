"""`fit` reports steady-state throughput: images/s over the steps after the first (which
compiles), in its result and in metrics.jsonl."""

import json

from arrays import ArrayLoader, toy_images

from tacmae_jax import config
from tacmae_jax.train import loop


def test_fit_reports_steady_images_per_s_without_the_compiling_step(tiny_cfg, tmp_path):
    cfg = config.replace(tiny_cfg, train={"steps": 6, "ckpt_every": 6, "log_every": 3})
    x, y = toy_images(32, seed=3)
    res = loop.fit(
        cfg,
        tmp_path / "run",
        ArrayLoader(x, y, 16),
        image_shape=(32, 32, 3),
        num_classes=4,
        progress=False,
    )
    # 5 steady steps of batch 16 in less time than the whole loop, which also compiles
    assert res.steady_images_per_s > 5 * 16 / res.train_seconds
    assert res.images_per_s == res.steady_images_per_s
    text = (tmp_path / "run" / loop.METRICS_FILE).read_text()
    lines = [json.loads(ln) for ln in text.splitlines()]
    # metrics.jsonl times from the end of step 1 on, so its images/s are steady too
    assert lines[0]["images_per_s"] is None  # step 1: nothing timed yet
    assert all(r["images_per_s"] > 0 for r in lines[1:])
