"""How much class signal a data set's frames carry: a fixed texture-feature linear classifier.

Features: the power spectrum of each background-subtracted frame (`frame - reference`,
Hann-windowed, per channel, summed over channels: a GelSight's lights each have a colour, so
a slope shows as a colour change that a grey mean would cancel), averaged in `RADIAL_BINS` x
`ANGULAR_BINS` bins of spatial frequency and logged. Classifier: those features standardised
on the training rows, then softmax regression with L2 weight `L2`, fitted by `STEPS` steps of
Nesterov-accelerated gradient descent at step 1 / (Lipschitz bound of the gradient), from zero
weights. Nothing is
tuned per data set, so the number compares data sets (a simulator change, a real recording),
not models: it is a floor on what a frame's texture tells about its class.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from tacmae_jax import intervals
from tacmae_jax.data.dataset import Dataset, load_dataset

RADIAL_BINS = 12  # equal-width rings from DC (excluded) to the Nyquist frequency
ANGULAR_BINS = 8  # orientations over [0, pi), bins centred on 0, pi/8, ...
L2 = 1e-3  # weight decay of the softmax regression (per-example mean loss + L2/2 |W|^2)
STEPS = 1000  # gradient steps
_EPS = 1e-12  # floor of a bin's mean power before the log (an empty bin: a constant feature)


def _bin_index(h: int, w: int) -> np.ndarray:
    """Bin of each FFT coefficient `[h, w]` int64: ring * ANGULAR_BINS + orientation, -1 outside
    (DC and frequencies beyond the Nyquist circle)."""
    fy = np.fft.fftfreq(h)[:, None] * np.ones((1, w))
    fx = np.fft.fftfreq(w)[None, :] * np.ones((h, 1))
    r = np.sqrt(fx * fx + fy * fy) / 0.5  # 1 = Nyquist along an axis
    ring = np.ceil(r * RADIAL_BINS).astype(np.int64) - 1  # (0, 1/R] -> ring 0
    theta = np.mod(np.arctan2(fy, fx), np.pi)  # a real image's spectrum is symmetric
    orient = np.floor(theta / np.pi * ANGULAR_BINS + 0.5).astype(np.int64) % ANGULAR_BINS
    idx = ring * ANGULAR_BINS + orient
    idx[(r <= 0) | (ring >= RADIAL_BINS)] = -1
    return idx


def texture_features(diff: np.ndarray) -> np.ndarray:
    """Background-subtracted frames `[n, H, W, C]` (or `[n, H, W]`) -> log band powers
    `[n, RADIAL_BINS * ANGULAR_BINS]` float64, ring-major."""
    g = np.asarray(diff, np.float64)
    if g.ndim == 3:
        g = g[..., None]
    n, h, w, _ = g.shape
    g = g - g.mean(axis=(1, 2), keepdims=True)
    window = np.outer(np.hanning(h), np.hanning(w))[None, :, :, None]
    spectrum = np.fft.fft2(g * window, axes=(1, 2))
    power = (np.abs(spectrum) ** 2).sum(axis=-1) / (window**2).sum()
    idx = _bin_index(h, w).ravel()
    keep = idx >= 0
    nb = RADIAL_BINS * ANGULAR_BINS
    counts = np.bincount(idx[keep], minlength=nb)
    sums = np.zeros((n, nb))
    for i in range(n):  # bincount per frame: no [n, H*W, bins] one-hot
        sums[i] = np.bincount(idx[keep], weights=power[i].ravel()[keep], minlength=nb)
    return np.log(sums / np.maximum(counts, 1) + _EPS)


@dataclasses.dataclass
class LinearClassifier:
    """Standardisation and softmax weights fitted by `fit_linear`."""

    mean: np.ndarray  # [D]
    scale: np.ndarray  # [D]
    weights: np.ndarray  # [D + 1, K] (last row: bias)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Features `[n, D]` -> class indices `[n]`."""
        return np.argmax(_design(x, self) @ self.weights, axis=1)


def _design(x: np.ndarray, clf) -> np.ndarray:
    z = (np.asarray(x, np.float64) - clf.mean) / clf.scale
    return np.concatenate([z, np.ones((len(z), 1))], axis=1)


