"""Adequate/partial selection and train/val/test splits by contact event.

Selection as in the paper: a frame is *adequate* contact when its contact fraction is above
`adequate_min` (50%); from each event `partial_per_event` (3) frames are drawn at random
among those in `[partial_min, partial_max]` (10%-40%) as *partial* contact; other frames are
dropped. Events (never single frames) go to train/val/test in the ratio `split` (7:2:1),
stratified by class (and, for simulated data, by full/partial reach), reproducible by seed.
"""

from __future__ import annotations

import math
import zlib
from collections import defaultdict
from collections.abc import Sequence

import numpy as np

from tacmae_jax.config import SelectConfig
from tacmae_jax.data.dataset import SPLITS


def select_frames(fractions: Sequence[float], cfg: SelectConfig, key: str) -> list[str]:
    """Role of each frame of one event: 'adequate', 'partial' or '' (dropped).

    The partial draw uses `default_rng([cfg.seed, crc32(key)])`, so it depends on the event
    only, not on the order events are processed in.
    """
    roles = ["adequate" if f > cfg.adequate_min else "" for f in fractions]
    pool = [i for i, f in enumerate(fractions) if cfg.partial_min <= f <= cfg.partial_max]
    if pool:
        rng = np.random.default_rng([cfg.seed, zlib.crc32(key.encode())])
        for i in rng.choice(pool, size=min(len(pool), cfg.partial_per_event), replace=False):
            roles[int(i)] = "partial"
    return roles


def split_counts(n: int, ratios: Sequence[float]) -> list[int]:
    """Largest-remainder rounding of `n * ratios` (ties to the earlier split)."""
    exact = [n * r for r in ratios]
    counts = [math.floor(x) for x in exact]
    order = sorted(range(len(ratios)), key=lambda s: (-(exact[s] - counts[s]), s))
    for s in order[: n - sum(counts)]:
        counts[s] += 1
    return counts


def _group_counts(sizes: dict, ratios: Sequence[float], rng: np.random.Generator) -> dict:
    """Per-group split counts: each within rounding of its own ratio, totals matching the
    rounded global ratio where the groups allow (controlled rounding)."""
    target = split_counts(sum(sizes.values()), ratios)
    floors = {g: [math.floor(n * r) for r in ratios] for g, n in sizes.items()}
    deficit = [target[s] - sum(f[s] for f in floors.values()) for s in range(len(ratios))]
    names = sorted(sizes)
    out = {}
    for i in rng.permutation(len(names)):
        g = names[i]
        c = list(floors[g])
        frac = [sizes[g] * r - c[s] for s, r in enumerate(ratios)]
        open_ = [s for s in range(len(ratios)) if ratios[s] > 0]
        for s in sorted(open_, key=lambda s: (-deficit[s], -frac[s], s))[: sizes[g] - sum(c)]:
            c[s] += 1
            deficit[s] -= 1
        out[g] = c
    return out


def assign_splits(
    events: Sequence[tuple[str, str, str]], ratios: Sequence[float], seed: int
) -> dict[str, str]:
    """`{event_id: split}` for `(event_id, class, stratum)` triples, reproducible by seed.

    Within a stratum (e.g. full vs partial reach) each class gets its events split within
    rounding of `ratios`, and the stratum's totals match the rounded ratio.
    """
    rng = np.random.default_rng([seed, 7])
    strata: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for eid, cls, stratum in events:
        strata[stratum][cls].append(eid)
    out = {}
    for stratum in sorted(strata):
        groups = strata[stratum]
        counts = _group_counts({g: len(v) for g, v in groups.items()}, ratios, rng)
        for g in sorted(groups):
            ids = sorted(groups[g])
            ids = [ids[i] for i in rng.permutation(len(ids))]
            start = 0
            for split, c in zip(SPLITS, counts[g], strict=True):
                out.update({eid: split for eid in ids[start : start + c]})
                start += c
    return out
