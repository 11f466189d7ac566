"""Smooth indenters pressed into the gel with taxim: spheres, cylinders, flat punches.

The scenes a GelSight user records to calibrate a sensor (a ball of known radius, a pin, a
can), with the fabric simulator's markers, noise and true contact (`synth`), plus what
happens between recording the reference and the frame on a real sensor: a global brightness
drift (gain and offset) and a slow illumination gradient. Used to test contact detection on
smooth contacts and to simulate calibration folders (`write_calibration_folder`).

An indenter's elevation is in mm on the render grid (larger = closer to the sensor, as in
`textures`); each press is driven to a target true contact fraction by bisection on depth.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from tacmae_jax.sim import synth
from tacmae_jax.sim.textures import _rotate, grid_mm

KINDS = ("sphere", "cylinder", "flat")
_FAR_MM = 10.0  # off the indenter: far from the gel
_FILLET_MM = 0.5  # edge radius of a flat punch
MAX_DEPTH_MM = 1.5  # deepest press past the first touch
# Shallowest press past the first touch: a press, not a graze. The truth counts the gel pressed
# by synth.TRUE_CONTACT_MM (0.02 mm), so a long cylinder strip or a punch face on the flat gel
# covers 2-6% of the field 0.02-0.04 mm deep, where taxim barely shades the gel; the
# shallowest sphere of the scenes (8 mm, 2%) goes 0.12 mm deep.
MIN_DEPTH_MM = 0.1
DRIFT_GAIN = 0.03  # std of the frame's gain drift against the reference
DRIFT_OFFSET = 0.01  # std of its offset drift (0-1 scale)
DRIFT_GRADIENT = 0.03  # std of the gain change across the field (slow illumination gradient)
STALE_NOISE = 0.004  # `Conditions.stale`: std of the reference's extra noise (0-1 scale, ~1 grey)


@dataclasses.dataclass(frozen=True)
class Conditions:
    """What a real recording may have that a taxim scene lacks (all off by default).

    `jpeg`: frame and reference saved as JPEG of this quality (0: lossless), as a webcam or a
    video file stores them; `gradient`: x the drift's illumination gradient (`DRIFT_GRADIENT`);
    `vignette`: the frame's gain falls by this share towards the field's corners (radially,
    quadratic in the distance from the centre) against the reference, a change of the LED's
    light the drift fit's plane does not model; `stale`: the reference recorded some seconds
    earlier, i.e. with its own fixed-pattern and 1/f noise (std `stale` x `STALE_NOISE` each)
    on top of what it shares with the frames; `contrast`: x taxim's shading of the gel (the
    frame's change from the no-contact render, before markers, drift and noise), a sensor with
    brighter LEDs, a more reflective gel or more camera gain than taxim's calibration: the same
    deformation, the same camera noise, a stronger signal (the issue's real GelSight frames
    shade a calibration ball's contact by 24-33 grey levels, taxim a shallow one by 2-4)."""

    jpeg: int = 0
    gradient: float = 1.0
    vignette: float = 0.0
    stale: float = 0.0
    contrast: float = 1.0


@dataclasses.dataclass(frozen=True)
class Press:
    """One indenter press: kind, size (sphere/cylinder radius or punch radius, mm), centre
    (mm from the field centre), cylinder axis angle (deg) and target true contact fraction."""

    kind: str
    size_mm: float
    center_mm: tuple[float, float]
    angle: float
    fraction: float


def elevation(p: Press, hw: tuple[int, int], px_mm: float) -> np.ndarray:
    """Indenter surface `[H, W]` mm (0 at its tip, negative away from it, far off it)."""
    x, y = grid_mm(hw, px_mm)
    x, y = x - p.center_mm[0], y - p.center_mm[1]
    if p.kind == "sphere":
        rr = x * x + y * y
        inside = rr < p.size_mm**2
        z = np.sqrt(np.maximum(p.size_mm**2 - rr, 0.0)) - p.size_mm
    elif p.kind == "cylinder":
        u, _ = _rotate(x, y, p.angle)
        inside = np.abs(u) < p.size_mm
        z = np.sqrt(np.maximum(p.size_mm**2 - u * u, 0.0)) - p.size_mm
    elif p.kind == "flat":
        e = np.sqrt(x * x + y * y) - (p.size_mm - _FILLET_MM)
        inside = e < _FILLET_MM
        z = np.where(e <= 0, 0.0, np.sqrt(np.maximum(_FILLET_MM**2 - e * e, 0.0)) - _FILLET_MM)
    else:
        raise ValueError(f"indenter kind '{p.kind}' is not one of {KINDS}")
    return np.where(inside, z, -_FAR_MM).astype(np.float32)


def press_depth(
    gap: np.ndarray, px_mm: float, fraction: float, min_depth: float = MIN_DEPTH_MM
) -> float:
    """Depth (mm past first touch, `min_depth` to `MAX_DEPTH_MM`) whose true contact covers
    `fraction` of the field, or the nearest it gets (a flat punch's face touches all at once;
    a press shallower than `min_depth` goes that deep and covers more)."""
    lo, hi = min_depth, MAX_DEPTH_MM
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        frac = synth.true_contact(np.maximum(mid - gap, 0.0), px_mm).mean()
        lo, hi = (mid, hi) if frac < fraction else (lo, mid)
    return 0.5 * (lo + hi)


def random_presses(
    rng: np.random.Generator,
    n: int,
    field_mm: tuple[float, float],
    kinds=KINDS,
    fractions=(0.01, 0.3),
) -> list[Press]:
    """`n` presses: spheres 2-8 mm radius, cylinders 2-8 mm, punches 1-3 mm; the centre
    within the middle half of the field; target fractions log-uniform in `fractions`."""
    out = []
    for i in range(n):
        kind = kinds[i % len(kinds)]
        size = rng.uniform(1.0, 3.0) if kind == "flat" else rng.uniform(2.0, 8.0)
        c = (rng.uniform(-0.25, 0.25) * field_mm[1], rng.uniform(-0.25, 0.25) * field_mm[0])
        frac = float(np.exp(rng.uniform(*np.log(fractions))))
        out.append(Press(kind, float(size), c, float(rng.uniform(0, 180)), frac))
    return out


def _drift(
    img: np.ndarray, rng: np.random.Generator, cond: Conditions = Conditions()
) -> np.ndarray:
    """`img [H, W, 3]` under another gain, offset and a slow linear illumination gradient
    (`cond.gradient` x `DRIFT_GRADIENT`), and `cond.vignette` (a radial fall-off)."""
    h, w = img.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    gx, gy = cond.gradient * DRIFT_GRADIENT * rng.standard_normal(2)
    gain = 1.0 + DRIFT_GAIN * rng.standard_normal() + gx * (xs / w - 0.5) + gy * (ys / h - 0.5)
    if cond.vignette > 0:
        gain = gain - cond.vignette * 2.0 * ((xs / w - 0.5) ** 2 + (ys / h - 0.5) ** 2)
    offset = DRIFT_OFFSET * rng.standard_normal(3).astype(np.float32)
    return img * gain[..., None] + offset


def _jpeg(img: np.ndarray, quality: int) -> np.ndarray:
    """uint8 `[H, W, 3]` RGB through a JPEG encode and decode at `quality`."""
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()


def render_presses(
    r: synth.Renderer,
    presses: list[Press],
    rng: np.random.Generator,
    drift: bool = True,
    cond: Conditions = Conditions(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames `[N, H, W, 3]` uint8, their shared reference `[H, W, 3]` uint8 and true contact
    `[N, H, W]` bool; markers and noise as `r.cfg` says, plus `drift` between reference and
    frames and the recording `cond`itions. A press with fraction 0 stays clear of the gel (a
    no-contact frame)."""
    gaps, depths = [], []
    for p in presses:
        gap = -elevation(p, r.hw, r.px_mm) - r.gel
        gap = gap - gap.min()
        depth = press_depth(gap, r.px_mm, p.fraction) if p.fraction > 0 else -synth._NO_CONTACT_MM
        gaps.append(gap)
        depths.append(depth)
    gaps, depths = np.array(gaps), np.array(depths, np.float32)
    rendered = r.render(gaps + r.gel[None] - depths[:, None, None])
    penetration = np.maximum(depths[:, None, None] - gaps, 0.0)
    ref = r.reference().copy()
    rendered = synth.with_contrast(rendered, ref, cond.contrast)
    if r.cfg.markers:
        ref = (
            ref
            * (1.0 - synth.MARKER_DARKNESS * synth._marker_darkness(r.hw, r.px_mm, None))[..., None]
        )
        dots = [
            synth._marker_darkness(r.hw, r.px_mm, synth.marker_shift(pen, r.px_mm))
            for pen in penetration
        ]
        rendered = rendered * (1.0 - synth.MARKER_DARKNESS * np.array(dots))[..., None]
    if drift:
        rendered = np.stack([_drift(f, rng, cond) for f in rendered])
    if r.cfg.noise:
        rendered, ref = synth.add_sensor_noise(rendered, ref, rng)
    if cond.stale > 0:  # the reference's own fixed pattern and 1/f noise
        extra = rng.standard_normal(ref.shape).astype(np.float32)
        extra += synth.pink_noise(rng, (1, *ref.shape))[0]
        ref = np.clip(ref + cond.stale * STALE_NOISE * extra, 0.0, 1.0)
    truth = synth.true_contact(penetration, r.px_mm)
    frames, ref = synth._to_uint8(rendered), synth._to_uint8(ref)
    if cond.jpeg > 0:
        frames = np.stack([_jpeg(f, cond.jpeg) for f in frames])
        ref = _jpeg(ref, cond.jpeg)
    return frames, ref, truth


def circle_of(mask: np.ndarray) -> tuple[float, float, float]:
    """The circle `(x, y, r)` px of the same centroid and area as `mask` (an annotated disk)."""
    ys, xs = np.nonzero(mask)
    return float(xs.mean()), float(ys.mean()), float(np.sqrt(mask.sum() / np.pi))


def write_calibration_folder(
    out: str | Path, r: synth.Renderer, n: int = 6, seed: int = 0, masks: bool = False
) -> Path:
    """A simulated calibration folder: `reference.png`, `press_<i>.png` of a sphere at random
    places and depths, and `circles.csv` (file, x, y, r px), or with `masks` `press_<i>_mask.png`.
    """
    rng = np.random.default_rng(seed)
    px_mm = r.px_mm
    field = (r.hw[0] * px_mm, r.hw[1] * px_mm)
    presses = [
        dataclasses.replace(p, size_mm=float(rng.uniform(2.0, 6.0)))
        for p in random_presses(rng, n, field, kinds=("sphere",), fractions=(0.01, 0.06))
    ]
    frames, ref, truth = render_presses(r, presses, rng)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out / "reference.png"), cv2.cvtColor(ref, cv2.COLOR_RGB2BGR))
    rows = []
    for i, (f, t) in enumerate(zip(frames, truth, strict=True)):
        name = f"press_{i}.png"
        cv2.imwrite(str(out / name), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        if masks:
            cv2.imwrite(str(out / f"press_{i}_mask.png"), t.astype(np.uint8) * 255)
        else:
            rows.append((name, *(round(v, 1) for v in circle_of(t))))
    if not masks:
        with open(out / "circles.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["file", "x", "y", "r"])
            w.writerows(rows)
    return out


def scene(
    calibration: str,
    hw: tuple[int, int],
    per_kind: int,
    seed: int,
    no_contact: int = 2,
    kinds: tuple[str, ...] = KINDS,
    fractions: tuple[float, float] = (0.02, 0.3),
    cond: Conditions = Conditions(),
) -> tuple[list[Press], np.ndarray, np.ndarray, np.ndarray]:
    """A test scene: `per_kind` presses of each of `kinds` (true contact log-uniform in
    `fractions` of the field) and `no_contact` frames, with markers, noise and drift, recorded
    under `cond`: (presses, frames, reference, truth)."""
    from tacmae_jax.config import SynthConfig

    for k in kinds:
        if k not in KINDS:
            raise ValueError(f"indenter kind '{k}' is not one of {KINDS}")
    n = per_kind * len(kinds) + no_contact
    cfg = SynthConfig(calibration=calibration, render_hw=tuple(hw), render_batch=n)
    r = synth.Renderer(cfg)  # one taxim batch of the whole scene
    rng = np.random.default_rng([seed, hw[0]])
    field = (hw[0] * r.px_mm, hw[1] * r.px_mm)
    presses = random_presses(rng, per_kind * len(kinds), field, kinds, tuple(fractions))
    presses += [Press("sphere", 4.0, (0.0, 0.0), 0.0, 0.0)] * no_contact
    frames, ref, truth = render_presses(r, presses, rng, cond=cond)
    return presses, frames, ref, truth


def measure(presses, frames, reference, truth, cfg=None, min_true: float = 0.02) -> dict:
    """Per kind: mean IoU of `contact.contact_mask` (each frame on its own noise floor) over
    presses with true contact >= `min_true` (a scene of smaller contacts passes less), and the
    largest fraction detected on a no-contact frame (`press_scores` holds the values)."""
    ious, false = press_scores(presses, frames, reference, truth, cfg, min_true)
    out = {k: float(np.mean(v)) for k, v in ious.items()}
    out["all"] = float(np.mean([x for v in ious.values() for x in v]))
    out["no_contact_max"] = max([0.0, *false])
    return out


def press_scores(
    presses, frames, reference, truth, cfg=None, min_true: float = 0.02
) -> tuple[dict[str, list[float]], list[float]]:
    """`measure`'s values, one per press: the IoU of each press with true contact >=
    `min_true`, by kind in scene order, and the fraction detected on each no-contact frame."""
    from tacmae_jax.data import contact

    ious: dict[str, list[float]] = {}
    false: list[float] = []
    for p, f, t in zip(presses, frames, truth, strict=True):
        m = contact.contact_mask(f, reference, cfg)
        if p.fraction == 0:
            false.append(float(m.mean()))
        elif t.mean() >= min_true:
            ious.setdefault(p.kind, []).append(contact.mask_iou(m, t))
    return ious, false
