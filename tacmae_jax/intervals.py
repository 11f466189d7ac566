"""Bootstrap intervals of means and verdicts against 0 or a target (pure NumPy, no package
imports): the layer every other one may use, so that a data-layer tool (the contact
calibration, the signal report) reports an interval as the evaluation does.

One percentile bootstrap throughout: `RESAMPLES` draws from `default_rng(RNG_SEED)`, so a
report is reproducible. Items that share a cluster id (the frames of one press) are drawn
together. `evaluation.stats` builds the seed-and-frame intervals of accuracies on these.
"""

from __future__ import annotations

import numpy as np

RESAMPLES = 2000  # bootstrap draws per interval
RNG_SEED = 0  # every interval draws from default_rng(RNG_SEED)
LEVEL = 0.95
VERDICTS = ("holds", "reversed", "unresolved")
# A verdict rests on at least this many independent items (presses; frames where none are
# given): from fewer, a percentile bootstrap's interval is only the spread of the few values
# it redraws (two presses both ahead read "holds" whatever lies between them), so it says
# nothing about the next press, and the verdict is "unresolved".
MIN_ITEMS = 8
TARGET_VERDICTS = ("meets", "misses", "unresolved")


def draw_counts(rng: np.random.Generator, n: int, resamples: int) -> np.ndarray:
    """How often each of `n` items is drawn in each resample (n draws): int `[B, n]`."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=resamples)


def percentile(values: np.ndarray, level: float) -> tuple[float, float]:
    """The central `level` percentile interval of resampled `values`."""
    lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def verdict(lo: float, hi: float, items: int | None = None) -> str:
    """'holds' when the interval of a difference lies above 0, 'reversed' below, else
    'unresolved' (also where it was drawn from fewer than `MIN_ITEMS` independent `items`)."""
    if items is not None and items < MIN_ITEMS:
        return "unresolved"
    if lo > 0:
        return "holds"
    if hi < 0:
        return "reversed"
    return "unresolved"


# -- means of per-item scores (a detector's IoU per press) ---------------------------------


def cluster_index(n: int, clusters, item: str = "value", what: str = "id") -> np.ndarray:
    """Each of `n` items' cluster as an index in 0..C-1 (C clusters), from `clusters`, one id
    per item (each item its own cluster where None); a ValueError, naming the `item` and
    `what` an id is, where there are not `n` ids."""
    if clusters is None:
        return np.arange(n)
    c = np.asarray(clusters)
    if c.shape != (n,):
        raise ValueError(
            f"clusters must hold one {what} per {item} ({n}), got {c.size} {what}s "
            f"in shape {c.shape}"
        )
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
    ids = cluster_index(v.size, clusters)
    sums = np.bincount(ids, weights=v)
    counts = np.bincount(ids).astype(np.float64)
    draws = draw_counts(np.random.default_rng(seed), sums.size, resamples).astype(np.float64)
    lo, hi = percentile(draws @ sums / (draws @ counts), level)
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
    (`mean_interval`, clusters resampled together) and the verdict on `a > b` (unresolved
    from fewer than `MIN_ITEMS` clusters): `{"diff", "lo", "hi", "verdict", "n", "clusters"}`."""
    a, b = (np.asarray(x, np.float64).reshape(-1) for x in (a, b))
    if a.shape != b.shape:
        raise ValueError(f"the two were scored on {a.size} and {b.size} items")
    r = mean_interval(a - b, clusters, resamples=resamples, seed=seed, level=level)
    return {
        "diff": r["mean"],
        "lo": r["lo"],
        "hi": r["hi"],
        "verdict": verdict(r["lo"], r["hi"], r["clusters"]),
        "n": r["n"],
        "clusters": r["clusters"],
    }


def against_target(
    lo: float, hi: float, target: float, higher_is_better: bool = True, items: int | None = None
) -> str:
    """'meets' when the interval `[lo, hi]` lies on the good side of `target` (at or above
    it, or at or below it where lower is better), 'misses' when it lies wholly on the other
    side, else 'unresolved' (also where it was drawn from fewer than `MIN_ITEMS` independent
    `items`)."""
    if items is not None and items < MIN_ITEMS:
        return "unresolved"
    if not higher_is_better:
        lo, hi, target = -hi, -lo, -target
    if lo >= target:
        return "meets"
    if hi < target:
        return "misses"
    return "unresolved"
