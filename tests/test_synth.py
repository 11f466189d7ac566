"""Simulated fabrics: textures, placements, press sequences, markers, noise, determinism."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

from tacmae_jax import config as config_lib
from tacmae_jax.cli import main
from tacmae_jax.config import SynthConfig
from tacmae_jax.sim import synth, textures

PX = 18.88 / 160  # mm per pixel at the default render size
HW = (120, 160)


def _spectrum(z):
    """Log power in 16 radial x 8 orientation bins, standardised: a texture signature."""
    f = np.abs(np.fft.fftshift(np.fft.fft2(z - z.mean()))) ** 2
    h, w = z.shape
    yy, xx = np.mgrid[:h, :w]
    yy, xx = yy - h // 2, xx - w // 2
    rb = np.minimum((2 * 16 * np.sqrt((xx / w) ** 2 + (yy / h) ** 2)).astype(int), 15)
    tb = ((np.arctan2(yy, xx) % np.pi) / np.pi * 8).astype(int) % 8
    v = np.log(np.bincount((rb * 8 + tb).ravel(), weights=f.ravel(), minlength=128) + 1e-9)
    return (v - v.mean()) / v.std()


def _sample(c, seed):
    rng = np.random.default_rng(seed)
    return textures.texture(textures.jitter_class(c, rng), HW, PX, rng)


def test_classes_are_distinct_families_with_jittered_samples():
    classes = textures.fabric_classes(20)
    assert len({c.name for c in classes}) == 20
    assert {c.family for c in classes} >= {
        "plain",
        "twill",
        "satin",
        "rib",
        "knit",
        "mesh",
        "terry",
        "denim",
    }
    first = [_sample(c, 0) for c in classes]
    for z in first:
        assert z.shape == HW and np.isfinite(z).all()
        assert 0.0 <= z.min() and 0.03 < z.max() < 0.6  # relief in mm
    a = np.array([_spectrum(z) for z in first])
    b = np.array([_spectrum(_sample(c, 1)) for c in classes])
    nearest = ((b[:, None] - a[None]) ** 2).sum(-1).argmin(1)
    hit = np.mean(nearest == np.arange(20))
    assert 0.4 < hit < 1.0  # learnable (chance 0.05) but not trivial for a crude signature


def test_jitter_changes_samples_and_zero_jitter_keeps_the_class():
    c = textures.fabric_classes(3)[1]
    a = textures.jitter_class(c, np.random.default_rng(0))
    assert a.pitch != c.pitch and a.angle != c.angle
    assert textures.jitter_class(c, np.random.default_rng(0), amount=0.0) == c


@pytest.mark.parametrize("kind", textures.PLACEMENTS)
def test_placements(kind):
    z = textures.placement(kind, HW, PX, np.random.default_rng(3))
    span = z.max() - z.min()
    if kind == "flat":
        assert span < 0.25
    else:
        assert span > 0.3  # a fold ridge or wrinkles rise well above the texture


def test_event_specs_split_placements_and_reach():
    cfg = SynthConfig(num_classes=3, events_per_class=16, partial_event_fraction=0.25)
    specs = synth.event_specs(cfg)
    assert len(specs) == 48 and [s.event_id for s in specs] == list(range(48))
    for label in range(3):
        mine = [s for s in specs if s.label == label]
        places = [s.placement for s in mine]
        assert places.count("flat") == 4 and places.count("fold") == 6  # 10:15:15 in the paper
        reach = [s.reach for s in mine]
        assert reach.count("full") == 12 and reach.count("edge") == 2 and reach.count("tilt") == 2


def test_press_depths_are_monotone_from_touch_and_capped():
    gap = np.random.default_rng(0).uniform(0, 1.2, (50, 50))
    d = synth.press_depths(gap, 12, max_depth=0.8, rng=np.random.default_rng(1))
    assert d[0] == 0.0 and np.all(np.diff(d) >= 0) and d.max() <= 0.8 + 1e-6


def test_true_contact_bridges_thread_gaps_but_not_the_field():
    pen = np.zeros((120, 120), np.float32)
    pen[30:90, 30:90] = 0.1
    pen[33:88:6, :] = 0.0  # narrow valleys between threads inside the contact
    gt = synth.true_contact(pen, PX)
    assert gt[30:90, 30:90].all() and not gt[:25].any() and not gt[:, 95:].any()
    assert not synth.true_contact(np.full((20, 20), 0.01, np.float32), PX).any()  # too light


def test_pink_noise_and_sensor_noise_levels():
    rng = np.random.default_rng(0)
    n = synth.pink_noise(rng, (2, 64, 64, 3))
    assert n.std() == pytest.approx(1.0, rel=0.05)
    low = np.abs(np.fft.rfft2(n[0, ..., 0]))[1:4, 1:4].mean()
    high = np.abs(np.fft.rfft2(n[0, ..., 0]))[28:32, 28:32].mean()
    assert low > 5 * high  # 1/f: power at low frequencies
    frames = np.full((4, 64, 64, 3), 0.5, np.float32)
    out, ref = synth.add_sensor_noise(frames, frames[0].copy(), rng)
    assert (out - ref).std() < 0.012  # fixed pattern, gain and offset are shared with the ref
    assert out.std() > 0.008


def test_marker_grid_and_shift():
    dark = synth._marker_darkness(HW, PX, None)
    spacing_px = synth.MARKER_SPACING_MM / PX
    expected = HW[0] * HW[1] / spacing_px**2
    n, _ = cv2.connectedComponents((dark > 0.5).astype(np.uint8))
    assert abs((n - 1) - expected) < 0.2 * expected
    pen = np.zeros(HW, np.float32)
    pen[40:80, 60:100] = 0.3
    shift = synth.marker_shift(pen, PX)
    assert np.abs(shift[:10, :10]).max() < 1e-3 and np.abs(shift).max() > 0.3
    # the gel moves with the press's shape, not each thread: a 1.5 mm-pitch relief on the
    # same press adds little to the shift (12% with the old 0.5 mm smoothing)
    y, x = np.mgrid[0 : HW[0], 0 : HW[1]]
    threads = pen + 0.05 * (pen > 0) * np.cos(2 * np.pi * x * PX / 1.5)
    extra = synth.marker_shift(threads.astype(np.float32), PX) - shift
    assert np.abs(extra).max() < 0.06 * np.abs(shift).max()


@pytest.fixture(scope="module")
def tiny_cfg_small(tiny_cfg):
    s = dataclasses.replace(
        tiny_cfg.data.synth, num_classes=2, events_per_class=4, partial_event_fraction=0.5
    )
    return config_lib.replace(tiny_cfg, data={"synth": s})


def test_presses_grow_and_partial_reach_stays_low(tiny_cfg_small):
    cfg = config_lib.replace(
        tiny_cfg_small,
        data={
            "synth": dataclasses.replace(
                tiny_cfg_small.data.synth, render_hw=(60, 80), frames_per_event=10
            )
        },
    )
    events = list(synth.simulate(cfg))
    assert len(events) == 8
    for ev in events:
        f = ev.true_masks.mean(axis=(1, 2))
        assert ev.frames.shape == (10, 60, 80, 3) and ev.frames.dtype == np.uint8
        assert ev.reference.shape == (60, 80, 3)
        assert f[0] < 0.05 and np.all(np.diff(ev.depths) >= 0)
        if ev.spec.reach == "full":
            assert f[-1] > 0.8
        else:
            assert f.max() < 0.6


def test_simulation_is_deterministic_and_independent_of_batching(tiny_cfg_small):
    specs = synth.event_specs(tiny_cfg_small.data.synth)
    a = list(synth.simulate(tiny_cfg_small, specs[:3]))
    b = list(synth.simulate(tiny_cfg_small, specs[2:3]))  # event 2 in another batch
    assert np.array_equal(a[2].frames, b[0].frames)
    assert np.array_equal(a[2].true_masks, b[0].true_masks)
    c = list(synth.simulate(tiny_cfg_small, specs[:1]))
    assert np.array_equal(a[0].frames, c[0].frames)


def test_contrast_scales_the_shading_not_the_noise(tiny_cfg_small):
    # `data.synth.contrast`: the same press shaded x2 against the same reference; markers and
    # noise off, so the change from the reference is the shading alone (up to 8-bit rounding)
    def first(contrast):
        s = dataclasses.replace(
            tiny_cfg_small.data.synth, markers=False, noise=False, contrast=contrast
        )
        cfg = config_lib.replace(tiny_cfg_small, data={"synth": s})
        spec = synth.event_specs(cfg.data.synth)[:1]
        return next(iter(synth.simulate(cfg, spec)))

    one, two = first(1.0), first(2.0)
    assert np.array_equal(one.reference, two.reference)
    assert np.array_equal(one.true_masks, two.true_masks)
    d1 = one.frames[-1].astype(np.float64) - one.reference
    d2 = two.frames[-1].astype(np.float64) - two.reference
    strong = np.abs(d1) >= 4  # away from rounding and from clipping at 0 / 255
    strong &= (two.frames[-1] > 0) & (two.frames[-1] < 255)
    assert strong.sum() > 100
    np.testing.assert_allclose(d2[strong], 2.0 * d1[strong], atol=1.5)


def test_synthesized_tiny_data_set_is_complete(tiny_data_dir):
    # byte-identical on a second run: test_cli_synth_workers_2_equals_workers_1 remakes it
    info = json.loads((tiny_data_dir / "dataset.json").read_text())
    by = info["counts"]["by_role_split"]
    assert all(by[r][s] > 0 for r in ("adequate", "partial") for s in ("train", "val", "test"))
    assert info["source"] == "synth" and len(info["class_names"]) == 4


def test_cli_synth_writes_preview(tmp_path, configs_dir, capsys):
    out, png = tmp_path / "ds", tmp_path / "preview.png"
    rc = main(
        [
            "synth",
            "--config",
            str(configs_dir / "tiny.py"),
            "--out",
            str(out),
            "--preview",
            str(png),
            "--quiet",
            "--set",
            "data.synth.num_classes=2",
        ]
    )
    assert rc == 0 and (out / "dataset.json").is_file()
    assert png.is_file() and png.stat().st_size < 300_000
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1].startswith("signal (texture-feature linear classifier")
    # unchanged settings: kept as is; another existing folder needs --overwrite
    assert (
        main(
            [
                "synth",
                "--config",
                str(configs_dir / "tiny.py"),
                "--out",
                str(out),
                "--quiet",
                "--set",
                "data.synth.num_classes=2",
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "synth",
                "--config",
                str(configs_dir / "tiny.py"),
                "--out",
                str(out),
                "--quiet",
                "--set",
                "data.synth.num_classes=3",
            ]
        )
        == 2
    )


def test_builtin_data_defaults_equal_configs_default(configs_dir):
    # `tacmae synth --out DIR` without --config must make what configs/default.py trains on
    assert config_lib.load_config(configs_dir / "default.py").data == config_lib.Config().data


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_cli_synth_workers_2_equals_workers_1(tiny_data_dir, tmp_path, configs_dir, capsys):
    """A second synthesis of the tiny data set, in two worker processes, is byte-identical to
    the session's (`sim.synthesize`, one process): deterministic, whatever the workers."""
    out = tmp_path / "w2"
    tiny = str(configs_dir / "tiny.py")
    assert main(["synth", "--config", tiny, "--out", str(out), "--workers", "2", "--quiet"]) == 0
    a, b = _files(tiny_data_dir), _files(out)  # the fixture is workers=1
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []  # manifest.csv, dataset.json, every PNG
    capsys.readouterr()
    assert main(["synth", "--config", tiny, "--out", str(tmp_path / "x"), "--workers", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--workers" in err[0]
    assert not (tmp_path / "x").exists()


def test_interrupted_multi_worker_synth_leaves_nothing(tiny_cfg_small, tmp_path, monkeypatch):
    import multiprocessing

    from tacmae_jax import sim
    from tacmae_jax.data.writer import DatasetWriter

    calls = []
    add = DatasetWriter.add_event

    def add_then_interrupt(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return add(self, *args, **kwargs)

    monkeypatch.setattr(DatasetWriter, "add_event", add_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        sim.synthesize(tiny_cfg_small, tmp_path / "ds", progress=False, workers=2)
    assert list(tmp_path.iterdir()) == []  # no data set, no temporary folder
    assert multiprocessing.active_children() == []  # the workers are gone


def test_describe_names_classes_a_split_leaves_without_test_frames(tiny_data_dir):
    import json

    from tacmae_jax import data

    info = json.loads((tiny_data_dir / "dataset.json").read_text())
    line = data.describe(tiny_data_dir)
    for role in ("adequate", "partial"):
        empty = [k for k, v in info["counts"]["by_class"].items() if v[role]["test"] == 0]
        assert (f"no {role} test frames of {', '.join(empty)}" in line) == bool(empty), line
    assert "\n" not in line
