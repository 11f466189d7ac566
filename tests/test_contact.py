"""Contact area: drawn shapes of known area, robustness to markers and noise, and agreement
with taxim ground truth on held-out simulated presses of both calibrations."""

import dataclasses
import re
import warnings

import cv2
import numpy as np
import pytest

from tacmae_jax import config as config_lib
from tacmae_jax.config import ContactConfig
from tacmae_jax.data import contact
from tacmae_jax.data.writer import field_window
from tacmae_jax.errors import TacMAEError
from tacmae_jax.sim import indenters, synth


def _background(h, w, seed=0):
    """A smooth, gel-like no-contact frame with a marker grid: uint8 [h, w, 3]."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([0.45 + 0.2 * xx / w, 0.5 + 0.1 * yy / h, 0.6 - 0.15 * xx / w], -1)
    dots = ((xx % 12 - 6) ** 2 + (yy % 12 - 6) ** 2) < 5
    base[dots] *= 0.3
    return np.clip(base * 255, 0, 255).astype(np.uint8)


def _textured(ref, mask, amp=40, seed=0):
    """`ref` with a random 3-px texture added inside `mask` (the imprint of a contact)."""
    h, w = mask.shape
    rng = np.random.default_rng(seed)
    tex = rng.uniform(-amp, amp, (h // 3 + 1, w // 3 + 1, 3))
    tex = cv2.resize(tex, (w // 3 * 3 + 3, h // 3 * 3 + 3), interpolation=cv2.INTER_NEAREST)
    out = ref.astype(np.float32)
    out[mask] += tex[:h, :w][mask]
    return np.clip(out, 0, 255).astype(np.uint8)


def _disk(h, w, r, center=None):
    m = np.zeros((h, w), np.uint8)
    cv2.circle(m, center or (w // 2, h // 2), r, 1, -1)
    return m.astype(bool)


@pytest.mark.parametrize("hw,r", [((96, 96), 30), ((120, 160), 45), ((480, 640), 150)])
def test_disk_of_known_area(hw, r):
    ref = _background(*hw)
    truth = _disk(*hw, r)
    frame = _textured(ref, truth)
    frac = contact.contact_fraction(frame, ref)
    # the known area of the drawn disk, independent of the detector
    assert frac == pytest.approx(np.pi * r * r / (hw[0] * hw[1]), abs=0.03)
    assert contact.mask_iou(contact.contact_mask(frame, ref), truth) > 0.85


def test_no_contact_is_zero_even_with_noise():
    ref = _background(120, 160)
    rng = np.random.default_rng(1)
    noisy = np.clip(ref + rng.normal(0, 2.0, ref.shape) + 3.0, 0, 255).astype(np.uint8)
    assert contact.contact_fraction(ref, ref) == 0.0
    assert contact.contact_fraction(noisy, ref) < 0.01


def test_markers_shifted_outside_contact_do_not_count():
    ref = _background(120, 160)
    shifted = np.roll(ref, 1, axis=1)  # every marker moved by a pixel, no contact
    assert contact.contact_fraction(shifted, ref) < 0.05


def test_float_and_uint8_inputs_agree_and_mask_has_frame_shape():
    ref = _background(90, 120)
    frame = _textured(ref, _disk(90, 120, 25))
    m8 = contact.contact_mask(frame, ref)
    mf = contact.contact_mask(frame / 255.0, ref / 255.0)
    assert m8.shape == (90, 120) and m8.dtype == bool
    assert contact.mask_iou(m8, mf) > 0.99


def test_small_blobs_are_dropped_and_contours_are_in_frame_coordinates():
    ref = _background(128, 128)
    blob = _disk(128, 128, 2, center=(20, 20))
    assert contact.contact_fraction(_textured(ref, blob), ref) == 0.0
    frame = _textured(ref, _disk(128, 128, 30, center=(70, 60)))
    (c,) = contact.contact_contours(frame, ref)
    x, y, w, h = cv2.boundingRect(c)
    assert abs(x + w / 2 - 70) < 4 and abs(y + h / 2 - 60) < 4 and abs(w - 61) < 8


def _noisy(img, std=1.5, seed=0):
    rng = np.random.default_rng(seed)
    return np.clip(img + rng.normal(0, std, img.shape), 0, 255).astype(np.uint8)


def test_weak_bend_beside_a_contact_does_not_count():
    # A textured contact band with a weak smooth shading falling off beside it (the bend of a
    # pressed gel, a few grey levels): the smooth part's penalty keeps the detection on the band.
    ref = _background(128, 128)
    band = np.zeros((128, 128), bool)
    band[:, :30] = True
    dist = cv2.distanceTransform((~band).astype(np.uint8), cv2.DIST_L2, 5)
    bend = 8 * np.exp(-dist / 6) * ~band
    frame = _textured(ref, band).astype(np.float32) + bend[..., None] * np.array([1, -0.5, 0.3])
    frame, ref = _noisy(frame, seed=1), _noisy(ref, seed=2)
    iou = {
        w: contact.mask_iou(contact.contact_mask(frame, ref, ContactConfig(smooth_weight=w)), band)
        for w in (0.0, ContactConfig().smooth_weight)
    }
    assert min(iou.values()) > 0.9, iou


def _shaded_sphere(h, w, r, center, amp=30.0):
    """A sphere-like imprint without texture: shading that grows with the slope towards the rim
    (as a photometric gel shows a ball), a weak bend just outside, colour by direction."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dx, dy = xx - center[0], yy - center[1]
    rho = np.sqrt(dx * dx + dy * dy) / r
    slope = np.where(rho < 1, rho, np.exp(-(rho - 1) * r / 3.0) * 0.3)
    ang = np.arctan2(dy, dx)
    shade = np.stack([np.cos(ang), np.sin(ang), -np.cos(ang + 1.0)], -1)
    return amp * slope[..., None] * shade


