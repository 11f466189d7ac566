"""Bootstrap intervals and ordering verdicts on known inputs (pure NumPy, no model)."""

import numpy as np
import pytest

from tacmae_jax.evaluation import stats


def _bernoulli(p, n, seed):
    return (np.random.default_rng(seed).random(n) < p).astype(np.float64)


def test_bernoulli_interval_covers_truth_with_the_normal_width():
    p, n = 0.3, 400
    x = _bernoulli(p, n, seed=1)
    ci = stats.accuracy_interval(x)
    phat = x.mean()
    half = 1.959964 * np.sqrt(phat * (1 - phat) / n)  # normal approximation, in [0, 1]
    assert ci["mean"] == pytest.approx(100 * phat)
    assert ci["lo"] < 100 * p < ci["hi"]
    assert ci["lo"] < ci["mean"] < ci["hi"]
    assert (ci["hi"] - ci["lo"]) / 100 == pytest.approx(2 * half, rel=0.1)
    assert ci["lo"] / 100 == pytest.approx(phat - half, abs=0.01)
    # fixed RNG seed: the same interval every time
    assert stats.accuracy_interval(x) == ci


def test_seed_spread_widens_the_interval():
    """Two seeds far apart: the interval holds the seed-to-seed spread too."""
    a, b = _bernoulli(0.2, 300, 2), _bernoulli(0.7, 300, 3)
    one = stats.accuracy_interval(a)
    two = stats.accuracy_interval([a, b])
    assert two["mean"] == pytest.approx(100 * (a.mean() + b.mean()) / 2)
    assert two["hi"] - two["lo"] > 3 * (one["hi"] - one["lo"])
    # resampling seeds reaches (about) each seed's own accuracy
    assert two["lo"] < 100 * a.mean() + 5 and two["hi"] > 100 * b.mean() - 5


def test_verdicts_on_known_differences():
    n = 300
    good = [_bernoulli(0.8, n, s) for s in (10, 11, 12)]
    bad = [_bernoulli(0.3, n, s) for s in (20, 21, 22)]
    d = stats.paired_difference(good, bad)
    assert d["verdict"] == "holds" and d["lo"] > 0 and d["paired_seeds"]
    assert d["diff"] == pytest.approx(100 * (np.mean(good) - np.mean(bad)))
    r = stats.paired_difference(bad, good)
    assert r["verdict"] == "reversed" and r["hi"] < 0
    same = stats.paired_difference(good, good)
    assert same["verdict"] == "unresolved" and same["lo"] == same["hi"] == 0.0
    # two equally good noisy models on few frames: not resolved either way
    noisy = stats.paired_difference(_bernoulli(0.5, 40, 30), _bernoulli(0.5, 40, 31))
    assert noisy["verdict"] == "unresolved" and noisy["lo"] < 0 < noisy["hi"]
    assert stats.verdict(0.1, 2.0) == "holds" and stats.verdict(-3.0, -0.1) == "reversed"
    assert stats.verdict(0.0, 1.0) == "unresolved"


def test_pairing_over_frames_narrows_the_interval():
    """B is A with 15 of 200 frames flipped to wrong: paired on frames, a clear 7.5 points."""
    a = _bernoulli(0.6, 200, 40)
    b = a.copy()
    b[np.flatnonzero(a)[:15]] = 0
    d = stats.paired_difference(a, b)
    assert d["diff"] == pytest.approx(7.5)
    assert d["verdict"] == "holds"
    # the frames' shared difficulty cancels: far narrower than two independent intervals
    ia, ib = stats.accuracy_interval(a), stats.accuracy_interval(b)
    assert d["hi"] - d["lo"] < 0.5 * ((ia["hi"] - ia["lo"]) + (ib["hi"] - ib["lo"]))


def test_frames_of_one_press_are_drawn_together():
    """Each press's frames all right or all wrong (as a press's frames of one fabric tend to
    be): drawn by press, k copies of every frame give the interval of one frame a press, to the
    last digit; drawn one by one, the copies narrow it by about sqrt(k) as if they were new
    evidence."""
    k, presses = 4, 60
    one = [_bernoulli(0.4, presses, s) for s in (1, 2, 3)]
    other = [_bernoulli(0.6, presses, s) for s in (4, 5, 6)]
    many, many_other = np.repeat(one, k, axis=1), np.repeat(other, k, axis=1)
    press = np.repeat([f"e{i:03d}" for i in range(presses)], k)
    base = stats.accuracy_interval(one)
    assert stats.accuracy_interval(many, press) == base
    naive = stats.accuracy_interval(many)
    ratio = (base["hi"] - base["lo"]) / (naive["hi"] - naive["lo"])
    assert ratio == pytest.approx(np.sqrt(k), rel=0.2)
    # the paired difference likewise; without clusters the frames count one by one as before
    d1 = stats.paired_difference(one, other)
    dk = stats.paired_difference(many, many_other, press)
    assert (dk["lo"], dk["hi"], dk["verdict"]) == (d1["lo"], d1["hi"], d1["verdict"])
    each = np.arange(presses)
    assert stats.accuracy_interval(one, each) == stats.accuracy_interval(one)
    assert stats.paired_difference(one, other, each) == d1
    with pytest.raises(ValueError, match="one press id per frame"):
        stats.accuracy_interval(many, press[:-1])


