"""Bootstrap intervals of accuracies and verdicts on orderings (pure NumPy).

An accuracy is measured on the same test frames by several seeds of one model: a 0/1 matrix
`correct_SxN` (seed s got frame f right). One bootstrap resample draws `S` seeds and `N`
frames with replacement and takes the mean of the resampled entries, so the interval holds
both the test-set noise and the seed-to-seed spread. Two models are compared on the same
resampled frames (and, when they have as many seeds, the same resampled seed indices: seed i
of both shares its data order and init key), which is the paired difference. The interval is
the percentile one, `RESAMPLES` draws from `default_rng(RNG_SEED)`, so a report is
reproducible. A difference whose 95% interval lies above 0 *holds*, below 0 is *reversed*,
one that straddles 0 is *unresolved*.
"""

from __future__ import annotations

import numpy as np

RESAMPLES = 2000  # bootstrap draws per interval
RNG_SEED = 0  # every interval draws from default_rng(RNG_SEED)
LEVEL = 0.95
VERDICTS = ("holds", "reversed", "unresolved")


def as_correct(correct) -> np.ndarray:
    """A list of per-seed 0/1 lists (or a 1-D vector for one seed) -> float64 `[S, N]`."""
    c = np.asarray(correct, np.float64)
    if c.ndim == 1:
        c = c[None]
    if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] < 1:
        raise ValueError(f"correct must be [seeds, frames] with both >= 1, got {c.shape}")
    return c


def _counts(rng: np.random.Generator, n: int, resamples: int) -> np.ndarray:
    """How often each of `n` items is drawn in each resample (n draws): int `[B, n]`."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=resamples)


def _resampled_means(c_SxN: np.ndarray, seeds_BxS: np.ndarray, frames_BxN: np.ndarray):
    """Mean of `c` over each resample's drawn seeds and frames: `[B]`."""
    s, n = c_SxN.shape
    per_seed_SxB = c_SxN @ frames_BxN.T / n  # each seed's accuracy on each resample's frames
    return np.einsum("bs,sb->b", seeds_BxS, per_seed_SxB) / s


def _interval(values: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def accuracy_interval(
    correct, *, resamples: int = RESAMPLES, seed: int = RNG_SEED, level: float = LEVEL
) -> dict:
    """`{"mean", "lo", "hi"}` in percent: the mean accuracy over seeds and its interval."""
    c = as_correct(correct)
    rng = np.random.default_rng(seed)
    frames = _counts(rng, c.shape[1], resamples)
    seeds = _counts(rng, c.shape[0], resamples)
    lo, hi = _interval(_resampled_means(c, seeds, frames), level)
    return {"mean": 100 * float(c.mean()), "lo": 100 * lo, "hi": 100 * hi}


def verdict(lo: float, hi: float) -> str:
    """'holds' when the interval of a difference lies above 0, 'reversed' below, else
    'unresolved'."""
    if lo > 0:
        return "holds"
    if hi < 0:
        return "reversed"
    return "unresolved"


def paired_difference(
    correct_a,
    correct_b,
    *,
    resamples: int = RESAMPLES,
    seed: int = RNG_SEED,
    level: float = LEVEL,
) -> dict:
    """Accuracy of `a` minus `b` on the same frames, in points: `{"diff", "lo", "hi",
    "verdict", "paired_seeds"}`. Seeds are resampled jointly when both have as many."""
    a, b = as_correct(correct_a), as_correct(correct_b)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"the two models were tested on {a.shape[1]} and {b.shape[1]} frames")
    rng = np.random.default_rng(seed)
    frames = _counts(rng, a.shape[1], resamples)
    seeds_a = _counts(rng, a.shape[0], resamples)
    paired = a.shape[0] == b.shape[0]
    seeds_b = seeds_a if paired else _counts(rng, b.shape[0], resamples)
    d = _resampled_means(a, seeds_a, frames) - _resampled_means(b, seeds_b, frames)
    lo, hi = _interval(d, level)
    return {
        "diff": 100 * float(a.mean() - b.mean()),
        "lo": 100 * lo,
        "hi": 100 * hi,
        "verdict": verdict(lo, hi),
        "paired_seeds": paired,
    }


# -- means of per-item scores (a detector's IoU per press) ---------------------------------
TARGET_VERDICTS = ("meets", "misses", "unresolved")


def _cluster_ids(n: int, clusters) -> np.ndarray:
    if clusters is None:
        return np.arange(n)
    c = np.asarray(clusters)
    if c.shape != (n,):
        raise ValueError(f"clusters must hold one id per value ({n}), got shape {c.shape}")
    return np.unique(c, return_inverse=True)[1].reshape(n)


def mean_interval(
    values,
    clusters=None,
    *,
    resamples: int = RESAMPLES,
    seed: int = RNG_SEED,
    level: float = LEVEL,
) -> dict:
    """The mean of per-item scores (e.g. a detector's IoU per frame) and its percentile
    bootstrap interval, in the scores' own units: `{"mean", "lo", "hi", "n", "clusters"}`.

    Items that share a `clusters` id (the frames of one press: one reference, one noise
    floor, one fabric) are resampled together, whole clusters with replacement, so that
    correlated frames do not count as independent evidence; each item is its own cluster
    when `clusters` is None. A resample's mean is over the items its drawn clusters hold."""
    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0:
        raise ValueError("mean_interval got no values")
    if not np.all(np.isfinite(v)):
        raise ValueError("mean_interval got a value that is not finite")
    ids = _cluster_ids(v.size, clusters)
    sums = np.bincount(ids, weights=v)
    counts = np.bincount(ids).astype(np.float64)
    draws = _counts(np.random.default_rng(seed), sums.size, resamples).astype(np.float64)
    lo, hi = _interval(draws @ sums / (draws @ counts), level)
    return {"mean": float(v.mean()), "lo": lo, "hi": hi, "n": int(v.size), "clusters": sums.size}


def paired_mean_difference(
    a,
    b,
    clusters=None,
    *,
    resamples: int = RESAMPLES,
    seed: int = RNG_SEED,
    level: float = LEVEL,
) -> dict:
    """Mean of `a - b` over the same items (two detectors on the same frames), its interval
    (`mean_interval`, clusters resampled together) and the verdict on `a > b`:
    `{"diff", "lo", "hi", "verdict", "n"}`."""
    a, b = (np.asarray(x, np.float64).reshape(-1) for x in (a, b))
    if a.shape != b.shape:
        raise ValueError(f"the two were scored on {a.size} and {b.size} items")
    r = mean_interval(a - b, clusters, resamples=resamples, seed=seed, level=level)
    return {
        "diff": r["mean"],
        "lo": r["lo"],
        "hi": r["hi"],
        "verdict": verdict(r["lo"], r["hi"]),
        "n": r["n"],
    }


def against_target(lo: float, hi: float, target: float, higher_is_better: bool = True) -> str:
    """'meets' when the interval `[lo, hi]` lies on the good side of `target` (at or above
    it, or at or below it where lower is better), 'misses' when it lies wholly on the other
    side, else 'unresolved'."""
    if not higher_is_better:
        lo, hi, target = -hi, -lo, -target
    if lo >= target:
        return "meets"
    if hi < target:
        return "misses"
    return "unresolved"
