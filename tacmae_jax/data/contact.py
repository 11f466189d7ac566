"""Contact area of a tactile frame against its no-contact reference frame (OpenCV).

The paper measures contact with `findContours`. Thresholds are in units of the sensor's noise
floor, measured on the data, so one setting holds across sensors, gains and frame sizes:

1. frame and reference resized to `work_width` (all pixel sizes are at that width); marker
   dots (dark in frame or reference) left out of every average;
2. the frame's gain drift (ratio of medians) and a slow illumination gradient (a plane) against
   the reference removed, both fitted over the field a first pass calls untouched; where the
   sensor is calibrated, each pixel's colour change mapped by its `slope_balance`, so that a
   slope shades alike whichever way it faces (`slope_balance` estimates it from ball presses);
3. the difference split by a Gaussian (`highpass`) into texture and smooth shading; the noise
   floor is the `floor_quantile` of the blurred mean |texture| (`noise_floor`), for a press
   the lowest over its frames (`event_floor`: a full-contact frame has no untouched field);
4. textured contact (fabric): texture above `threshold` floors less `smooth_weight` x the weak
   smooth shading (a gel bent beside a contact shades smoothly, a contact is textured), and
   above `tex_rel` x its region's peak (floors scale with the noise, a contact's halo with
   the sensor's contrast: the gel bent around a strong contact is far above the floor);
   opening, erosion (undoes the blur's spread), hysteresis (`seed_factor`, or touching a
   smooth contact of step 5: a small ball's texture rarely reaches the seed level);
5. smooth contact (ball, can, flat punch; `smooth_contact`): shading follows the gel's slope,
   so a ball or a can fills its strong shading, while a flat face is the unshaded hole inside
   the rim where the gel slopes away from it; regions peaking above `smooth_peak` floors,
   their pixels above `smooth_rel` x the peak, with texture (a merely bent gel has none),
   eroded by `smooth_erode` (the high-pass Gaussian spreads a rim's shading outwards);
6. both together, closed by `close_radius` (gaps between touching threads belong to the
   contact, as in the simulated truth), external contours, small ones dropped, filled;
7. a strong contact's edge redrawn at `edge_width` (`refine_edges`): where the difference
   drops from its plateau, a share of the region's peak, if that outline is convex and the
   drop a step (a ball's, a can's or a punch's edge; a textured contact shades unevenly
   inside, and its share of the peak is ragged: it keeps its work-width region); a contact
   that shades as a blob (bright centre: a sensor that saturates) ends at `edge_floors` floors.

The constants are tuned on simulated presses (fabric seeds 101-103, indenter seeds 11-12, small
spheres 31-32; step 7 on fabric 101-102, indenters 11 and small spheres 31-32 at contrast 1
and 4) and, for `smooth_erode` and the blob edge, on the even-numbered half of the real
calibration presses that ship with taxim (`data.real_presses`; the odd half is held out), and
can be fitted to a sensor from labelled presses (`data.calibrate`).
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np

from tacmae_jax.config import ContactConfig
from tacmae_jax.errors import TacMAEError


def _as_float(img: np.ndarray, what: str = "frame") -> np.ndarray:
    """uint8 `[H, W, C]` / `[H, W]` or float in [0, 1] -> float32 `[H, W, C]` (C 1 or 3).
    Anything else is a `TacMAEError` naming `what`: other integer pixels (a 16-bit camera's,
    a list of ints) or floats beyond [0, 1] would be read on another scale than the noise
    floor's minimum, an alpha channel averaged in as a colour, a batch fail inside OpenCV."""
    img = np.asarray(img)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[-1] not in (1, 3) or min(img.shape) < 1:
        hint = " (RGBA: give frame[..., :3])" if img.ndim == 3 and img.shape[-1] == 4 else ""
        raise TacMAEError(
            f"{what} of shape {img.shape}: expected one frame [H, W], [H, W, 1] or [H, W, 3]"
            f"{hint}; detect a batch frame by frame (or with event_masks)"
        )
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if not np.issubdtype(img.dtype, np.floating):
        raise TacMAEError(
            f"{what}: {img.dtype} pixels; give uint8, or floats in [0, 1] (a 16-bit camera's "
            "frames: tacmae_jax.data.ingest.to_8bit, the reference with them)"
        )
    img = img.astype(np.float32)
    lo, hi = float(img.min()), float(img.max())
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo < -1e-3 or hi > 1.0 + 1e-3:
        raise TacMAEError(
            f"{what}: float pixels from {lo:g} to {hi:g}; expected [0, 1] (divide 8-bit "
            "values by 255)"
        )
    return img


def _settings(cfg) -> ContactConfig:
    """The detector settings `cfg` (None: the defaults), or a one-line `TacMAEError`: a
    whole config or a dict of settings ended in an AttributeError deep in the detector."""
    if cfg is None:
        return ContactConfig()
    if not isinstance(cfg, ContactConfig):
        hint = " (pass cfg.data.contact)" if hasattr(cfg, "data") else ""
        hint = " (pass data.contact)" if hasattr(cfg, "contact") else hint
        raise TacMAEError(
            f"cfg: the detector's settings, a ContactConfig (a config's data.contact), got "
            f"{type(cfg).__name__}{hint}"
        )
    return cfg