@pytest.mark.parametrize("hw", [(120, 160), (480, 640)])
def test_strong_smooth_contact_counts(hw):
    # a ball: no texture at all, 30 grey levels of shading at its rim (real GelSight: 24-33)
    h, w = hw
    r = round(0.12 * w)
    center = (round(0.4 * w), round(0.55 * h))
    ref = _noisy(_background(h, w), seed=3)
    frame = _noisy(ref.astype(np.float32) + _shaded_sphere(h, w, r, center), seed=4)
    truth = _disk(h, w, r, center)
    peak = ContactConfig().smooth_peak
    iou = {
        b: contact.mask_iou(contact.contact_mask(frame, ref, ContactConfig(smooth_peak=b)), truth)
        for b in (peak, 1e9)
    }
    # the smooth path finds the ball (its centre shades, so it is no flat face); at 120x160 the
    # texture path alone (smooth path off) misses most of it, at 480x640 the rim's sharp edge
    # shows in the texture too (the smooth path moves it by at most a point)
    gain = 0.2 if hw[0] == 120 else -0.01
    assert iou[peak] > 0.75 and iou[peak] >= iou[1e9] + gain, iou


def test_brightness_drift_and_gradient_alone_are_no_contact():
    ref = _noisy(_background(120, 160), seed=5)
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float32)
    gain = 1.04 + 0.03 * (xx / 160 - 0.5) - 0.02 * (yy / 120 - 0.5)
    frame = _noisy(ref * gain[..., None] + 3.0, seed=6)
    assert contact.contact_fraction(frame, ref) <= 0.002


def test_noise_floor_scales_thresholds():
    # the same contact under a sensor 4x noisier and 4x brighter in contrast reads the same
    ref = _background(120, 160)
    truth = _disk(120, 160, 30)
    clean = _textured(ref, truth, amp=10)
    loud = _textured(ref, truth, amp=40)
    a = contact.contact_mask(_noisy(clean, 0.8, 7), _noisy(ref, 0.8, 8))
    b = contact.contact_mask(_noisy(loud, 3.2, 7), _noisy(ref, 3.2, 8))
    assert contact.mask_iou(a, truth) > 0.85 and contact.mask_iou(b, truth) > 0.85


@pytest.mark.parametrize(
    "make, word",
    [
        (lambda f: f.astype(np.float32), "float pixels from"),  # 0-255 floats
        (lambda f: f.astype(np.uint16) * 256, "uint16 pixels"),  # a 16-bit camera's
        (lambda f: f.tolist(), "int64 pixels"),  # a list of ints
        (lambda f: np.concatenate([f, f[..., :1]], -1), "RGBA: give frame[..., :3]"),
        (lambda f: np.stack([f, f]), "detect a batch frame by frame"),
    ],
)
def test_pixels_on_another_scale_are_refused(make, word):
    # They were taken on the wrong scale (floats 0-255, uint16, lists: another fraction than
    # the same frame as uint8), an alpha channel as a colour, a batch failed inside OpenCV.
    ref = _background(96, 128)
    frame = _textured(ref, _disk(96, 128, 20))
    f32 = contact.contact_fraction(frame.astype(np.float32) / 255, ref.astype(np.float32) / 255)
    assert f32 == contact.contact_fraction(frame, ref)  # uint8 and floats in [0, 1] agree
    with pytest.raises(TacMAEError, match=re.escape(word)) as e:
        contact.contact_mask(make(frame), make(ref) if word.startswith("RGBA") else ref)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("case", ["size", "channels", "constant", "black"])
def test_bad_input_is_a_one_line_error(case):
    ref = _background(96, 128)
    frame = _textured(ref, _disk(96, 128, 20))
    if case == "size":
        ref = cv2.resize(ref, (64, 48))
    elif case == "channels":
        ref = ref.mean(axis=-1).astype(np.uint8)
    elif case == "constant":
        frame = np.full_like(frame, 128)
    else:
        frame = np.zeros_like(frame)
    with pytest.raises(TacMAEError) as e:
        contact.contact_mask(frame, ref)
    msg = str(e.value)
    assert "\n" not in msg
    assert {"size": "differ", "channels": "differ", "constant": "constant", "black": "black"}[
        case
    ] in msg


