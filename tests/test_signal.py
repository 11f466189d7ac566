"""The data-signal report: texture features of known images, the fixed linear classifier."""

import json

import numpy as np
import pytest

from tacmae_jax.data import signal

H = W = 64


def _grating(kx: int, ky: int, phase: float = 0.0, channels: int = 3) -> np.ndarray:
    """A sinusoid with kx, ky cycles per field, the same in every channel `[H, W, C]`."""
    y, x = np.mgrid[0:H, 0:W]
    g = 0.05 * np.cos(2 * np.pi * (kx * x / W + ky * y / H) + phase)
    return np.repeat(g[..., None], channels, axis=-1)


@pytest.mark.parametrize(
    "kx, ky, orient",
    [(16, 0, 0), (0, 16, 4), (11, 11, 2), (-11, 11, 6), (4, 0, 0), (25, 0, 0)],
)
def test_grating_power_lands_in_its_radial_and_angular_bin(kx, ky, orient):
    f = signal.texture_features(_grating(kx, ky)[None])[0]
    assert f.shape == (signal.RADIAL_BINS * signal.ANGULAR_BINS,)
    r = np.hypot(kx, ky) / (W / 2)  # 1 = Nyquist
    ring = int(np.ceil(r * signal.RADIAL_BINS)) - 1
    assert int(np.argmax(f)) == ring * signal.ANGULAR_BINS + orient
    # the Hann window leaks little: the peak is far above the bins away from it
    assert f.max() - np.median(f) > 8.0


def test_features_ignore_the_mean_and_do_not_cancel_opposite_colours():
    g = _grating(8, 0)
    assert np.allclose(signal.texture_features(g[None]), signal.texture_features(g[None] + 0.3))
    # a slope seen as red up / blue down (a GelSight's coloured lights): grey mean is flat
    opposite = g * np.array([1.0, 0.0, -1.0])
    assert np.allclose(opposite.mean(axis=-1), 0.0)
    f = signal.texture_features(opposite[None])[0]
    assert np.argmax(f) == int(np.ceil(8 / 32 * signal.RADIAL_BINS) - 1) * signal.ANGULAR_BINS


def _textures(n_per_class: int, rng: np.random.Generator, classes=((6, 0), (0, 6), (14, 14))):
    """Noisy gratings of a few classes at random phase and +-1 cycle of frequency jitter."""
    x, y = [], []
    for label, (kx, ky) in enumerate(classes):
        for _ in range(n_per_class):
            jx, jy = rng.integers(-1, 2, 2) * (kx != 0, ky != 0)
            img = _grating(kx + jx, ky + jy, rng.uniform(0, 2 * np.pi))
            x.append(img + 0.02 * rng.standard_normal(img.shape))
            y.append(label)
    return signal.texture_features(np.array(x)), np.array(y)


def test_classifier_separates_distinct_textures_and_is_at_chance_on_shuffled_labels():
    rng = np.random.default_rng(0)
    xtr, ytr = _textures(40, rng)
    xte, yte = _textures(40, rng)
    clf = signal.fit_linear(xtr, ytr, 3)
    assert signal.accuracy(clf, xtr, ytr) == 1.0
    assert signal.accuracy(clf, xte, yte) == 1.0
    # the same textures, labels shuffled at training: nothing to learn
    accs = [
        signal.accuracy(signal.fit_linear(xtr, rng.permutation(ytr), 3), xte, yte) for _ in range(5)
    ]
    assert 0.15 < np.mean(accs) < 0.52  # chance 1/3, 120 test frames, 5 draws


def test_fit_is_deterministic_and_handles_constant_features():
    rng = np.random.default_rng(1)
    x, y = _textures(10, rng)
    x[:, 0] = 3.0  # a constant feature (an empty bin) must not break standardisation
    a, b = signal.fit_linear(x, y, 3), signal.fit_linear(x, y, 3)
    assert np.array_equal(a.weights, b.weights) and np.all(np.isfinite(a.weights))


def test_report_on_the_tiny_data_set(tiny_data_dir, tmp_path):
    r = signal.signal_report(tiny_data_dir)
    assert [(p["train"], p["test"]) for p in r["pairs"]] == list(signal.PAIRS)
    assert r["chance"] == pytest.approx(1 / r["num_classes"])
    for p in r["pairs"]:
        assert p["n_train"] > 0 and p["n_test"] > 0
        assert 0.0 <= p["accuracy"] <= 1.0
        lo, hi = p["accuracy_ci"]  # over the test presses, whose frames are drawn together
        assert lo <= p["accuracy"] <= hi
    line = signal.describe_signal(r)
    assert line.startswith("signal") and line.count("%") == 4
    json.dumps(r)  # the bench script writes it as JSON


def test_bench_script_writes_json_and_markdown(tiny_data_dir, tmp_path, bench_script):
    main = bench_script("data_signal").main
    out = tmp_path / "signal.json"
    assert main(["--data", str(tiny_data_dir), "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert len(report["pairs"]) == 3
    md = out.with_suffix(".md").read_text()
    assert md.count("\n| ") == 4 and "adequate-train | adequate-test" in md