def _floor(floor) -> float | None:
    """A given noise floor (None stays None), or a one-line `TacMAEError`: a floor of 0, less
    or NaN gave a mask without a word (and divide-by-zero warnings), a string a ufunc error."""
    if floor is None:
        return None
    ok = not isinstance(floor, (bool, np.bool_, str, bytes)) and np.ndim(floor) == 0
    try:
        value = float(floor) if ok else float("nan")
    except (TypeError, ValueError):
        value = float("nan")
    if not (np.isfinite(value) and value > 0):
        raise TacMAEError(f"floor: a positive noise floor (0-1 scale), got {floor!r}"[:200])
    return value


def _channel_mean(x: np.ndarray) -> np.ndarray:
    """`x.mean(axis=-1)` of a float32 `[..., C]` array, the same values, without NumPy's slow
    reduction over a short inner axis: for a few channels NumPy adds them one after another
    in float32 and divides by the count, and so does this (about 14x faster on 3 channels)."""
    c = x.shape[-1]
    if x.dtype != np.float32 or not 1 <= c <= 8:
        return x.mean(axis=-1)
    s = x[..., 0].copy()
    for k in range(1, c):
        s += x[..., k]
    s /= np.float32(c)
    return s


def _median(x: np.ndarray) -> np.floating:
    """`np.median(x)` of a float32 array, the same value, about 5x faster on a frame: one
    partition at the upper middle, the lower middle the largest value below it, their sum
    halved in float32 (NumPy's mean of the two), where NumPy's median also partitions for the
    lower middle and the largest value (its NaN check) and then reduces. Other dtypes, empty
    arrays and any NaN go to NumPy."""
    x = np.ravel(x)
    if x.dtype != np.float32 or x.size == 0 or np.isnan(x).any():
        return np.median(x)
    k = x.size // 2
    p = np.partition(x, k)
    if x.size % 2:
        return p[k]
    return (p[:k].max() + p[k]) / np.float32(2)


def _column_medians(x: np.ndarray) -> np.ndarray:
    """`np.median(x, axis=0)` of a float32 `[N, C]` array, by `_median` of each column."""
    if x.dtype != np.float32 or x.shape[0] == 0:
        return np.median(x, axis=0)
    return np.array([_median(x[:, j]) for j in range(x.shape[1])], dtype=x.dtype)


def _weighted_mean(x: np.ndarray, cfg: ContactConfig) -> np.ndarray:
    """`_channel_mean` of `x [..., C]` with the channels weighted by `cfg.channel_weights`
    (scaled to mean 1, so that the map keeps its units); the plain mean for equal weights or
    another channel count than 3."""
    w = cfg.channel_weights
    if x.shape[-1] != 3 or w[0] == w[1] == w[2]:
        return _channel_mean(x)
    return _channel_mean(x * (np.asarray(w, np.float32) * np.float32(3.0 / sum(w))))


class _Reference:
    """A no-contact reference prepared once for all the frames of a press: float32, and at
    each working size resized, with its marker dots (the work every frame would redo)."""

    def __init__(self, reference: np.ndarray):
        self.image = _as_float(reference, "reference")
        self._sized: dict = {}

    def at(self, hw: tuple[int, int], contrast: float) -> tuple[np.ndarray, np.ndarray | None]:
        key = (hw, contrast)
        if key not in self._sized:
            r = _resize(self.image, hw)
            self._sized[key] = (r, marker_mask(r, contrast) if contrast > 0 else None)
        return self._sized[key]


def prepare_reference(reference) -> _Reference:
    """A reference frame prepared for detecting many frames against it: pass the result
    wherever a `reference` is asked for (the same masks, less work per frame)."""
    return reference if isinstance(reference, _Reference) else _Reference(reference)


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
    gray = _channel_mean(img)
    surround = cv2.blur(gray, (9, 9), borderType=cv2.BORDER_REFLECT)
    return gray < (1.0 - contrast) * surround


@functools.lru_cache(maxsize=16)
def _plane_basis(h: int, w: int) -> np.ndarray:
    """`[h * w, 3]` float32: 1, x and y of each pixel, centred (read-only, shared)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    basis = np.stack([np.ones_like(xs), xs / w - 0.5, ys / h - 0.5], -1).reshape(-1, 3)
    basis.setflags(write=False)
    return basis


def _plane(d: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Least-squares plane of each channel of `d [h, w, C]` over the pixels `keep`, `[h, w, C]`
    (a slow illumination gradient between reference and frame)."""
    h, w, c = d.shape
    basis = _plane_basis(h, w)
    sel = keep.reshape(-1)  # np.compress: the rows of a boolean index, about 3x faster
    b, y = np.compress(sel, basis, axis=0), np.compress(sel, d.reshape(-1, c), axis=0)
    if len(b) < 3:
        return np.zeros_like(d)
    coef = np.linalg.solve(b.T @ b + 1e-9 * np.eye(3, dtype=b.dtype), b.T @ y)  # normal equations
    return (basis @ coef).reshape(h, w, c).astype(d.dtype)


def _blur(img: np.ndarray, k: int) -> np.ndarray:
    return cv2.blur(img, (max(1, k),) * 2, borderType=cv2.BORDER_REFLECT)


def _marker_free_blur(a: np.ndarray, keep: np.ndarray | None, k: int) -> np.ndarray:
    """Box blur of `a [h, w]` averaging only over `keep` (markers left out)."""
    if keep is None:
        return _blur(a, k)
    return _blur(a * keep, k) / np.maximum(_blur(keep, k), 0.05)