def test_unequal_seed_counts_and_bad_shapes():
    a = [_bernoulli(0.9, 50, 1), _bernoulli(0.9, 50, 2)]
    d = stats.paired_difference(a, _bernoulli(0.1, 50, 3))
    assert not d["paired_seeds"] and d["verdict"] == "holds"
    with pytest.raises(ValueError, match="50 and 40 frames"):
        stats.paired_difference(a, _bernoulli(0.1, 40, 3))
    with pytest.raises(ValueError):
        stats.accuracy_interval(np.zeros((0,)))


def test_mean_interval_matches_the_normal_approximation():
    # 400 independent scores, half 0 and half 1: mean 0.5, standard error 0.025, so the 95%
    # interval is 0.5 +- 1.96 x 0.025 = [0.451, 0.549] to within the bootstrap's own noise.
    x = np.tile([0.0, 1.0], 200)
    r = stats.mean_interval(x)
    assert r["mean"] == 0.5 and r["n"] == 400 and r["clusters"] == 400
    assert abs(r["lo"] - 0.451) < 0.008 and abs(r["hi"] - 0.549) < 0.008
    assert stats.mean_interval(x) == r  # one fixed generator: reproducible
    assert stats.mean_interval(np.full(7, 0.3))["lo"] == pytest.approx(0.3)


def test_clustered_frames_count_as_one_press_each():
    rng = np.random.default_rng(3)
    press = rng.uniform(0.6, 0.95, size=30)  # one IoU per press
    frames = np.repeat(press, 8)  # eight identical frames a press
    ids = np.repeat(np.arange(30), 8)
    by_press = stats.mean_interval(press)
    clustered = stats.mean_interval(frames, ids)
    naive = stats.mean_interval(frames)
    # the same draws of 30 presses, and each press's frames weigh as one press: equal
    assert clustered["lo"] == pytest.approx(by_press["lo"])
    assert clustered["hi"] == pytest.approx(by_press["hi"])
    assert clustered["clusters"] == 30 and clustered["n"] == 240
    # frames taken as independent would claim an interval about sqrt(8) times narrower
    width = lambda r: r["hi"] - r["lo"]  # noqa: E731
    assert width(naive) < 0.5 * width(clustered)


def test_paired_mean_difference_and_target_verdicts():
    rng = np.random.default_rng(5)
    b = rng.uniform(0.5, 0.9, size=60)
    ahead = stats.paired_mean_difference(b + 0.05 + rng.normal(0, 0.01, 60), b)
    assert ahead["verdict"] == "holds" and 0.04 < ahead["lo"] < ahead["diff"] < ahead["hi"]
    level = stats.paired_mean_difference(b + rng.normal(0, 0.05, 60), b)
    assert level["verdict"] == "unresolved"
    assert stats.paired_mean_difference(b - 0.05, b)["verdict"] == "reversed"
    assert stats.against_target(0.86, 0.90, 0.85) == "meets"
    assert stats.against_target(0.80, 0.84, 0.85) == "misses"
    assert stats.against_target(0.83, 0.87, 0.85) == "unresolved"
    # lower is better (a fraction error at most 0.05)
    assert stats.against_target(0.02, 0.04, 0.05, higher_is_better=False) == "meets"
    assert stats.against_target(0.06, 0.08, 0.05, higher_is_better=False) == "misses"
    with pytest.raises(ValueError, match="one id per value"):
        stats.mean_interval([0.1, 0.2], [0])
    with pytest.raises(ValueError, match="no values"):
        stats.mean_interval([])


def test_too_few_independent_items_give_no_verdict():
    # Two presses both ahead: the bootstrap redraws only those two values, and its interval
    # lay above 0 ("holds", from `tacmae calibrate-contact` on two presses). Below
    # MIN_ITEMS presses (frames where no presses are given) the verdict is unresolved.
    few = stats.MIN_ITEMS - 1
    ahead = stats.paired_mean_difference([0.78, 0.79], [0.71, 0.72])
    assert ahead["lo"] > 0 and ahead["verdict"] == "unresolved" and ahead["clusters"] == 2
    assert stats.paired_mean_difference(np.full(few, 0.8), np.full(few, 0.7))["verdict"] == (
        "unresolved"
    )
    enough = stats.paired_mean_difference(
        np.linspace(0.8, 0.9, stats.MIN_ITEMS), np.linspace(0.7, 0.8, stats.MIN_ITEMS)
    )
    assert enough["verdict"] == "holds"
    # many frames of few presses: the presses count
    frames = np.repeat(np.arange(few), 10)
    right, wrong = np.ones((3, frames.size)), np.zeros((3, frames.size))
    assert stats.paired_difference(right, wrong)["verdict"] == "holds"  # 70 frames, one by one
    assert stats.paired_difference(right, wrong, frames)["verdict"] == "unresolved"
    assert stats.against_target(0.9, 0.95, 0.85, items=few) == "unresolved"  # 4 presses a kind
    assert stats.against_target(0.9, 0.95, 0.85, items=stats.MIN_ITEMS) == "meets"
    many = np.repeat(np.arange(stats.MIN_ITEMS), 10)
    right, wrong = np.ones((3, many.size)), np.zeros((3, many.size))
    assert stats.paired_difference(right, wrong, many)["verdict"] == "holds"