# Drawn at random (secrets.randbelow) for this test alone: never tune on it. Detector constants
# are tuned on seeds 101/102 (fabric) and 11 (indenters); 2024, used by an earlier version of
# this test, was looked at while tuning and is retired.
HELDOUT_SEED = 739062


def _heldout(calibration: str, seed: int = HELDOUT_SEED, contrast: float = 1.0):
    """Frames, references and true masks of presses never used for calibration."""
    base = config_lib.Config()
    s = dataclasses.replace(
        base.data.synth,
        calibration=calibration,
        seed=seed,
        num_classes=10,
        events_per_class=2,
        contrast=contrast,
    )
    cfg = config_lib.replace(base, data={"synth": s})
    win = field_window(s.render_hw, cfg.data.image_size, cfg.data.fit)
    frames, refs, truth = [], [], []
    for ev in synth.simulate(cfg):
        frames += list(ev.frames[(slice(None), *win)])
        refs += [ev.reference[win]] * len(ev.frames)
        truth += list(ev.true_masks[(slice(None), *win)])
    return np.array(frames), np.array(refs), np.array(truth)


# The target is IoU >= 0.85 and fraction MAE <= 0.05, asserted as it is.
@pytest.mark.parametrize("calibration", ["gelsight", "gelsight_mini"])
def test_agrees_with_taxim_ground_truth(calibration):
    frames, refs, truth = _heldout(calibration)
    r = contact.evaluate(frames, refs, truth, ContactConfig())
    assert r["frames"] > 100
    assert r["iou"] >= 0.85, r
    assert r["mae"] <= 0.05, r


# Drawn at random (secrets.randbelow) for the strong-shading tests alone; `tex_rel` was chosen on
# fabric seeds 101-102, small spheres 31-32 and indenters 11, at contrast 1 and 4.
_CONTRAST_SEED = 281923


@pytest.mark.parametrize("calibration", ["gelsight_mini"])  # the worst case; the bench has both
def test_fabric_on_a_sensor_that_shades_4x_more(calibration):
    # A real GelSight shades a contact 4-10x more than taxim's calibration. Thresholds in noise
    # floors alone then take the gel bent around a press for contact. The bench (seed 7, 80
    # presses a gel) reads IoU 0.86 / 0.76 and fraction error 0.03 / 0.09 on the domed / flat
    # gel, and without `tex_rel` 0.68 / 0.50 and 0.15 / 0.47: the floors below sit between.
    frames, refs, truth = _heldout(calibration, _CONTRAST_SEED, contrast=4.0)
    r = contact.evaluate(frames, refs, truth, ContactConfig())
    off = contact.evaluate(frames, refs, truth, dataclasses.replace(ContactConfig(), tex_rel=0.0))
    assert r["frames"] > 100
    assert r["iou"] >= 0.75, r
    assert r["mae"] <= 0.1, r
    assert r["iou"] > off["iou"] + 0.03, (r, off)


def test_share_of_peak_against_numpy():
    rng = np.random.default_rng(3)
    a = rng.uniform(0.0, 1.0, (24, 30)).astype(np.float32)
    binary = np.zeros(a.shape, np.uint8)
    binary[2:10, 3:12] = 1  # two separate regions with peaks of their own
    binary[14:22, 15:28] = 1
    a[5, 6], a[18, 20] = 20.0, 5.0
    got = contact._share_of_peak(a, binary, 0.1)
    want = np.zeros_like(binary)
    for sl in (np.s_[2:10, 3:12], np.s_[14:22, 15:28]):
        region = a[sl]
        want[sl] = region >= 0.1 * region.max()
    np.testing.assert_array_equal(got, want)
    assert got[2:10, 3:12].sum() < binary[2:10, 3:12].sum()  # the 20-peak region lost pixels
    assert contact._share_of_peak(a, np.zeros_like(binary), 0.1).sum() == 0


def _ring(h, w, c, r_out, r_in):
    yy, xx = np.mgrid[0:h, 0:w]
    d2 = (yy - c[0]) ** 2 + (xx - c[1]) ** 2
    return ((d2 <= r_out**2) & (d2 > r_in**2)).astype(np.uint8)


