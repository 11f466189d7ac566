"""Bootstrap intervals of accuracies and verdicts on orderings (pure NumPy; the generic
resampling, and intervals of per-item means, are `tacmae_jax.intervals`).

An accuracy is measured on the same test frames by several seeds of one model: a 0/1 matrix
`correct_SxN` (seed s got frame f right). One bootstrap resample draws `S` seeds and the test
frames with replacement and takes the mean of the resampled entries, so the interval holds
both the test-set noise and the seed-to-seed spread. The frames are drawn by press where
`clusters` gives each frame's press (a press's frames share its fabric, reference and
depth sweep, and a model gets them right or wrong together: drawn one by one they would count
as independent evidence, and the interval would be too narrow); each frame is its own press
otherwise. Two models are compared on the same resampled frames (and, when they have as many
seeds, the same resampled seed indices: seed i of both shares its data order and init key),
which is the paired difference. The interval is
the percentile one, `RESAMPLES` draws from `default_rng(RNG_SEED)`, so a report is
reproducible. A difference whose 95% interval lies above 0 *holds*, below 0 is *reversed*,
one that straddles 0, or that rests on fewer than `MIN_ITEMS` presses, is *unresolved*.
"""

from __future__ import annotations

import numpy as np

from tacmae_jax.intervals import (  # noqa: F401  (re-exported: the one place of each)
    LEVEL,
    MIN_ITEMS,
    RESAMPLES,
    RNG_SEED,
    TARGET_VERDICTS,
    VERDICTS,
    against_target,
    cluster_index,
    mean_interval,
    paired_mean_difference,
    verdict,
)
from tacmae_jax.intervals import draw_counts as _counts
from tacmae_jax.intervals import percentile as _interval


def as_correct(correct) -> np.ndarray:
    """A list of per-seed 0/1 lists (or a 1-D vector for one seed) -> float64 `[S, N]`."""
    c = np.asarray(correct, np.float64)
    if c.ndim == 1:
        c = c[None]
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 1:
        raise ValueError(f"correct must be [seeds, frames] with both >= 1, got {c.shape}")
    return c


def _resampled_means(c_SxN: np.ndarray, seeds_BxS: np.ndarray, frames_BxN: np.ndarray):
    """Mean of `c` over each resample's drawn seeds and frames (`frames_BxN`: how often each
    frame is drawn): `[B]`."""
    s = c_SxN.shape[0]
    # each seed's accuracy on each resample's frames
    per_seed_SxB = c_SxN @ frames_BxN.T / frames_BxN.sum(axis=1)
    return np.einsum("bs,sb->b", seeds_BxS, per_seed_SxB) / s


def _frame_draws(rng: np.random.Generator, n: int, clusters, resamples: int) -> np.ndarray:
    """How often each of `n` frames is drawn in each resample, `[B, n]`: frames one by one
    (n draws), or with `clusters` (one press id per frame) whole presses, as many draws as
    there are presses, each frame drawn as often as its press."""
    if clusters is None:
        return _counts(rng, n, resamples)
    press_of = press_index(clusters, n)
    return _counts(rng, int(press_of.max()) + 1, resamples)[:, press_of]


def press_index(clusters, n: int) -> np.ndarray:
    """Each of `n` frames' press as an index in 0..P-1 (P presses), from `clusters`, one
    press id per frame (`intervals.cluster_index`); a ValueError where there are not `n`."""
    return cluster_index(n, clusters, "frame", "press id")


def accuracy_interval(
    correct,
    clusters=None,
    *,
    resamples: int = RESAMPLES,
    seed: int = RNG_SEED,
    level: float = LEVEL,
) -> dict:
    """`{"mean", "lo", "hi"}` in percent: the mean accuracy over seeds and its interval, the
    frames drawn by press where `clusters` gives each frame's press."""
    c = as_correct(correct)
    rng = np.random.default_rng(seed)
    frames = _frame_draws(rng, c.shape[1], clusters, resamples)
    seeds = _counts(rng, c.shape[0], resamples)
    lo, hi = _interval(_resampled_means(c, seeds, frames), level)
    return {"mean": 100 * float(c.mean()), "lo": 100 * lo, "hi": 100 * hi}


def paired_difference(
    correct_a,
    correct_b,
    clusters=None,
    *,
    resamples: int = RESAMPLES,
    seed: int = RNG_SEED,
    level: float = LEVEL,
) -> dict:
    """Accuracy of `a` minus `b` on the same frames, in points: `{"diff", "lo", "hi",
    "verdict", "paired_seeds"}`. Seeds are resampled jointly when both have as many; the
    frames by press where `clusters` gives each frame's press. From fewer than `MIN_ITEMS`
    presses (frames, without `clusters`) the verdict is unresolved."""
    a, b = as_correct(correct_a), as_correct(correct_b)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"the two models were tested on {a.shape[1]} and {b.shape[1]} frames")
    rng = np.random.default_rng(seed)
    frames = _frame_draws(rng, a.shape[1], clusters, resamples)
    seeds_a = _counts(rng, a.shape[0], resamples)
    paired = a.shape[0] == b.shape[0]
    seeds_b = seeds_a if paired else _counts(rng, b.shape[0], resamples)
    d = _resampled_means(a, seeds_a, frames) - _resampled_means(b, seeds_b, frames)
    lo, hi = _interval(d, level)
    items = a.shape[1] if clusters is None else len(np.unique(np.asarray(clusters)))
    return {
        "diff": 100 * float(a.mean() - b.mean()),
        "lo": 100 * lo,
        "hi": 100 * hi,
        "verdict": verdict(lo, hi, items),
        "paired_seeds": paired,
    }
