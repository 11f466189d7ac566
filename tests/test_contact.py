"""Contact area: drawn shapes of known area, robustness to markers and noise, and agreement
with taxim ground truth on held-out simulated presses of both calibrations."""

import dataclasses

import cv2
import numpy as np
import pytest

from tacmae_jax import config as config_lib
from tacmae_jax.config import ContactConfig
from tacmae_jax.data import contact, synth
from tacmae_jax.data.writer import field_window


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


def test_smooth_bend_beside_a_contact_does_not_count():
    # A textured contact band with the gel's smooth shading falling off beside it (the bend of
    # a pressed gel): the smooth part's penalty keeps the detection on the band.
    ref = _background(128, 128)
    band = np.zeros((128, 128), bool)
    band[:, :30] = True
    dist = cv2.distanceTransform((~band).astype(np.uint8), cv2.DIST_L2, 5)
    bend = 60 * np.exp(-dist / 6) * ~band
    frame = _textured(ref, band).astype(np.float32) + bend[..., None] * np.array([1, -0.5, 0.3])
    frame = np.clip(frame, 0, 255).astype(np.uint8)
    iou = {
        w: contact.mask_iou(contact.contact_mask(frame, ref, ContactConfig(smooth_weight=w)), band)
        for w in (0.0, ContactConfig().smooth_weight)
    }
    assert iou[ContactConfig().smooth_weight] > 0.95 > iou[0.0] + 0.03, iou


def _heldout(calibration: str):
    """Frames, references and true masks of presses never used for calibration."""
    base = config_lib.Config()
    s = dataclasses.replace(
        base.data.synth, calibration=calibration, seed=2024, num_classes=10, events_per_class=2
    )
    cfg = config_lib.replace(base, data={"synth": s})
    win = field_window(s.render_hw, cfg.data.image_size, cfg.data.fit)
    frames, refs, truth = [], [], []
    for ev in synth.simulate(cfg):
        frames += list(ev.frames[(slice(None), *win)])
        refs += [ev.reference[win]] * len(ev.frames)
        truth += list(ev.true_masks[(slice(None), *win)])
    return np.array(frames), np.array(refs), np.array(truth)


# The target is IoU >= 0.85 and fraction MAE <= 0.05, asserted as it is. Measured here (20
# held-out events per calibration, markers and noise on): gelsight 0.888 / 0.018, gelsight_mini
# 0.868 / 0.029; the larger run of bench/data_throughput.py --contact (80 events, seed 7) gives
# 0.875 / 0.024 and 0.863 / 0.032.
@pytest.mark.slow
@pytest.mark.parametrize("calibration", ["gelsight", "gelsight_mini"])
def test_agrees_with_taxim_ground_truth(calibration):
    frames, refs, truth = _heldout(calibration)
    r = contact.evaluate(frames, refs, truth, ContactConfig())
    assert r["frames"] > 100
    assert r["iou"] >= 0.85, r
    assert r["mae"] <= 0.05, r
