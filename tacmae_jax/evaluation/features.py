"""Batched, jitted application of a function over a whole image array."""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np


def extract_batched(
    fn: Callable[[jax.Array], jax.Array], images: np.ndarray, batch_size: int
) -> np.ndarray:
    """Apply a jitted `fn` ([B, ...] -> [B, ...]) over `images` in fixed-size batches.

    Every call uses `batch_size` rows (the last batch, or a small array, is padded by
    repeating its last row), so `fn` compiles once whatever the array sizes.
    """
    n = len(images)
    if n == 0:
        raise ValueError("extract_batched got no images")
    b = batch_size
    outs = []
    for start in range(0, n, b):
        chunk = images[start : start + b]
        pad = b - len(chunk)
        if pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
        outs.append(np.asarray(jax.device_get(fn(chunk)))[: b - pad])
    return np.concatenate(outs)