def _residual(
    frame: np.ndarray, reference: np.ndarray | _Reference, cfg: ContactConfig, width: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """frame - reference at `width` px wide, `[h, w, C]` float32, less its fitted gain drift
    and illumination plane, and the weights of the marker-free pixels (`[h, w]`, or None)."""
    ref = prepare_reference(reference)
    f, r = _as_float(frame), ref.image
    if f.shape != r.shape:
        raise TacMAEError(
            f"frame {f.shape[1]}x{f.shape[0]}x{f.shape[2]} and reference "
            f"{r.shape[1]}x{r.shape[0]}x{r.shape[2]} differ in size or channels"
        )
    for img, what in ((f, "frame"), (r, "reference")):
        if float(img.max() - img.min()) < 1.0 / 255.0:
            raise TacMAEError(
                f"{what} is constant ({'all black' if img.max() < 1.0 / 255.0 else 'one value'}): "
                "not a tactile sensor image"
            )
    hw = _work_shape(f.shape[:2], width)
    f = _resize(f, hw)
    r, r_markers = ref.at(hw, cfg.marker_contrast)
    d = f - r
    d = d - _column_medians(d.reshape(-1, d.shape[-1]))
    keep = None
    if cfg.marker_contrast > 0:
        markers = marker_mask(f, cfg.marker_contrast) | r_markers
        keep = 1.0 - cv2.dilate(markers.astype(np.uint8), np.ones((3, 3), np.uint8))
        keep = keep.astype(np.float32)
    if cfg.drift_fit:  # gain and gradient from the field the first pass calls untouched
        a = _blur(_channel_mean(np.abs(d)), max(1, round(cfg.blur * width / cfg.work_width)))
        clear = a <= 2.0 * _median(a)
        if keep is not None:
            clear &= keep > 0
        sel, c = clear.reshape(-1), f.shape[-1]
        f_clear = np.compress(sel, f.reshape(-1, c), axis=0)
        r_clear = np.compress(sel, r.reshape(-1, c), axis=0)
        gain = _column_medians(f_clear) / np.maximum(_column_medians(r_clear), 1e-3)
        d = f / gain - r
        d = d - _plane(d, clear)
    return _balanced(d, cfg.slope_balance), keep


def _balanced(d: np.ndarray, balance: tuple[float, ...]) -> np.ndarray:
    """The residual `[h, w, C]` with each pixel's colour change mapped by the sensor's slope
    balance (`ContactConfig.slope_balance`, a 3x3 matrix); unchanged where there is none."""
    if not balance:
        return d
    if d.shape[-1] != 3:
        raise TacMAEError(
            "data.contact.slope_balance is a colour matrix for RGB frames; these frames have "
            f"{d.shape[-1]} channel(s): leave it empty"
        )
    m = np.asarray(balance, np.float32).reshape(3, 3)
    return (d.reshape(-1, 3) @ m).reshape(d.shape)


BALANCE_GATE = 8.0  # slope_balance: pixels shading above this x the frame's median |residual|
BALANCE_MIN_SHARE = 0.002  # ... on at least this share of the pixels, over all frames
BALANCE_MAX_GAIN = 4.0  # ... and the weak direction raised by at most this factor


def slope_balance(frames, reference, cfg: ContactConfig | None = None) -> tuple[float, ...]:
    """The sensor's slope balance (`ContactConfig.slope_balance`: 9 floats, row-major), or
    () where the frames say too little, from presses of a ball or other round indenters,
    whose slopes face every way alike; no labels needed.

    A GelSight codes a slope's direction in the colour of its shading. Over the strongly
    shaded pixels of every frame (the mean |residual| above `BALANCE_GATE` x the frame's
    median, markers left out) the RGB changes span a plane, one direction per slope axis;
    their covariance, less the noise's (the pixels at most twice the median), has its two
    largest eigenvalues in the ratio of how strongly the sensor shades a slope along either
    axis. The matrix raises the weaker direction to the stronger (by at most
    `BALANCE_MAX_GAIN`) and leaves the strongest and the third direction (brightness, noise)
    as they are: a slope then shades alike whichever way it faces. From a fabric or an
    elongated indenter the estimate would mix the object's anisotropy in: estimate it on
    calibration presses."""
    cfg = dataclasses.replace(_settings(cfg), slope_balance=())
    reference = prepare_reference(reference)
    strong, quiet, total = [], [], 0
    for frame in frames:
        d, keep = _residual(frame, reference, cfg, cfg.work_width)
        if d.shape[-1] != 3:
            return ()
        a = _channel_mean(np.abs(d))
        med = max(float(_median(a)), 1e-6)
        usable = np.ones(a.shape, bool) if keep is None else keep > 0
        strong.append(d[usable & (a > BALANCE_GATE * med)])
        quiet.append(d[usable & (a <= 2.0 * med)])
        total += a.size
    xs, xn = np.concatenate(strong), np.concatenate(quiet)
    if len(xs) < max(BALANCE_MIN_SHARE * total, 10) or len(xn) < 10:
        return ()
    cov = np.cov(xs.T.astype(np.float64)) - np.cov(xn.T.astype(np.float64))
    lam, vec = np.linalg.eigh(cov)  # ascending
    lam, vec = lam[::-1], vec[:, ::-1]
    if lam[0] <= 0:
        return ()
    gain = BALANCE_MAX_GAIN if lam[1] <= 0 else min(np.sqrt(lam[0] / lam[1]), BALANCE_MAX_GAIN)
    m = vec @ np.diag([1.0, gain, 1.0]) @ vec.T
    return tuple(round(float(v), 4) for v in m.reshape(-1))


def evidence_maps(
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Textured and smooth contact evidence at the working size, each `[h, w]` float32: the
    blurred mean |high-passed residual| and the blurred mean |smooth residual|, where the
    residual is frame - reference minus its fitted drift, markers left out of the averages."""
    cfg = _settings(cfg)
    d, keep = _residual(frame, reference, cfg, cfg.work_width)
    low = np.zeros_like(d)
    if cfg.highpass > 0:
        low = cv2.GaussianBlur(d, (0, 0), cfg.highpass, borderType=cv2.BORDER_REFLECT)
        low = low.reshape(d.shape)
    tex = _marker_free_blur(_weighted_mean(np.abs(d - low), cfg), keep, cfg.blur)
    smooth = _weighted_mean(np.abs(low), cfg)
    return tex, smooth


# Sizes of the edge refinement, as shares of the fine map's width.
_EDGE_BOX = 0.02  # box blur of the fine |difference|
_EDGE_MARGIN = 0.04  # the new edge lies within this of the work-width region
_EDGE_CLOSE = 0.02  # closing of the new region (markers and a ball's unshaded centre)
_EDGE_RING = 0.015  # the bands inside and outside the new edge that measure its step


def edge_map(
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig
) -> tuple[np.ndarray, float] | None:
    """The fine map of `refine_edges`: the box-blurred mean |residual| at `edge_width` (or the
    frame's width if narrower), markers left out, and its noise floor; None when off."""
    if cfg.edge_width <= 0:
        return None
    width = min(cfg.edge_width, np.asarray(frame).shape[1])
    d, keep = _residual(frame, reference, cfg, width)
    a = _marker_free_blur(_weighted_mean(np.abs(d), cfg), keep, max(1, round(_EDGE_BOX * width)))
    return a, max(float(np.quantile(a, cfg.floor_quantile)), cfg.min_floor)


def refine_edges(
    mask: np.ndarray, fine: tuple[np.ndarray, float] | None, cfg: ContactConfig
) -> np.ndarray:
    """A strong contact's edge redrawn on the `edge_map`: a uint8 mask at the fine map's size,
    or `mask` itself where nothing is redrawn (or `fine` is None).

    At the work width a small contact is a few blurs across: the evidence of a ball covering
    1-2% of the field spreads over the gel bent and the markers shifted around it, and the
    mask comes out two to three times the contact. A contact's edge is where the difference
    drops from its plateau: each region of `mask` whose fine map peaks (95th percentile) above
    `edge_strong` floors becomes the part of the map above `edge_rel` x that peak near it,
    closed and filled, if that is a smooth indenter's contact: convex (`edge_convex`: a ball, a
    can, a punch; a share of a textured contact's uneven shading is ragged) and bounded by a
    step (the map drops by `edge_step` x the peak across the new edge; a slope cut anywhere is
    no edge; the step is measured within the region). A region with no such edge that shades as
    a blob (`_is_blob`: a sensor whose response saturates, as the GelSight Mini's does) fades
    out through its edge instead: it is redrawn where the map falls to `edge_floors` floors (on
    both of taxim's real calibration sets the annotated circle lies at a median 18 floors), if
    that lies outside the share of the peak, convex and with a step of `edge_step` x that level
    anywhere near the region. Any other region stays as it was."""
    if fine is None or not mask.any():
        return mask
    a, floor = fine
    h, w = a.shape
    up = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
    n, labels = cv2.connectedComponents(up)
    out, redrawn = np.zeros_like(up), False
    margin = _disk(max(1, round(_EDGE_MARGIN * w)))
    ring = _disk(max(1, round(_EDGE_RING * w)))
    rc = round(_EDGE_CLOSE * w)
    for j in range(1, n):
        region = (labels == j).astype(np.uint8)
        inside = region > 0
        peak = float(np.quantile(a[inside], 0.95))
        if peak < cfg.edge_strong * floor:
            out |= region
            continue
        near = cv2.dilate(region, margin) > 0
        edge = (ring, rc, cfg.edge_convex)
        new = _stepped(a, inside, near, inside, cfg.edge_rel * peak, cfg.edge_step * peak, edge)
        level = cfg.edge_floors * floor
        if new is None and level < cfg.edge_rel * peak and _is_blob(a, region, peak, cfg):
            new = _stepped(a, inside, near, near, level, cfg.edge_step * level, edge)
        if new is None:
            out |= region
        else:
            out |= new
            redrawn = True
    return out if redrawn else mask  # nothing redrawn: the work-width mask, as without


def _stepped(a, inside, near, outer, level: float, min_step: float, edge) -> np.ndarray | None:
    """The part of the fine map `a` at or above `level` near a region (`inside`), closed and
    filled (uint8), if it is convex and bounded by a step: the median of `a` just inside the
    new edge at least `min_step` above the median just outside it, within `outer`; else None.
    `edge`: the ring that measures the step, the closing radius, the convexity required."""
    ring, rc, convex = edge
    b = ((a >= level) & near).astype(np.uint8)
    if rc > 0:
        b = cv2.morphologyEx(np.pad(b, rc, mode="edge"), cv2.MORPH_CLOSE, _disk(rc))
        b = b[rc:-rc, rc:-rc]
    _, parts = cv2.connectedComponents(b)
    hit = np.unique(parts[inside & (b > 0)])
    new, _ = _filled_contours(np.isin(parts, hit[hit > 0]).astype(np.uint8), 0.0)
    band_in = (new > 0) & ~(cv2.erode(new, ring) > 0)
    band_out = (cv2.dilate(new, ring) > 0) & (new == 0) & outer
    if band_in.sum() < 3 or band_out.sum() < 3:
        return None
    step = float(_median(a[band_in]) - _median(a[band_out]))
    return new if step >= min_step and _solidity(new) >= convex else None


def _is_blob(a: np.ndarray, region: np.ndarray, peak: float, cfg: ContactConfig) -> bool:
    """Whether a strong region shades as a blob rather than a ring: its core (the pixels at
    least 0.6 of its largest inner distance from the edge) at `edge_blob` x its peak or more.
    A ball shades with the gel's slope, so on a sensor whose response follows the slope its
    centre is dim and its rim bright (taxim's two gels: core 0.24-0.46 of the peak; the domed
    GelSight's real presses: 0.26-0.42); where the response saturates on steep slopes, the
    centre shades as strongly as the rim (the GelSight Mini's real presses: 0.68-0.89) and the
    shading fades out through the contact's edge instead of stepping down at it."""
    if cfg.edge_blob <= 0:
        return False
    depth = _inner_distance(region)
    core = depth >= 0.6 * depth.max()
    return bool(_median(a[core]) >= cfg.edge_blob * peak)


def _inner_distance(mask: np.ndarray) -> np.ndarray:
    """Each pixel's distance (px, float32) to the nearest pixel outside the uint8 `mask`, the
    field's border counting as outside."""
    return cv2.distanceTransform(np.pad(mask, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]


def _solidity(mask: np.ndarray) -> float:
    """Area over convex-hull area of a mask's outer contours (1 for a convex region)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return _contour_solidity(contours)


def _contour_solidity(contours) -> float:
    """Area over convex-hull area of OpenCV contours (0 for none)."""
    if not contours:
        return 0.0
    hull = cv2.contourArea(cv2.convexHull(np.concatenate(contours)))
    return float(sum(cv2.contourArea(c) for c in contours) / max(hull, 1.0))


def noise_floor(tex: np.ndarray, cfg: ContactConfig) -> float:
    """The sensor's noise floor in a textured evidence map: its `floor_quantile` (the field
    away from a contact covering less than 1 - that share of it), at least `min_floor`."""
    return max(float(np.quantile(tex, cfg.floor_quantile)), cfg.min_floor)


def combine(tex: np.ndarray, smooth: np.ndarray, floor: float, cfg: ContactConfig) -> np.ndarray:
    """Textured contact evidence `[h, w]` in noise floors: the texture minus `smooth_weight` x
    the smooth shading up to `bend` floors (a gel bent beside a contact shades weakly; stronger
    shading is left to `smooth_contact`)."""
    return (tex - cfg.smooth_weight * np.minimum(smooth, cfg.bend * floor)) / floor


_SHADE_MIN = 1.5  # a smooth region shades (smooth part alone) above this x `smooth_floor`
_FACE_SHADE = 0.25  # a flat face shades below this share of its rim on average
_HOLE_COMPACT = 2.5  # a flat face's hole: area at most this x pi x its inscribed radius^2
_HOLE_SHARE = 0.15  # ... and at least this share of its rim's convex hull


def smooth_contact(
    smooth: np.ndarray, floor: float, cfg: ContactConfig, tex: np.ndarray | None = None
) -> np.ndarray:
    """Contact of a smooth indenter (ball, can, flat punch), uint8 `[h, w]`.

    Shading follows the gel's slope. A ball or a can slopes most at its rim, so its contact is
    the region its strong shading fills; a flat face does not slope at all, so its contact is
    the unshaded hole its rim encloses (the gel slopes just outside the face). Shading is the
    smooth part plus `smooth_texture` x the texture above the floor (a gentle cylinder shades
    little but its rims show in the texture); a region is connected shading above
    `smooth_floor` floors whose smooth part alone reaches 1.5 x that (texture alone is the
    textured path's) and that peaks above `smooth_peak`; its pixels above `smooth_rel` x the
    peak (within `smooth_local` px: an unevenly lit field) and with texture above
    `smooth_gate` floors (a gel merely bent beside a contact shades smoothly, without
    texture), closed by `smooth_close`. An unshaded hole inside a region's convex hull,
    compact and `rim_hole` px deep, is a face, grown by `rim_grow` px into its rim; any other
    region is filled and eroded by `smooth_erode`.
    """
    shade = smooth / floor
    s = shade
    if tex is not None and cfg.smooth_texture > 0:
        s = shade + cfg.smooth_texture * np.maximum(tex / floor - 1.0, 0.0)
    out = np.zeros(s.shape, np.uint8)
    n, labels = cv2.connectedComponents((s > cfg.smooth_floor).astype(np.uint8))
    if n <= 1:
        return out
    peak = np.zeros(n, np.float32)
    np.maximum.at(peak, labels.reshape(-1), s.reshape(-1))
    shaded = np.zeros(n, np.float32)  # texture alone is the textured path's
    np.maximum.at(shaded, labels.reshape(-1), shade.reshape(-1))
    peak[shaded < _SHADE_MIN * cfg.smooth_floor] = 0.0
    level = peak[labels]
    if cfg.smooth_local > 0:
        level = np.minimum(level, cv2.dilate(s, _disk(cfg.smooth_local)))
    rim = (s > cfg.smooth_rel * level) & (peak[labels] >= cfg.smooth_peak) & (labels > 0)
    if tex is not None and cfg.smooth_gate > 0:
        rim &= tex > cfg.smooth_gate * floor
    rim = rim.astype(np.uint8)
    if cfg.smooth_close > 0:  # edge-padded: a strip that runs off the field closes too
        r = cfg.smooth_close
        rim = cv2.morphologyEx(np.pad(rim, r, mode="edge"), cv2.MORPH_CLOSE, _disk(r))[r:-r, r:-r]
    nr, rims = cv2.connectedComponents(rim)
    for k in range(1, nr):
        region = (rims == k).astype(np.uint8)
        filled, contours = _filled_contours(region, 0.0)
        face = _face(shade, region, contours, cfg) if cfg.rim_hole > 0 else None
        if face is None:
            face = cv2.erode(filled, _disk(cfg.smooth_erode)) if cfg.smooth_erode > 0 else filled
        out |= face
    return out


def _face(s: np.ndarray, region: np.ndarray, contours: list, cfg: ContactConfig):
    """The flat face a rim `region` encloses (uint8 `[h, w]`), or None: the largest hole of
    its convex hull, if compact, deep, large enough and unshaded (`s`: the smooth shading; a
    ball's centre shades more and more towards its rim)."""
    hull = np.zeros_like(region)
    cv2.fillPoly(hull, [cv2.convexHull(np.concatenate(contours))], 1)
    hole = ((hull > 0) & (region == 0)).astype(np.uint8)
    if not hole.any():
        return None
    _, holes, stats, _ = cv2.connectedComponentsWithStats(hole)
    j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    one = (holes == j).astype(np.uint8)
    depth = float(_inner_distance(one).max())
    area = float(stats[j, cv2.CC_STAT_AREA])
    if depth < cfg.rim_hole or area > _HOLE_COMPACT * np.pi * depth**2:
        return None
    if area < _HOLE_SHARE * hull.sum() or s[one > 0].mean() >= _FACE_SHADE * s[region > 0].max():
        return None
    return cv2.dilate(one, _disk(cfg.rim_grow)) if cfg.rim_grow > 0 else one


# The settings that `smooth_contact` and `refine_edges` read (with the helpers they pass
# `cfg` to; tests/test_calibrate.py checks the lists against the code): a search over settings
# reuses either stage's result wherever these agree (`calibrate`).
SMOOTH_SETTINGS = (
    "rim_grow",
    "rim_hole",
    "smooth_close",
    "smooth_erode",
    "smooth_floor",
    "smooth_gate",
    "smooth_local",
    "smooth_peak",
    "smooth_rel",
    "smooth_texture",
)
EDGE_SETTINGS = ("edge_blob", "edge_convex", "edge_floors", "edge_rel", "edge_step", "edge_strong")


def detect(
    tex: np.ndarray,
    smooth: np.ndarray,
    floor: float,
    cfg: ContactConfig,
    smooth_found: np.ndarray | None = None,
) -> tuple[np.ndarray, list]:
    """Evidence maps -> filled contact mask at the working size (uint8 0/1), kept contours:
    textured contact and smooth-indenter contact together. `smooth_found`: `smooth_contact`
    of these maps at these settings, where it is already made."""
    if smooth_found is None:
        smooth_found = smooth_contact(smooth, floor, cfg, tex)
    return segment(combine(tex, smooth, floor, cfg), cfg, smooth_found)


def _refined(work: np.ndarray, frame, reference, cfg: ContactConfig) -> np.ndarray:
    """`refine_edges` of a frame's work-size mask, its fine map made only where there is a
    region to redraw: the mask itself, or uint8 0/1 at the edge map's size."""
    return refine_edges(work, edge_map(frame, reference, cfg) if work.any() else None, cfg)


def _frame_mask(frame, reference, maps, floor: float, cfg: ContactConfig) -> np.ndarray:
    """`detect` of one frame's evidence `maps`, its strong edges redrawn (`_refined`)."""
    return _refined(detect(*maps, floor, cfg)[0], frame, reference, cfg)


def event_floor(frames, reference: np.ndarray, cfg: ContactConfig | None = None) -> float:
    """Noise floor of a press: the lowest of its frames' own floors (a press starts with
    little contact; a frame in full contact has no untouched field to measure it on)."""
    cfg, reference = _settings(cfg), prepare_reference(reference)
    return min(noise_floor(evidence_maps(f, reference, cfg)[0], cfg) for f in frames)


def _press_masks(frames, reference, cfg: ContactConfig | None, floor: float | None) -> list:
    """`_frame_mask` of each frame of one press against one floor: the press's `event_floor`
    (its frames' maps are made once for both), or a given one."""
    cfg, reference, floor = _settings(cfg), prepare_reference(reference), _floor(floor)
    maps = [evidence_maps(f, reference, cfg) for f in frames]
    if floor is None and maps:
        floor = min(noise_floor(tex, cfg) for tex, _ in maps)
    return [_frame_mask(f, reference, m, floor, cfg) for f, m in zip(frames, maps, strict=True)]


def event_fractions(frames, reference: np.ndarray, cfg: ContactConfig | None = None) -> list[float]:
    """Contact fraction of each frame of one press, all against the press's `event_floor`."""
    return event_contact(frames, reference, cfg)[0]


def event_masks(
    frames, reference: np.ndarray, cfg: ContactConfig | None = None, floor: float | None = None
) -> np.ndarray:
    """Contact mask of each frame of one press at the frames' size, bool `[n, H, W]`, all
    against the press's `event_floor` (as `event_fractions` measures them), or against a
    given `floor` (a sensor's, measured once on no-contact frames)."""
    h, w = np.asarray(frames[0]).shape[:2]
    return np.stack(
        [
            cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
            for m in _press_masks(frames, reference, cfg, floor)
        ]
    ).astype(bool)


def resize_mask(mask: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A 0/1 mask at any size -> bool `[H, W]`: a pixel is contact where at least half of
    its area is (`cv2.INTER_AREA` of the mask)."""
    m = cv2.resize(np.asarray(mask, np.float32), (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    return m >= 0.5


def event_contact(
    frames, reference: np.ndarray, cfg: ContactConfig | None = None, floor: float | None = None
) -> tuple[list[float], list[np.ndarray]]:
    """One detection of a press, both ways data preparation keeps it: each frame's contact
    fraction (`event_fractions`, the same numbers) and its mask as the detector made it
    (uint8 0/1 at the working or the edge map's size), which the data-set writer resizes to
    the stored size (`resize_mask`) as a stored data set's `contact/` masks. `floor`: a
    noise floor measured elsewhere (a group of frames'), instead of the press's own."""
    found = _press_masks(frames, reference, cfg, floor)
    return [float(m.mean()) for m in found], found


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
    frame: np.ndarray, reference: np.ndarray, cfg: ContactConfig, floor: float | None
) -> tuple[np.ndarray, list]:
    """Filled contact mask at the working size, or the edge map's where edges are refined
    (uint8 0/1), and its kept contours."""
    reference, floor = prepare_reference(reference), _floor(floor)
    tex, smooth = evidence_maps(frame, reference, cfg)
    work, kept = detect(tex, smooth, noise_floor(tex, cfg) if floor is None else floor, cfg)
    fine = _refined(work, frame, reference, cfg)
    return (work, kept) if fine is work else _filled_contours(fine, 0.0)


def _share_of_peak(a: np.ndarray, binary: np.ndarray, rel: float) -> np.ndarray:
    """The pixels of each connected region of `binary` where `a` reaches `rel` x the region's
    peak (uint8). The edge of a blurred contact sits at a share of its plateau, whatever the
    gain; a threshold in floors alone moves it outwards as the contrast grows."""
    n, labels = cv2.connectedComponents(binary)
    if n <= 1:
        return binary
    peak = np.zeros(n, np.float32)
    np.maximum.at(peak, labels.reshape(-1), a.reshape(-1).astype(np.float32))
    return (binary.astype(bool) & (a >= rel * peak[labels])).astype(np.uint8)


_RING_SHARE = 0.2  # a ring's holes are at least this share of the region it encloses
_RING_CONVEX = 0.9  # ... and its outline is convex: area / hull area at least this


def _filled_rings(binary: np.ndarray, depth: float) -> np.ndarray:
    """`binary` (uint8) with each ring filled: a region whose holes are at least `_RING_SHARE`
    of the area its outer contour encloses, at least `depth` px deep, and whose outline is
    convex (`_RING_CONVEX`). A smooth indenter (a ball, a can, a punch) has no texture of its
    own; its edge, where the shading changes fastest, lights the textured evidence as a ring
    around the contact (on the flat gel, and where a strip runs off the field, that ring is
    all the textured path sees), and the erosion that follows would break it into arcs. A
    fabric's textured region is a blob: where it has holes they are small gaps between
    threads, or it is not convex, and it is left as it is (the fabric presses of
    `bench/data_throughput.py --contact` come out bit for bit the same)."""
    contours, tree = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if tree is None:
        return binary
    out = binary
    for i, c in enumerate(contours):
        if tree[0, i, 3] >= 0 or tree[0, i, 2] < 0:  # a hole's contour, or a region without one
            continue
        if _contour_solidity([c]) < _RING_CONVEX:
            continue
        region = np.zeros_like(binary)
        cv2.drawContours(region, [c], -1, 1, cv2.FILLED)
        holes = ((region > 0) & (binary == 0)).astype(np.uint8)
        if holes.sum() < _RING_SHARE * region.sum():
            continue
        if _inner_distance(holes).max() < depth:
            continue
        out = out | region
    return out


def segment(
    a: np.ndarray, cfg: ContactConfig, extra: np.ndarray | None = None
) -> tuple[np.ndarray, list]:
    """Textured evidence `[h, w]` (noise floors), plus an `extra` mask (uint8) of smooth
    contact, -> filled contact mask (uint8 0/1) and the kept contours. A textured region
    counts where it reaches `seed_factor` x `threshold` or touches the smooth contact; its
    pixels count above `threshold` and above `tex_rel` x the region's peak; a convex ring of
    them is filled before the erosion (`_filled_rings`)."""
    binary = (a > cfg.threshold).astype(np.uint8)
    if cfg.tex_rel > 0:
        binary = _share_of_peak(a, binary, cfg.tex_rel)
    if cfg.open_kernel > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.open_kernel,) * 2)
        binary = cv2.morphologyEx(binary, cv2.MORPH_OPEN, kernel)
    if cfg.ring_fill > 0:
        binary = _filled_rings(binary, cfg.ring_fill)
    if cfg.erode > 0:
        binary = cv2.erode(binary, _disk(cfg.erode))
    if cfg.seed_factor > 1:
        _, labels = cv2.connectedComponents(binary)
        seed = a > cfg.seed_factor * cfg.threshold
        if extra is not None:  # a textured region that a smooth contact touches is seeded
            seed = seed | (extra > 0)
        strong = np.unique(labels[seed & (binary > 0)])
        binary = np.isin(labels, strong[strong > 0]).astype(np.uint8)
    if extra is not None:
        binary = binary | extra
    if cfg.close_radius > 0:  # edge-padded: bays that open onto the field border close too
        r = cfg.close_radius
        padded = np.pad(binary, r, mode="edge")
        binary = cv2.morphologyEx(padded, cv2.MORPH_CLOSE, _disk(r))[r:-r, r:-r]
    return _filled_contours(binary, cfg.min_area_fraction * binary.size)


def contact_mask(
    frame: np.ndarray,
    reference: np.ndarray,
    cfg: ContactConfig | None = None,
    floor: float | None = None,
) -> np.ndarray:
    """Detected contact region of `frame` (`[H, W, C]` uint8 or float): bool `[H, W]`."""
    cfg = _settings(cfg)
    filled, _ = _work_mask(frame, reference, cfg, floor)
    h, w = np.asarray(frame).shape[:2]
    return cv2.resize(filled, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)


def contact_fraction(
    frame: np.ndarray,
    reference: np.ndarray,
    cfg: ContactConfig | None = None,
    floor: float | None = None,
) -> float:
    """Filled contour area of the contact region over the sensor field, in [0, 1]."""
    cfg = _settings(cfg)
    filled, _ = _work_mask(frame, reference, cfg, floor)
    return float(filled.mean())


def contact_contours(
    frame: np.ndarray,
    reference: np.ndarray,
    cfg: ContactConfig | None = None,
    floor: float | None = None,
) -> list[np.ndarray]:
    """The kept external contours, as OpenCV point arrays in `frame` pixel coordinates."""
    cfg = _settings(cfg)
    filled, kept = _work_mask(frame, reference, cfg, floor)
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

    `frames [N, H, W, C]`, `references [N, H, W, C]` (one per frame; frames sharing a
    reference are one press, measured against its `event_floor`), `true_masks [N, H, W]`.
    `frame_scores` gives the per-frame values behind the means.
    """
    s = frame_scores(frames, references, true_masks, cfg, min_true)
    if not len(s["iou"]):
        return {"iou": float("nan"), "mae": float("nan"), "frames": 0}
    iou, err = s["iou"], s["error"]
    return {"iou": float(np.mean(iou)), "mae": float(np.mean(err)), "frames": len(iou)}


def frame_scores(
    frames: np.ndarray,
    references: np.ndarray,
    true_masks: np.ndarray,
    cfg: ContactConfig | None = None,
    min_true: float = 0.05,
    with_masks: bool = False,
) -> dict[str, np.ndarray]:
    """Per frame with true contact >= `min_true` (in input order): `{"iou", "error" (|detected
    - true| fraction), "press" (the index of the frame's press, for intervals that resample
    presses, not frames: `intervals.mean_interval`), "index" (the frame's)}`, and with
    `with_masks` "masks", the detected masks of those frames (bool, the truth's size). The
    inputs and the detection are `evaluate`'s."""
    cfg = _settings(cfg)
    presses: dict[bytes, list[int]] = {}
    for i, r in enumerate(references):
        presses.setdefault(np.asarray(r).tobytes(), []).append(i)
    masks = [None] * len(frames)
    press_of = np.zeros(len(frames), np.int64)
    for p, idx in enumerate(presses.values()):
        ref = prepare_reference(references[idx[0]])
        maps = [evidence_maps(frames[i], ref, cfg) for i in idx]
        floor = min(noise_floor(tex, cfg) for tex, _ in maps)
        for i, m in zip(idx, maps, strict=True):
            work = _frame_mask(frames[i], ref, m, floor, cfg)
            h, w = true_masks[i].shape
            masks[i] = cv2.resize(work, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
            press_of[i] = p
    keep = [i for i, t in enumerate(true_masks) if t.mean() >= min_true]
    out = {
        "iou": np.array([mask_iou(masks[i], true_masks[i]) for i in keep], np.float64),
        "error": np.array(
            [abs(masks[i].mean() - true_masks[i].mean()) for i in keep], np.float64
        ),
        "press": press_of[keep],
        "index": np.array(keep, np.int64),
    }
    if with_masks:
        out["masks"] = np.array([masks[i] for i in keep], bool).reshape(-1, *true_masks.shape[1:])
    return out
