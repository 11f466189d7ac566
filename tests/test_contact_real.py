"""Contact detection on real sensor frames: the calibration presses that ship with taxim."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tacmae_jax import intervals
from tacmae_jax.config import ContactConfig
from tacmae_jax.data import calibrate, contact, real_presses
from tacmae_jax.errors import TacMAEError


@pytest.fixture(scope="module", params=real_presses.SENSORS)
def presses(request):
    return real_presses.load(request.param)


def test_the_real_presses_load_with_their_circles(presses):
    n = len(presses)
    assert n >= 20 and presses.frames.shape == (n, 480, 640, 3)
    assert presses.frames.dtype == np.uint8 and presses.reference.shape == (480, 640, 3)
    x, y, r = presses.circles.T
    assert (r > 10).all() and (x - r >= 0).all() and (x + r < 640).all()
    assert (y - r >= 0).all() and (y + r < 480).all()
    masks = presses.masks()
    np.testing.assert_allclose(masks.sum((1, 2)), np.pi * r**2, rtol=0.03)
    even, odd = presses.halves()
    assert sorted(np.concatenate([even, odd])) == list(range(n)) and len(even) - len(odd) in (0, 1)
    # the annotated contact is where the frame differs from the reference: 24-33 grey levels
    # inside against a few outside (the issue's reading of the same frames)
    d = np.abs(presses.frames.astype(np.float32) - presses.reference).mean(-1)
    assert np.median(d[masks]) > 5 * np.median(d[~masks])


def test_defaults_find_the_real_contacts(presses, bench_script):
    # The default detector on every real press of both sensors, against the annotated circles
    # and against the plain fixed-threshold detector a user would write first.
    bench = bench_script("contact_real")
    truth = presses.masks()
    ours = [contact.contact_mask(f, presses.reference) for f in presses.frames]
    plain = [bench.fixed_threshold(f, presses.reference) for f in presses.frames]
    idx = np.arange(len(presses))
    got, base = bench.score(ours, truth, idx), bench.score(plain, truth, idx)
    bar = {"gelsight": 0.75, "gelsight_mini": 0.62}[presses.sensor]
    assert got["iou"] >= bar, got
    assert got["iou"] > base["iou"] + 0.01, (got, base)
    # ahead on the same presses beyond the press-to-press spread (measured: +0.226 [+0.194,
    # +0.255] domed, +0.024 [+0.016, +0.032] flat)
    assert bench.versus(ours, plain, truth, idx)["verdict"] == "holds"
    assert got["iou_ci"][0] < got["iou"] < got["iou_ci"][1]
    assert min(contact.mask_iou(m, t) for m, t in zip(ours, truth, strict=True)) > 0.4
    assert got["fraction_error"] < 0.012


def test_defaults_hold_on_smaller_recordings(presses, bench_script):
    # The same presses as a camera binning its pixels records them, at 240x320 and 120x160:
    # the detector works in the frame's own noise floors and at a fixed working width, so
    # the score holds (measured: 0.80-0.81 domed, 0.67-0.69 flat at all three sizes).
    bench = bench_script("contact_real")
    bar = {"gelsight": 0.75, "gelsight_mini": 0.62}[presses.sensor]
    for row in bench.bench_sizes(presses.sensor, ContactConfig(), [(240, 320), (120, 160)]):
        assert row["iou"] >= bar and row["fraction_error"] < 0.012, row


def test_defaults_hold_on_jpeg_recordings(presses, bench_script):
    # GelFabric stores its frames as JPEG: its 8x8 blocks and the chroma halved add an error
    # of their own to every frame and to the reference, which a floor measured on the frame
    # takes in (measured: means within 0.01 of the PNG frames' at qualities 95-50 on both
    # sensors; paired at 75, -0.002 [-0.008, +0.002] domed, +0.009 [-0.008, +0.025] Mini).
    bench = bench_script("contact_real")
    bar = {"gelsight": 0.75, "gelsight_mini": 0.62}[presses.sensor]
    q75, q50 = bench.bench_jpeg(presses.sensor, ContactConfig(), [75, 50])
    for row in q75, q50:
        assert row["iou"] >= bar and row["fraction_error"] < 0.012, row
    assert q75["vs_png_ci"][0] > -0.03, q75


def test_no_contact_on_the_real_reference(presses):
    # The sensor's own no-contact frame with fresh camera noise and a brightness drift: the
    # thresholds sit in units of the noise floor measured on the frame, so nothing is found.
    rng = np.random.default_rng(0)
    ref = presses.reference.astype(np.float32)
    for sigma, gain in ((1.0, 1.0), (3.0, 1.04)):
        noisy = np.clip(ref * gain + rng.normal(0, sigma, ref.shape), 0, 255).astype(np.uint8)
        assert contact.contact_mask(noisy, presses.reference).mean() <= 0.002, (sigma, gain)


def test_the_blob_edge_is_what_the_flat_gel_needs():
    # The GelSight Mini shades a ball as a blob (its core as bright as its rim); without the
    # blob edge its contact comes out too small, with it the mask grows towards the circle.
    p = real_presses.load("gelsight_mini")
    truth = p.masks()
    idx = p.halves()[1][:6]
    off = dataclasses.replace(ContactConfig(), edge_blob=0.0)
    with_blob = [contact.contact_mask(p.frames[i], p.reference) for i in idx]
    without = [contact.contact_mask(p.frames[i], p.reference, off) for i in idx]
    iou = lambda ms: np.mean([contact.mask_iou(m, truth[i]) for m, i in zip(ms, idx)])  # noqa: E731
    assert iou(with_blob) > iou(without) + 0.05
    assert np.mean([m.mean() for m in with_blob]) > np.mean([m.mean() for m in without])


def test_the_sensors_slope_balance_holds_on_presses_it_was_not_estimated_on(presses):
    # Estimated from the even presses' frames (no labels), the balance lifts the odd presses'
    # IoU beyond the press-to-press spread on both sensors: the Mini shades horizontal slopes
    # in green alone, 2.3x weaker than vertical ones in red and blue; the domed gel's weak
    # direction (1.3x) mixes green and blue (measured: +0.016 [+0.011, +0.022] domed,
    # +0.039 [+0.019, +0.058] flat, with the rest of the settings at their defaults).
    even, odd = presses.halves()
    b = contact.slope_balance(presses.frames[even], presses.reference)
    gain = np.linalg.eigvalsh(np.reshape(b, (3, 3))).max()
    assert {"gelsight": 1.1, "gelsight_mini": 1.8}[presses.sensor] < gain < 3.0, gain
    truth, ref = presses.masks(), contact.prepare_reference(presses.reference)
    balanced = ContactConfig(slope_balance=b)
    iou = lambda cfg: [  # noqa: E731
        contact.mask_iou(contact.contact_mask(presses.frames[i], ref, cfg), truth[i]) for i in odd
    ]
    d = intervals.paired_mean_difference(iou(balanced), iou(ContactConfig()))
    assert d["verdict"] == "holds", d


def test_calibrate_contact_on_real_presses(tmp_path):
    # The user's workflow on real frames: a calibration folder of six presses of the domed
    # GelSight, read and fitted as `tacmae calibrate-contact` does (on a small grid here; the
    # command itself is tested in test_calibrate), and the result held out on six others.
    p = real_presses.load("gelsight")
    even, odd = p.halves()
    src = real_presses.write_calibration_folder(tmp_path / "cal", p, even[:6])
    frames, ref, masks = calibrate.read_folder(src)
    assert len(frames) == 6 and ref.shape == (480, 640, 3)
    assert contact.mask_iou(masks[0], p.masks()[even[0]]) > 0.97  # cv2.circle's raster
    grid = {"smooth_erode": (1, 3, 5), "tex_rel": (0.1, 0.25)}
    fitted, fit_iou, base_iou = calibrate.fit(frames, ref, masks, grid=grid, edge_grid={})
    assert fit_iou >= base_iou
    held = odd[:6]
    truth = p.masks()
    score = lambda cfg: np.mean(  # noqa: E731
        [
            contact.mask_iou(contact.contact_mask(p.frames[i], p.reference, cfg), truth[i])
            for i in held
        ]
    )
    assert score(fitted) > score(ContactConfig()) - 0.03  # six presses do not overfit it away


def test_calibration_finds_the_channel_that_carries_the_minis_shading():
    # The GelSight Mini shades slopes along the image's horizontal in green alone (its red and
    # blue carry the vertical), so in the plain channel mean a ball's contact comes out taller
    # than wide. Fitted on the even presses, the channel stage alone weights green up, and
    # the odd presses, held out, fit their circles better (measured: (1, 3, 1), 0.656 -> 0.695).
    p = real_presses.load("gelsight_mini")
    even, odd = p.halves()
    truth = p.masks()
    frames, masks = [p.frames[i] for i in even], [truth[i] for i in even]
    fitted, fit_iou, base_iou = calibrate.fit(frames, p.reference, masks, grid={}, edge_grid={})
    w = fitted.channel_weights
    assert w[1] > max(w[0], w[2]) and fit_iou > base_iou + 0.02, (w, fit_iou, base_iou)

    def score(cfg):
        masks = [contact.contact_mask(p.frames[i], p.reference, cfg) for i in odd]
        return np.mean([contact.mask_iou(m, truth[i]) for m, i in zip(masks, odd, strict=True)])

    assert score(fitted) > score(ContactConfig()) + 0.015


def test_an_unknown_sensor_is_named():
    with pytest.raises(TacMAEError, match="sensor 'digit' is not one of gelsight, gelsight_mini"):
        real_presses.load("digit")


def test_prepare_on_the_issues_layout_of_real_presses(tmp_path, capsys):
    # The issue's trial: real presses laid out as SRC/<sensor>/<press>/<frame>.png beside one
    # no-contact reference per sensor (SRC/<sensor>/reference.png). Every frame is a frame (the
    # reference is shared), the contacts cover 1-4% of the field, so with the paper's bands no
    # frame is kept: exit 2, the detected range in one line, nothing written. With bands that
    # hold such contacts the same presses make a data set.
    import cv2

    from tacmae_jax import data
    from tacmae_jax.cli import main

    src = tmp_path / "src"
    for sensor in real_presses.SENSORS:
        p = real_presses.load(sensor)
        (src / sensor).mkdir(parents=True)
        cv2.imwrite(
            str(src / sensor / "reference.png"), cv2.cvtColor(p.reference, cv2.COLOR_RGB2BGR)
        )
        for k in range(6):
            ev = src / sensor / f"press{k}"
            ev.mkdir()
            for j in range(2):
                i = (2 * k + j) % len(p)
                cv2.imwrite(str(ev / f"{j}.png"), cv2.cvtColor(p.frames[i], cv2.COLOR_RGB2BGR))
    args = ["prepare", "--src", str(src), "--quiet", "--set", "data.image_size=[48,64]"]
    assert main([*args, "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no frame kept" in err, err
    lo, hi = (float(v) for v in err.split("(detected ")[1].split("%")[0].split("-"))
    assert 0.8 <= lo and hi <= 5.0, err  # the annotated circles: 1.3-4.3% of the field
    assert not (tmp_path / "ds").exists()
    bands = ["--set", "data.select.partial_min=0.005", "--set", "data.select.partial_max=0.06"]
    assert main([*args, *bands, "--out", str(tmp_path / "ds")]) == 0
    out = capsys.readouterr().out
    assert "no-contact reference: 12 their class folder's" in out, out
    ds = data.load_dataset(tmp_path / "ds")
    assert ds.class_names == list(real_presses.SENSORS) and len(ds) >= 12


def _pressed(centre, shading_centre, r=20.0, hw=(120, 160)):
    """A synthetic press: a flat grey reference and a frame shaded as a disk around
    `shading_centre`, annotated as the disk around `centre`."""
    h, w = hw
    ys, xs = np.mgrid[0:h, 0:w]
    ref = np.full((h, w, 3), 100, np.uint8)
    sx, sy = shading_centre
    frame = ref.copy()
    frame[(xs - sx) ** 2 + (ys - sy) ** 2 <= r**2] = 160
    return frame, ref, (centre[0], centre[1], r)


def test_the_shading_centre_is_where_the_imprint_is(bench_script):
    bench = bench_script("contact_real")
    frame, ref, circle = _pressed((70.0, 60.0), (78.0, 54.0))
    x, y = bench.shading_centre(frame, ref, circle)
    assert abs(x - 78.0) < 0.5 and abs(y - 54.0) < 0.5


def test_annotation_offsets_measure_annotation_against_imprint(bench_script):
    # Two presses whose imprints lie (+8, -6) px and (0, 0) from their annotated centres: the
    # shading offsets come back as measured, and the annotated disk moved onto the imprint
    # overlaps the annotation by the IoU of two equal disks that far apart.
    bench = bench_script("contact_real")
    a = _pressed((70.0, 60.0), (78.0, 54.0))
    b = _pressed((80.0, 64.0), (80.0, 64.0))
    p = real_presses.RealPresses(
        "synthetic", np.stack([a[0], b[0]]), a[1], np.array([a[2], b[2]], np.float64)
    )
    masks = [f.mean(-1) > 120 for f in p.frames]  # a detector that follows the imprint
    row = bench.annotation_offsets(p, masks)
    assert row["shading_offset_xy_mean"] == pytest.approx([4.0, -3.0], abs=0.3)
    assert row["shading_offset_xy_sd"] == pytest.approx([4.0, 3.0], abs=0.3)
    assert row["mask_offset_xy_mean"] == pytest.approx([4.0, -3.0], abs=0.3)
    d, r = 10.0, 20.0  # the first press: two disks of radius 20, 10 px apart
    lens = 2 * r**2 * np.arccos(d / (2 * r)) - d / 2 * np.sqrt(4 * r**2 - d**2)
    expected = (lens / (2 * np.pi * r**2 - lens) + 1.0) / 2
    assert row["disk_on_shading_iou"] == pytest.approx(expected, abs=0.02)
    assert row["disk_on_mask_iou"] == pytest.approx(expected, abs=0.02)
