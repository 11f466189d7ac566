"""Contact area of a tactile frame against its no-contact reference frame (OpenCV).

The paper measures contact with `findContours`; the recipe here follows PyTouch, with the
constants calibrated on taxim ground truth of simulation seeds 101 and 102, apart from the
held-out presses that `bench/data_throughput.py --contact` (seed 7) and
`tests/test_contact.py` (seed 2024) measure:

1. frame and reference resized to `work_width` (all pixel sizes are at that width);
2. difference, minus its median (a global brightness drift cancels), split by a Gaussian
   (`highpass`) into a smooth part and the rest: the imprint of the fabric is textured, while
   a gel bent beside a contact (taxim's spread deformation, a real gel's too) shades smoothly;
3. mean absolute high-passed difference over channels, box blur; marker dots (dark in frame
   or reference) are left out of the average, so markers and their shifts do not count; minus
   `smooth_weight` x the box-blurred mean absolute smooth part (a large smooth shading with
   little texture on it is a bend, not a contact: with the other constants recalibrated for
   it, the IoU on held-out presses went from 0.822 to 0.863 on the flat `gelsight_mini` gel
   and from 0.866 to 0.875 on the domed `gelsight` gel);
4. threshold, opening, erosion (undoes the blur's spread), regions kept only if they reach
   `seed_factor * threshold` somewhere (hysteresis), closing by `CLOSE_RADIUS` (the gaps
   between touching threads belong to the contact, as in the simulated truth);
5. external contours, small ones dropped, the rest filled; area over the field.
"""

from __future__ import annotations

import cv2
import numpy as np

from tacmae_jax.config import ContactConfig

# Closing radius (px at `work_width`) bridging the untouched gaps between touching threads, as
# the simulated truth does (`synth.TRUE_CLOSE_MM`, 1 mm: about 9 px of the default field).
# Calibrated with the thresholds; a `ContactConfig` field once the config gains one.
CLOSE_RADIUS = 9


def _as_float(img: np.ndarray) -> np.ndarray:
    """uint8 `[H, W, C]` / `[H, W]` or float in [0, 1] -> float32 `[H, W, C]`."""
    img = np.asarray(img)
    if img.ndim == 2:
        img = img[..., None]
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return img.astype(np.float32)


def _work_shape(shape: tuple[int, int], width: int) -> tuple[int, int]:
    h, w = shape
    return max(1, round(h * width / w)), width


def _resize(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if img.shape[:2] != hw:
        interp = cv2.INTER_AREA if hw[1] < img.shape[1] else cv2.INTER_LINEAR
        img = cv2.resize(img, (hw[1], hw[0]), interpolation=interp)
    return img.reshape(hw + (-1,))


def marker_mask(img: np.ndarray, contrast: float) -> np.ndarray:
    """Marker dots of a float `[h, w, C]` image: darker than `(1 - contrast)` x surround."""
    gray = img.mean(axis=-1)
    surround = cv2.blur(gray, (9, 9), borderType=cv2.BORDER_REFLECT)
    return gray < (1.0 - contrast) * surround


def difference_map(
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig | None = None
) -> np.ndarray:
    """Contact evidence at the working size, `[h, w]` float32: the blurred mean |high-passed
    frame - reference| (markers left out) minus `smooth_weight` x the blurred mean |smooth part|."""
    cfg = cfg or ContactConfig()
    f, r = _as_float(frame), _as_float(reference)
    if f.shape != r.shape:
        raise ValueError(f"frame {f.shape} and reference {r.shape} differ in shape")
    hw = _work_shape(f.shape[:2], cfg.work_width)
    f, r = _resize(f, hw), _resize(r, hw)
    d = f - r
    d = d - np.median(d.reshape(-1, d.shape[-1]), axis=0)
    k = (max(1, cfg.blur),) * 2
    smooth = None
    if cfg.highpass > 0:
        low = cv2.GaussianBlur(d, (0, 0), cfg.highpass, borderType=cv2.BORDER_REFLECT)
        low = low.reshape(d.shape)
        d = d - low
        if cfg.smooth_weight > 0:
            smooth = cv2.blur(np.abs(low).mean(axis=-1), k, borderType=cv2.BORDER_REFLECT)
    a = np.abs(d).mean(axis=-1)
    if cfg.marker_contrast <= 0:
        out = cv2.blur(a, k, borderType=cv2.BORDER_REFLECT)
    else:
        markers = marker_mask(f, cfg.marker_contrast) | marker_mask(r, cfg.marker_contrast)
        keep = cv2.dilate(markers.astype(np.uint8), np.ones((3, 3), np.uint8))
        keep = 1.0 - keep.astype(np.float32)
        num = cv2.blur(a * keep, k, borderType=cv2.BORDER_REFLECT)
        den = cv2.blur(keep, k, borderType=cv2.BORDER_REFLECT)
        out = num / np.maximum(den, 0.05)
    if smooth is not None:
        out = out - cfg.smooth_weight * smooth
    return out


def _filled_contours(binary: np.ndarray, min_area: float) -> tuple[np.ndarray, list]:
    """External contours of a uint8 mask, small ones dropped, filled: (mask uint8, contours)."""
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    kept = [c for c in contours if cv2.contourArea(c) >= min_area]
    filled = np.zeros_like(binary)
    if kept:
        cv2.drawContours(filled, kept, -1, 1, thickness=cv2.FILLED)
    return filled, kept


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)