def _softmax(logits: np.ndarray) -> np.ndarray:
    e = np.exp(logits - logits.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def fit_linear(x: np.ndarray, y: np.ndarray, num_classes: int) -> LinearClassifier:
    """Softmax regression on standardised features `x [n, D]`, labels `y [n]` (fixed settings)."""
    x = np.asarray(x, np.float64)
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-8, scale, 1.0)  # constant features (empty bins) stay 0
    clf = LinearClassifier(mean, scale, np.zeros((x.shape[1] + 1, num_classes)))
    a = _design(x, clf)
    onehot = np.eye(num_classes)[np.asarray(y)]
    n = len(a)
    # the softmax loss's Hessian is at most 0.5 * A^T A / n (per class block): step 1 / L
    lipschitz = 0.5 * np.linalg.eigvalsh(a.T @ a / n)[-1] + L2
    step = 1.0 / lipschitz
    w = prev = clf.weights
    for t in range(STEPS):
        v = w + (t / (t + 3.0)) * (w - prev)  # Nesterov look-ahead
        grad = a.T @ (_softmax(a @ v) - onehot) / n + L2 * v
        prev, w = w, v - step * grad
    clf.weights = w
    return clf


def correct(clf: LinearClassifier, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Whether `clf` classifies each row of `x` as `y` says: bool `[n]`."""
    return clf.predict(x) == np.asarray(y)


def accuracy(clf: LinearClassifier, x: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean(correct(clf, x, y))) if len(y) else float("nan")


def _features(ds: Dataset) -> tuple[np.ndarray, np.ndarray, list[str]]:
    if len(ds) == 0:
        return np.zeros((0, RADIAL_BINS * ANGULAR_BINS)), np.zeros(0, np.int64), []
    diff = ds.images().astype(np.float32) - ds.references().astype(np.float32)
    return texture_features(diff / 255.0), ds.labels, ds.event_ids


# (train role, test role) pairs of the report, in its order
PAIRS = (("adequate", "adequate"), ("adequate", "partial"), ("partial", "partial"))


def signal_report(path: str | Path) -> dict:
    """Accuracy of the fixed classifier, trained on each train split and tested on each test
    split of `PAIRS`: `{"pairs": [{"train", "test", "accuracy", "accuracy_ci", "n_train",
    "n_test"}], ...}`; `accuracy_ci` is its 95% bootstrap interval over the test presses (a
    press's frames drawn together: `intervals.mean_interval`)."""
    ds = load_dataset(path)
    feats = {
        (role, split): _features(ds.select(role=role, split=split))
        for role in ("adequate", "partial")
        for split in ("train", "test")
    }
    pairs, fitted = [], {}
    for train_role, test_role in PAIRS:
        xtr, ytr, _ = feats[(train_role, "train")]
        xte, yte, events = feats[(test_role, "test")]
        acc, ci = float("nan"), [float("nan"), float("nan")]
        if len(ytr) and len(yte):
            if train_role not in fitted:
                fitted[train_role] = fit_linear(xtr, ytr, ds.num_classes)
            r = intervals.mean_interval(correct(fitted[train_role], xte, yte), events)
            acc, ci = r["mean"], [r["lo"], r["hi"]]
        pairs.append(
            {
                "train": train_role,
                "test": test_role,
                "accuracy": acc,
                "accuracy_ci": ci,
                "n_train": len(ytr),
                "n_test": len(yte),
            }
        )
    return {
        "data": str(path),
        "num_classes": ds.num_classes,
        "chance": 1.0 / ds.num_classes,
        "features": f"log FFT power, {RADIAL_BINS} radial x {ANGULAR_BINS} angular bins",
        "classifier": f"softmax regression, standardised, L2 {L2}, {STEPS} Nesterov steps",
        "pairs": pairs,
    }


def describe_signal(report: dict) -> str:
    """One line: the report's accuracies (for `tacmae synth`)."""
    def interval(p: dict) -> str:
        lo, hi = p.get("accuracy_ci", (float("nan"),) * 2)
        return "" if np.isnan(lo) else f" [{100 * lo:.1f}, {100 * hi:.1f}]"

    parts = [
        f"{p['train']}-train -> {p['test']}-test {100 * p['accuracy']:.1f}%{interval(p)}"
        for p in report["pairs"]
    ]
    return (
        f"signal (texture-feature linear classifier, chance {100 * report['chance']:.1f}%): "
        + ", ".join(parts)
    )