def test_filled_rings_fills_a_convex_ring_and_nothing_else():
    h, w = 96, 128
    ring = _ring(h, w, (48, 40), 20, 12)  # a smooth indenter's edge in the texture map
    thin = _ring(h, w, (48, 100), 14, 1)  # a hole 1-2 px deep: a gap between threads
    got = contact._filled_rings(ring | thin, 3.0)
    yy, xx = np.mgrid[0:h, 0:w]
    disk = ((yy - 48) ** 2 + (xx - 40) ** 2 <= 20**2).astype(np.uint8)
    np.testing.assert_array_equal(got, disk | thin)

    # a blob whose hole is under _RING_SHARE of it, and a ring with a tail (not convex: a
    # fabric region with a gap): left as they are
    blob = _ring(h, w, (48, 48), 30, 6)
    assert (np.pi * 6**2) / (np.pi * 30**2) < contact._RING_SHARE
    np.testing.assert_array_equal(contact._filled_rings(blob, 3.0), blob)
    tailed = ring.copy()
    tailed[46:51, 59:110] = 1
    np.testing.assert_array_equal(contact._filled_rings(tailed, 3.0), tailed)
    # a square frame with a deep, large hole is convex: filled
    frame = np.zeros((h, w), np.uint8)
    frame[20:70, 30:80] = 1
    frame[28:62, 38:72] = 0
    want = np.zeros_like(frame)
    want[20:70, 30:80] = 1
    np.testing.assert_array_equal(contact._filled_rings(frame, 3.0), want)
    # ... unless the hole must be deeper than it is (17 px to its nearest edge)
    np.testing.assert_array_equal(contact._filled_rings(frame, 18.0), frame)


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_channel_mean_is_numpys_mean_to_the_bit(channels):
    rng = np.random.default_rng(channels)
    for scale in (1e-4, 1.0, 300.0):
        x = (rng.normal(size=(33, 47, channels)) * scale).astype(np.float32)
        np.testing.assert_array_equal(contact._channel_mean(x), x.mean(axis=-1))
    x64 = rng.normal(size=(5, 6, 3))  # not float32: NumPy's own mean
    np.testing.assert_array_equal(contact._channel_mean(x64), x64.mean(axis=-1))


def test_median_is_numpys_median_to_the_bit():
    rng = np.random.default_rng(7)
    cases = [
        rng.normal(size=n).astype(np.float32) for n in (1, 2, 3, 4, 5, 64, 127, 12288, 12289)
    ]
    cases += [
        (rng.integers(0, 256, size=n) / 255.0).astype(np.float32) for n in (10, 11, 5000)
    ]  # 8-bit levels: many ties at the middle
    cases += [
        np.full(6, 0.25, np.float32),
        np.array([1.0, np.inf, -np.inf, 2.0], np.float32),
        np.array([np.inf, np.inf, 1.0, 2.0], np.float32),
        np.array([1.0, np.nan, 2.0], np.float32),  # NaN: NumPy's NaN
        np.zeros(0, np.float32),  # empty: NumPy's (nan, with its warning)
        rng.normal(size=(9, 14)).astype(np.float32),  # flattened, as np.median
        rng.normal(size=101),  # float64: NumPy's own
    ]
    for x in cases:
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            got, want = contact._median(x), np.median(x)
        assert np.asarray(got).dtype == np.asarray(want).dtype
        np.testing.assert_array_equal(got, want)
    cols = rng.normal(size=(1001, 3)).astype(np.float32)
    for x in (cols, cols[::2], cols[:0], (cols * 255).round() / 255):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            got, want = contact._column_medians(x), np.median(x, axis=0)
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)


def test_a_prepared_reference_gives_the_same_masks():
    ref = _background(120, 160)
    frames = [_textured(ref, _disk(120, 160, r), seed=r) for r in (20, 35, 50)]
    prepared = contact.prepare_reference(ref)
    for f in frames:
        np.testing.assert_array_equal(
            contact.contact_mask(f, prepared), contact.contact_mask(f, ref)
        )
    np.testing.assert_array_equal(
        contact.event_masks(frames, prepared),
        np.stack(
            [
                contact.event_masks([f], ref, floor=contact.event_floor(frames, ref))[0]
                for f in frames
            ]
        ),
    )
    assert contact.prepare_reference(prepared) is prepared
    with pytest.raises(TacMAEError, match="differ in size"):
        contact.contact_mask(frames[0][:60], prepared)


def test_a_strong_contact_keeps_its_edge():
    # A blurred disk: the threshold in floors alone moves its edge outwards as the contrast
    # grows; a share of the peak keeps it where it is (within the blur's spread).
    h, w = 96, 128
    disk = _disk(h, w, 14).astype(np.float32)
    blurred = cv2.GaussianBlur(disk, (0, 0), 5.0)
    cfg = dataclasses.replace(ContactConfig(), seed_factor=1.0, close_radius=0, erode=0)
    areas = {}
    for gain in (5.0, 50.0):
        for rel in (0.0, 0.4):  # 0.4 x the peak is above the threshold at both gains
            c = dataclasses.replace(cfg, tex_rel=rel)
            areas[gain, rel] = int(contact.segment(gain * blurred, c)[0].sum())
    true = disk.sum()
    assert areas[50.0, 0.0] > 1.5 * true  # the weak tail of a strong contact, counted
    assert abs(areas[50.0, 0.4] - areas[5.0, 0.4]) <= 0.02 * true  # the same edge at both
    assert abs(areas[50.0, 0.4] - true) < 0.3 * true


def _up(mask, h, w):
    return cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)


def _radial(h, w, profile):
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    return profile(np.hypot(xx - w / 2, yy - h / 2)).astype(np.float32)