def _work_mask(
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig
) -> tuple[np.ndarray, list]:
    """Filled contact mask at the working size (uint8 0/1) and its kept contours."""
    return segment(difference_map(frame, reference, cfg), cfg)


def segment(a: np.ndarray, cfg: ContactConfig) -> tuple[np.ndarray, list]:
    """Difference map `[h, w]` -> filled contact mask (uint8 0/1) and the kept contours."""
    binary = (a > cfg.threshold).astype(np.uint8)
    if cfg.open_kernel > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.open_kernel,) * 2)
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)
    if cfg.erode > 0:
        binary = cv2.erode(binary, _disk(cfg.erode))
    if cfg.seed_factor > 1:
        _, labels = cv2.connectedComponents(binary)
        strong = np.unique(labels[(a > cfg.seed_factor * cfg.threshold) & (binary > 0)])
        binary = np.isin(labels, strong[strong > 0]).astype(np.uint8)
    if CLOSE_RADIUS > 0:  # edge-padded: bays that open onto the field border close too
        r = CLOSE_RADIUS
        padded = np.pad(binary, r, mode="edge")
        binary = cv2.morphologyEx(padded, cv2.MORPH_CLOSE, _disk(r))[r:-r, r:-r]
    return _filled_contours(binary, cfg.min_area_fraction * binary.size)


def contact_mask(
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig | None = None
) -> np.ndarray:
    """Detected contact region of `frame` (`[H, W, C]` uint8 or float): bool `[H, W]`."""
    cfg = cfg or ContactConfig()
    filled, _ = _work_mask(frame, reference, cfg)
    h, w = np.asarray(frame).shape[:2]
    return cv2.resize(filled, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)


def contact_fraction(
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig | None = None
) -> float:
    """Filled contour area of the contact region over the sensor field, in [0, 1]."""
    cfg = cfg or ContactConfig()
    filled, _ = _work_mask(frame, reference, cfg)
    return float(filled.mean())


def contact_contours(
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig | None = None
) -> list[np.ndarray]:
    """The kept external contours, as OpenCV point arrays in `frame` pixel coordinates."""
    cfg = cfg or ContactConfig()
    filled, kept = _work_mask(frame, reference, cfg)
    sy = np.asarray(frame).shape[0] / filled.shape[0]
    sx = np.asarray(frame).shape[1] / filled.shape[1]
    scale = np.array([sx, sy], np.float32)
    return [np.round((c.astype(np.float32) + 0.5) * scale - 0.5).astype(np.int32) for c in kept]


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks; 1.0 when both are empty."""
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def evaluate(
    frames: np.ndarray,
    references: np.ndarray,
    true_masks: np.ndarray,
    cfg: ContactConfig | None = None,
    min_true: float = 0.05,
) -> dict[str, float]:
    """Mean IoU and fraction MAE over frames with true contact >= `min_true`.

    `frames [N, H, W, C]`, `references [N, H, W, C]` (one per frame), `true_masks [N, H, W]`.
    """
    ious, errs = [], []
    for f, r, t in zip(frames, references, true_masks, strict=True):
        if t.mean() < min_true:
            continue
        m = contact_mask(f, r, cfg)
        ious.append(mask_iou(m, t))
        errs.append(abs(m.mean() - t.mean()))
    if not ious:
        return {"iou": float("nan"), "mae": float("nan"), "frames": 0}
    return {"iou": float(np.mean(ious)), "mae": float(np.mean(errs)), "frames": len(ious)}
