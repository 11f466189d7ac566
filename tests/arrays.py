"""In-memory data for the core tests (no files, no simulator): a learnable toy task."""

from __future__ import annotations

import numpy as np


def toy_images(n: int, hw=(32, 32), channels=3, num_classes=4, seed=0):
    """Images whose class sets the stripe frequency, plus noise: float32 [n,H,W,C] in [0,1]."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, num_classes, n).astype(np.int32)
    h, w = hw
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    imgs = np.empty((n, h, w, channels), np.float32)
    for i, lab in enumerate(labels):
        phase = rng.uniform(0, 2 * np.pi)
        freq = 2 * np.pi * (lab + 1) / 16.0
        base = 0.5 + 0.4 * np.sin(freq * xx + phase + 0.3 * lab * yy / h)
        imgs[i] = base[..., None] + 0.05 * rng.standard_normal((h, w, channels))
    return np.clip(imgs, 0, 1), labels


class ArrayLoader:
    """Deterministic in step: the batch at step s never depends on where iteration began."""

    def __init__(self, images, labels, batch_size, seed=0):
        self.images, self.labels, self.batch_size, self.seed = images, labels, batch_size, seed

    def batch(self, step: int):
        n, b = len(self.images), self.batch_size
        per_epoch = n // b
        epoch, i = divmod(step, per_epoch)
        order = np.random.default_rng([self.seed, epoch]).permutation(n)
        idx = order[i * b : (i + 1) * b]
        return {"image": self.images[idx], "label": self.labels[idx]}

    def iterate(self, start_step=0, num_steps=None):
        step = start_step
        while num_steps is None or step < start_step + num_steps:
            yield step, self.batch(step)
            step += 1


def pretrain_fns(cfg, image_shape=(32, 32, 3), num_classes=4):
    """New `(init(key) -> state, step(state, batch, key))` of `cfg.model`'s pretraining, the
    pair `replicas.run_replicas` takes (the experiment's vmapped-seed trainer)."""
    from tacmae_jax.experiments.groups import pretrain_functions
    from tacmae_jax.models.tacmae import TacMAE

    return pretrain_functions(TacMAE.from_config(cfg.model, image_shape, num_classes), cfg)