def test_refine_edges_redraws_a_strong_contact_at_its_step():
    # The fine map of a small ball: a plateau (its shading) out to r = 20, the bent gel's weaker
    # halo (0.2 of it) out to 36, and the noise floor. The work-width region took the halo.
    h, w, floor = 192, 256, 0.01
    a = _radial(h, w, lambda r: np.where(r < 20, 1.0, np.where(r < 36, 0.2, 0.01)))
    coarse = cv2.resize(_disk(h, w, 36).astype(np.uint8), (128, 96), interpolation=cv2.INTER_AREA)
    cfg = ContactConfig()
    got = contact.refine_edges(coarse, (a, floor), cfg)
    assert got.shape == (h, w)
    assert contact.mask_iou(got > 0, _disk(h, w, 20)) > 0.95
    # the same region peaking under `edge_strong` floors stays as it was, at the work size
    assert contact.refine_edges(coarse, (a, 1.0 / (cfg.edge_strong - 1.0)), cfg) is coarse
    # no step at the share of the peak (a contact that shades unevenly inside): kept as well,
    # unless it shades as a blob (below)
    ramp = _radial(h, w, lambda r: np.clip(1.0 - r / 40.0, 0.01, 1.0))
    no_blob = dataclasses.replace(cfg, edge_blob=0.0)
    assert contact.refine_edges(coarse, (ramp, floor), no_blob) is coarse
    rise, fall = (lambda r: 0.1 + 0.9 * (r / 20) ** 2), (lambda r: np.clip(2 - r / 20, 0, 1))
    ring = _radial(h, w, lambda r: np.where(r < 20, rise(r), fall(r)))
    assert not contact._is_blob(ring, _up(coarse, h, w), 1.0, cfg)  # a ball's ring
    assert contact.refine_edges(coarse, (ring, floor), cfg) is coarse
    # a ragged plateau (a textured contact's uneven shading) with the same step: kept too
    ys, xs = np.mgrid[0:h, 0:w]
    ragged = np.where(np.hypot(xs - w / 2, ys - h / 2) < 20, 1.0, 0.01)
    cross = (np.abs(xs - w / 2) < 8) | (np.abs(ys - h / 2) < 8)  # wider than the closing
    ragged = np.where(cross, 0.01, ragged)
    ragged = np.where(np.hypot(xs - w / 2, ys - h / 2) < 33, np.maximum(ragged, 0.2), ragged)
    assert contact._solidity((ragged >= 0.4).astype(np.uint8)) < cfg.edge_convex
    assert contact.refine_edges(coarse, (ragged.astype(np.float32), floor), cfg) is coarse
    # two regions, one redrawn: the other keeps its work-width outline, upsampled
    two = coarse.copy()
    two[:20, :20] = 1  # a corner region where the map is at its floor
    both = contact.refine_edges(two, (a, floor), cfg)
    up = cv2.resize(two, (w, h), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(both[:40, :40], up[:40, :40])
    assert contact.mask_iou(both[60:, 60:] > 0, _disk(h, w, 20)[60:, 60:]) > 0.95
    assert contact._solidity(_disk(h, w, 20).astype(np.uint8)) > 0.97
    # off: the mask as it is
    assert contact.refine_edges(coarse, None, cfg) is coarse


def test_a_blob_ends_where_its_shading_fades_to_edge_floors():
    # A sensor that saturates on steep slopes (the GelSight Mini's real presses) shades a ball
    # as a blob that fades out through the contact's edge, with no plateau to step down from:
    # its edge is where the fine map falls to `edge_floors` floors, wherever the work-width
    # region ended (here inside it, as the smooth path's share of the peak leaves it).
    h, w, floor = 192, 256, 0.01
    cfg = ContactConfig()
    edge = 40.0 * (1.0 - cfg.edge_floors * floor)  # 1 - r / 40 falls to 18 floors at r = 32.8
    blob = _radial(h, w, lambda r: np.clip(1.0 - r / 40.0, 0.01, 1.0))
    for work_radius in (26, 36):  # the work-width region inside the edge, or outside it
        coarse = cv2.resize(
            _disk(h, w, work_radius).astype(np.uint8), (128, 96), interpolation=cv2.INTER_AREA
        )
        assert contact._is_blob(blob, _up(coarse, h, w), 1.0, cfg)
        got = contact.refine_edges(coarse, (blob, floor), cfg)
        assert contact.mask_iou(got > 0, _disk(h, w, round(edge))) > 0.93, work_radius
    # a strong blob whose share of the peak lies further out than edge_floors keeps that share
    dim = dataclasses.replace(cfg, edge_floors=70.0)
    coarse = cv2.resize(_disk(h, w, 20).astype(np.uint8), (128, 96), interpolation=cv2.INTER_AREA)
    assert contact.refine_edges(coarse, (blob, floor), dim) is coarse
    # off: as before
    off = dataclasses.replace(cfg, edge_blob=0.0)
    assert contact.refine_edges(coarse, (blob, floor), off) is coarse


def test_a_small_strong_ball_keeps_its_size():
    # A ball covering 1.5% of a 480x640 field, shaded strongly (as the real frames:
    # 24-33 grey levels inside), the gel bent around it shading 0.15 of that out to twice its
    # radius, the markers' grid and camera noise. At the work width the bend is contact.
    h, w = 480, 640
    r = int(np.sqrt(0.015 * h * w / np.pi))
    ref = _noisy(_background(h, w), seed=7)
    shade = _radial(h, w, lambda d: np.where(d < r, 30.0, np.where(d < 2 * r, 4.5, 0.0)))
    frame = _noisy(ref.astype(np.float32) + shade[..., None], seed=8)
    truth = _disk(h, w, r)
    m = contact.contact_mask(frame, ref)
    off = contact.contact_mask(frame, ref, dataclasses.replace(ContactConfig(), edge_width=0))
    assert contact.mask_iou(m, truth) > 0.85
    assert contact.mask_iou(m, truth) > contact.mask_iou(off, truth) + 0.1


# --- smooth indenters rendered with taxim (spheres, cylinders, flat punches) -------------------

_INDENTER_SEED = 4242  # test scenes only, never tune on it; the constants were tuned on 11-12


@pytest.fixture(scope="module")
def indenter_scenes():
    """Scenes per (gel, size), rendered once per module: 3 presses per kind at 120x160, 1 at
    480x640 (taxim renders 480x640 at about 0.45 s a frame), 2 no-contact frames each."""
    return {
        (cal, hw): indenters.scene(cal, hw, 3 if hw[0] == 120 else 1, _INDENTER_SEED)
        for cal in ("gelsight", "gelsight_mini")
        for hw in ((120, 160), (480, 640))
    }


@pytest.mark.parametrize("calibration", ["gelsight", "gelsight_mini"])
@pytest.mark.parametrize("hw", [(120, 160), (480, 640)])
def test_spheres_and_no_contact_with_drift(indenter_scenes, calibration, hw):
    presses, frames, ref, truth = indenter_scenes[(calibration, hw)]
    assert [p.fraction for p in presses].count(0.0) == 2
    r = indenters.measure(presses, frames, ref, truth)
    assert r["no_contact_max"] <= 0.002, r  # markers, noise, drift and gradient: no contact
    # A regression floor, not the target: the 0.85 is the strict xfail below. Spheres
    # read 0.71-0.90 on the bench (seed 77).
    assert r["sphere"] >= 0.6, r


@pytest.mark.xfail(
    strict=True,
    reason="cylinders and flat punches: on the flat gel a diagonal strip shades little more "
    "than the bend beside it; a punch's rim open on one side is filled out to its edge",
)
def test_all_indenters_reach_the_target(indenter_scenes):
    for key, scene in indenter_scenes.items():
        r = indenters.measure(*scene)
        assert r["all"] >= 0.85, (key, r)


def test_indenter_truth_follows_the_target_fraction():
    # the scene's own bookkeeping, independent of the detector: depth by bisection on the truth
    px_mm, hw = 0.118, (120, 160)
    gel = np.zeros(hw, np.float32)
    p = indenters.Press("sphere", 5.0, (0.0, 0.0), 0.0, 0.1)
    gap = -indenters.elevation(p, hw, px_mm) - gel
    gap -= gap.min()
    depth = indenters.press_depth(gap, px_mm, 0.1)
    # a sphere into a flat gel: a cap of height h = depth - TRUE_CONTACT_MM, radius
    # sqrt(2 R h - h^2) mm
    h = depth - synth.TRUE_CONTACT_MM
    a_px = np.sqrt(2 * 5.0 * h - h * h) / px_mm
    frac = synth.true_contact(np.maximum(depth - gap, 0.0), px_mm).mean()
    assert frac == pytest.approx(0.1, abs=0.02)
    assert np.pi * a_px**2 / (hw[0] * hw[1]) == pytest.approx(frac, rel=0.05)


# Drawn at random (secrets.randbelow) for this test alone; the small-sphere changes (smooth
# erosion, textured regions seeded by a smooth contact) were tuned on seeds 31-32.
_SMALL_SPHERE_SEED = 45007


@pytest.mark.parametrize("calibration", ["gelsight", "gelsight_mini"])
def test_small_spheres(calibration):
    # A calibration ball covering 1-4% of the field (as in the real GelSight frames: a
    # contact 40-70 px across at 480x640), 5 presses at 240x320 with markers, noise and drift.
    # The tuning seeds read 0.84-0.87 (domed) and 0.76-0.80 (flat) here; the detector before
    # the change 0.75-0.80 and 0.70-0.75; the fixed-threshold baseline on real frames
    # 0.58 and 0.65.
    presses, frames, ref, truth = indenters.scene(
        calibration, (240, 320), 5, _SMALL_SPHERE_SEED, kinds=("sphere",), fractions=(0.01, 0.04)
    )
    r = indenters.measure(presses, frames, ref, truth, min_true=0.005)
    assert r["no_contact_max"] <= 0.002, r
    assert r["sphere"] >= 0.7, r


# Drawn at random (secrets.randbelow) for this test alone; the edge refinement was tuned on
# fabric seeds 101-102, indenters 11 and small spheres 31-32.
_STRONG_BALL_SEED = 526995


def test_small_balls_on_a_sensor_that_shades_4x_more():
    # The real case: a calibration ball covering 1-4% of the field on a sensor that
    # shades 4x more than taxim's calibration (domed gel; the flat gel gains little, README).
    # The bench (seed 77) reads 0.89-0.92 at 120x160-480x640, 0.38-0.45 without the refinement.
    scene = indenters.scene(
        "gelsight",
        (240, 320),
        5,
        _STRONG_BALL_SEED,
        kinds=("sphere",),
        fractions=(0.01, 0.04),
        cond=indenters.Conditions(contrast=4.0),
    )
    r = indenters.measure(*scene, min_true=0.005)
    off = indenters.measure(
        *scene, dataclasses.replace(ContactConfig(), edge_width=0), min_true=0.005
    )
    assert r["no_contact_max"] <= 0.002, r
    assert r["sphere"] >= 0.8, r
    assert r["sphere"] > off["sphere"] + 0.2, (r, off)


# Drawn at random (secrets.randbelow) for this test alone; the ring fill's shares (0.2 of the
# region, convexity 0.9, 3 px deep) were set beforehand and checked on indenters 11 and fabric
# seeds 7 and 101.
_RING_SEED = 674335


def test_a_ring_of_texture_around_a_ball_is_its_contact():
    # On the flat gel taxim shades a ball faintly: what the textured path sees is a ring at the
    # contact's edge, which the erosion broke into arcs (IoU 0.2-0.4 on such presses). Filled,
    # those presses read about 0.9; the rest do not move.
    scene = indenters.scene("gelsight_mini", (120, 160), 16, _RING_SEED, kinds=("sphere",))
    on, false_on = indenters.press_scores(*scene)
    off, false_off = indenters.press_scores(
        *scene, dataclasses.replace(ContactConfig(), ring_fill=0.0)
    )
    gain = np.array(on["sphere"]) - np.array(off["sphere"])
    assert max(false_on) <= 0.002 and max(false_off) <= 0.002
    assert gain.min() >= -0.01, gain
    assert (gain > 0.3).sum() >= 1, gain
    assert np.mean(on["sphere"]) >= np.mean(off["sphere"]) + 0.03, (on, off)


def test_resize_mask_is_the_area_share_of_each_block():
    rng = np.random.default_rng(3)
    mask = rng.random((48, 64)) < 0.4
    share = mask.reshape(12, 4, 16, 4).mean(axis=(1, 3))  # NumPy: each 4x4 block's share
    np.testing.assert_array_equal(contact.resize_mask(mask, (12, 16)), share >= 0.5)
    np.testing.assert_array_equal(contact.resize_mask(mask, (48, 64)), mask)


def test_event_contact_is_event_fractions_and_their_masks_at_the_stored_size():
    """What data preparation stores: the fractions of `event_fractions` bit for bit, and the
    same detection's masks, which resized to the stored size are close to the frame-size
    masks of `event_masks`, resized alike."""
    ref = _background(120, 160)
    frames = [_textured(ref, _disk(120, 160, r), seed=r) for r in (20, 35, 50)]
    fractions, found = contact.event_contact(frames, ref)
    assert fractions == contact.event_fractions(frames, ref)
    assert fractions == [float(m.mean()) for m in found]
    masks = np.stack([contact.resize_mask(m, (30, 40)) for m in found])
    assert masks.shape == (3, 30, 40) and masks.dtype == bool
    np.testing.assert_allclose(masks.mean(axis=(1, 2)), fractions, atol=0.02)
    full = contact.event_masks(frames, ref)
    for m, f in zip(masks, full, strict=True):
        want = contact.resize_mask(f, (30, 40))
        assert (m & want).sum() / (m | want).sum() > 0.95
    assert contact.event_contact([], ref) == ([], [])


def test_frame_scores_are_the_values_behind_evaluate():
    # Two presses (two references), three frames each, one frame with no true contact: the
    # per-frame scores keep input order, name each frame's press, skip frames under
    # `min_true`, and average to `evaluate`'s numbers.
    rng = np.random.default_rng(4)
    refs, frames, truth = [], [], []
    yy, xx = np.mgrid[:96, :128]
    for press in range(2):
        ref = np.clip(rng.normal(128, 2, (96, 128, 3)), 0, 255).astype(np.uint8)
        for r in (0, 16, 22):
            disk = (yy - 48) ** 2 + (xx - 40 - 20 * press) ** 2 < r * r
            f = ref.astype(np.float32) + 60 * disk[..., None]
            frames.append(np.clip(f + rng.normal(0, 2, f.shape), 0, 255).astype(np.uint8))
            refs.append(ref)
            truth.append(disk)
    frames, refs, truth = np.array(frames), np.array(refs), np.array(truth)
    s = contact.frame_scores(frames, refs, truth, min_true=0.05)
    assert list(s["index"]) == [1, 2, 4, 5] and list(s["press"]) == [0, 0, 1, 1]
    assert s["iou"].shape == s["error"].shape == (4,)
    assert np.all((s["iou"] >= 0) & (s["iou"] <= 1)) and s["iou"].mean() > 0.5  # found
    r = contact.evaluate(frames, refs, truth, min_true=0.05)
    assert r["frames"] == 4
    assert r["iou"] == pytest.approx(s["iou"].mean())
    assert r["mae"] == pytest.approx(s["error"].mean())
    # with_masks: the masks those scores were computed on, one per kept frame
    m = contact.frame_scores(frames, refs, truth, min_true=0.05, with_masks=True)
    assert "masks" not in s and m["masks"].shape == (4, 96, 128) and m["masks"].dtype == bool
    for k, i in enumerate(m["index"]):
        assert contact.mask_iou(m["masks"][k], truth[i]) == m["iou"][k]
        assert abs(m["masks"][k].mean() - truth[i].mean()) == m["error"][k]
    np.testing.assert_array_equal(m["iou"], s["iou"])


def _ball_presses(gains, n=6, seed=0, hw=(120, 160)):
    """A sensor whose colour change is `J @ slope`: slopes along x shade along `U1` with gain
    `gains[0]`, slopes along y along `U2` with `gains[1]`; `n` presses of balls of radius 12-20
    px on a lit, noisy reference (float frames in [0, 1]) and the sensor's matrix `J [3, 2]`."""
    rng = np.random.default_rng(seed)
    h, w = hw
    j = np.stack([_U1 * gains[0], _U2 * gains[1]], 1)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    lit = 0.45 + 0.1 * (xs / w)[..., None] * np.array([1.0, 0.8, 0.6])
    ref = (lit + rng.normal(0, 0.004, (h, w, 3))).astype(np.float32)
    frames = []
    for _ in range(n):
        cx, cy, r = rng.uniform(50, 110), rng.uniform(40, 80), rng.uniform(12, 20)
        z = np.sqrt(np.maximum(r * r - (xs - cx) ** 2 - (ys - cy) ** 2, 0))
        gy, gx = (np.clip(g, -3, 3) for g in np.gradient(z))
        f = ref + 0.05 * (np.stack([gx, gy], -1) @ j.T) + rng.normal(0, 0.004, (h, w, 3))
        frames.append(np.clip(f, 0, 1).astype(np.float32))
    return frames, ref, j


_U1 = np.array([0.8, 0.0, -0.6])  # red against blue: a GelSight Mini's vertical slopes
_U2 = np.array([0.0, 1.0, 0.0])  # green alone: its horizontal ones


def test_slope_balance_evens_out_a_sensor_that_shades_one_way_weakly():
    # Slopes along y shade 2.5x weaker than along x. Estimated from the ball presses alone (no
    # labels), the matrix leaves the strong direction as it is and raises the weak one, so a
    # unit slope shades alike either way (within the estimate's few percent: it reads the
    # strongly shaded pixels, where the strong direction is over-represented).
    frames, ref, j = _ball_presses((1.0, 0.4))
    m = np.reshape(contact.slope_balance(frames, ref), (3, 3))
    np.testing.assert_allclose(m, m.T, atol=1e-3)
    np.testing.assert_allclose(m @ _U1, _U1, atol=0.02)
    x, y = np.linalg.norm(m @ j, axis=0)
    assert x == pytest.approx(1.0, abs=0.02) and y == pytest.approx(1.0, rel=0.1), (x, y)
    # an even sensor is left (nearly) alone, and frames without contact give no estimate
    frames, ref, _ = _ball_presses((1.0, 1.0), seed=1)
    m = np.reshape(contact.slope_balance(frames, ref), (3, 3))
    np.testing.assert_allclose(m, np.eye(3), atol=0.1)
    assert contact.slope_balance([ref + np.float32(0.002)] * 3, ref) == ()


def test_a_slope_balance_changes_only_what_it_maps():
    # The identity leaves every map as it was, bit for bit; a real balance shades the weak
    # direction up; grey frames have no colour to balance: a one-line error, as is a matrix
    # of the wrong size.
    frames, ref, _ = _ball_presses((1.0, 0.4), n=1)
    eye = tuple(float(v) for v in np.eye(3).reshape(-1))
    plain = contact.evidence_maps(frames[0], ref)
    same = contact.evidence_maps(frames[0], ref, ContactConfig(slope_balance=eye))
    for a, b in zip(plain, same, strict=True):
        np.testing.assert_array_equal(a, b)
    b = contact.slope_balance(*_ball_presses((1.0, 0.4))[:2])
    up = contact.evidence_maps(frames[0], ref, ContactConfig(slope_balance=b))
    assert up[1].max() > plain[1].max()
    grey = frames[0][..., :1]
    with pytest.raises(TacMAEError, match="slope_balance is a colour matrix for RGB frames"):
        contact.contact_mask(grey, ref[..., :1], ContactConfig(slope_balance=b))
    cd = config_lib.default_configdict()
    cd.data.contact.slope_balance = (1.0,) * 8
    with pytest.raises(TacMAEError, match="slope_balance: empty .* got 8 values"):
        config_lib.from_configdict(cd)
