"""Batched, jitted application of a function over a whole image array."""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import numpy as np

from tacmae_jax.train import preemption


def extract_batched(
    fn: Callable[..., jax.Array], images: np.ndarray, batch_size: int, *extra: np.ndarray
):
    """Apply a jitted `fn` ([B, ...] -> [B, ...], or a tuple of such; None entries pass
    through) over `images` in fixed-size batches.

    Every call uses `batch_size` rows (the last batch, or a small array, is padded by
    repeating its last row), so `fn` compiles once whatever the array sizes. Arrays in
    `extra` (e.g. a per-image visible set `[n, N]`) are cut alongside: `fn(images_b, *extra_b)`.
    """
    n = len(images)
    if n == 0:
        raise ValueError("extract_batched got no images")
    if any(len(e) != n for e in extra):
        raise ValueError("extract_batched: extra arrays must have one row per image")
    b = batch_size
    outs = _Fetched()
    for start in range(0, n, b):
        chunks = [a[start : start + b] for a in (images, *extra)]
        pad = b - len(chunks[0])
        if pad:
            chunks = [np.concatenate([c, np.repeat(c[-1:], pad, axis=0)]) for c in chunks]
        outs.add(fn(*chunks), b - pad)
    return _concat(outs.done())


def visible_buckets(num_patches: int) -> int:
    """The step of the token counts `extract_visible` compiles for: a quarter of the patches
    (at most four programs per model), at least one."""
    return max(1, math.ceil(num_patches / 4))


def extract_visible(
    fn: Callable[..., jax.Array], images: np.ndarray, keep: np.ndarray, batch_size: int
):
    """Apply a jitted patch model `fn(images [B, H, W, C], ids_keep [B, K], valid [B, K])` to
    each image's visible set `keep` [n, N] (bool), computing only about as many tokens as the
    sets hold, not all N.

    Images are taken in order of their visible count, so that a batch holds sets of similar
    size; each batch runs with K = its largest set rounded up to a multiple of
    `visible_buckets(N)` (at most four shapes compile), the visible patches first in patch
    order, padded with hidden ones marked invalid. Results come back in the input order; a
    row's result does not depend on the rows it was batched with, up to float rounding."""
    n, num = keep.shape
    if len(images) != n:
        raise ValueError("extract_visible: one visible set per image")
    if n == 0:
        raise ValueError("extract_visible got no images")
    keep = np.asarray(keep, bool)
    counts = keep.sum(axis=1)
    order = np.argsort(counts, kind="stable")
    step = visible_buckets(num)
    b = batch_size
    outs = _Fetched()
    for start in range(0, n, b):
        rows = order[start : start + b]
        k = min(num, max(step, math.ceil(int(counts[rows].max()) / step) * step))
        ids = np.argsort(~keep[rows], axis=1, kind="stable")[:, :k].astype(np.int32)
        valid = np.take_along_axis(keep[rows], ids, axis=1)
        x = images[rows]
        pad = b - len(rows)
        if pad:
            x, ids, valid = (
                np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in (x, ids, valid)
            )
        outs.add(fn(x, ids, valid), len(rows))
    inverse = np.empty(n, np.int64)
    inverse[order] = np.arange(n)
    return jax.tree_util.tree_map(lambda a: a[inverse], _concat(outs.done()))


class _Fetched:
    """Results of batches brought to the host one batch behind: a batch is fetched after the
    next one is dispatched, so that the host cuts and pads batch i + 1 while the device runs
    batch i (JAX dispatches asynchronously), and at most two are in flight."""

    def __init__(self):
        self.outs: list = []
        self.pending = None

    def add(self, out, rows: int) -> None:
        preemption.check()  # on a thread of `replicas.on_threads`: a stop asked for meanwhile
        if self.pending is not None:
            self.outs.append(_head(*self.pending))
        self.pending = (out, rows)

    def done(self) -> list:
        if self.pending is not None:
            self.outs.append(_head(*self.pending))
            self.pending = None
        return self.outs


def _head(out, rows: int):
    """The first `rows` rows of every array of a (possibly tuple) result, on the host."""
    return jax.tree_util.tree_map(lambda o: np.asarray(o)[:rows], jax.device_get(out))


def _concat(outs: list):
    return jax.tree_util.tree_map(lambda *parts: np.concatenate(parts), *outs)
