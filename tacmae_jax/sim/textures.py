"""Procedural fabric height maps and their placements (flat, fold, random) on a hard plane.

All maps are *elevations* in mm on a pixel grid `[H, W]` (larger = closer to the sensor);
`synth.py` turns them into taxim height maps. Every function takes a `np.random.Generator`
so that one event is a pure function of its seed.

A fabric class is a weave family (plain, twill, satin, rib, knit, mesh, terry, denim, ...)
with its own thread pitch, orientation, thickness, relief and irregularity; samples of a class
jitter these by a few percent / degrees, so classes are learnable but not trivial.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

PLACEMENTS = ("flat", "fold", "random")
REACHES = ("full", "edge", "tilt")


@dataclasses.dataclass(frozen=True)
class FabricClass:
    """One texture class: a weave family and its parameters (lengths in mm, angle in degrees)."""

    name: str
    family: str
    pitch: float  # thread spacing across the threads
    aspect: float  # spacing along the threads / pitch
    angle: float  # orientation of the threads
    thickness: float  # thread relief
    depth: float  # interlacing relief (over/under)
    width: float  # thread width / pitch
    irregular: float  # coordinate warp, share of the pitch


# family, pitch, aspect, angle, thickness, depth, width, irregular
_FAMILIES = (
    ("plain", 0.9, 1.0, 0.0, 0.10, 0.05, 0.85, 0.06),
    ("twill", 0.9, 1.0, 0.0, 0.10, 0.06, 0.85, 0.05),
    ("satin", 0.7, 1.0, 0.0, 0.08, 0.04, 0.90, 0.04),
    ("rib", 2.0, 1.0, 0.0, 0.22, 0.00, 0.75, 0.04),
    ("knit", 1.1, 0.8, 0.0, 0.14, 0.05, 0.70, 0.08),
    ("mesh", 1.5, 1.0, 0.0, 0.16, 0.00, 0.35, 0.06),
    ("terry", 0.8, 1.0, 0.0, 0.18, 0.00, 0.00, 0.00),
    ("denim", 1.0, 1.0, 0.0, 0.12, 0.07, 0.85, 0.10),
    ("basket", 1.4, 1.0, 0.0, 0.11, 0.06, 0.80, 0.05),
    ("waffle", 2.2, 1.0, 0.0, 0.20, 0.00, 0.30, 0.04),
)
# variant b of a family: coarser and turned, so that it is a different class of the same weave
_VARIANTS = ((1.0, 0.0, 1.0), (1.6, 35.0, 1.3), (0.75, 70.0, 0.8), (1.3, 110.0, 1.15))


def fabric_classes(num_classes: int) -> list[FabricClass]:
    """The first `num_classes` classes: families in order, then their coarser/turned variants."""
    out = []
    for c in range(num_classes):
        fam, pitch, aspect, angle, thick, depth, width, irr = _FAMILIES[c % len(_FAMILIES)]
        v = c // len(_FAMILIES)
        scale, turn, relief = _VARIANTS[v % len(_VARIANTS)]
        scale *= 1.0 + 0.12 * (v // len(_VARIANTS))
        out.append(
            FabricClass(
                name=f"{fam}_{chr(ord('a') + v)}" if v < 26 else f"{fam}_{v}",
                family=fam,
                pitch=pitch * scale,
                aspect=aspect,
                angle=angle + turn,
                thickness=thick * relief,
                depth=depth * relief,
                width=width,
                irregular=irr,
            )
        )
    return out


def jitter_class(fc: FabricClass, rng: np.random.Generator, amount: float = 1.0) -> FabricClass:
    """A per-sample copy: pitch +-8%, angle +-12 deg, relief +-15% (times `amount`)."""
    u = lambda s: 1.0 + amount * s * rng.uniform(-1.0, 1.0)
    return dataclasses.replace(
        fc,
        pitch=fc.pitch * u(0.08),
        angle=fc.angle + amount * rng.uniform(-12.0, 12.0),
        thickness=fc.thickness * u(0.15),
        depth=fc.depth * u(0.15),
        irregular=fc.irregular * u(0.3),
    )


# --- helpers ------------------------------------------------------------------------------


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Gaussian-filtered white noise with unit std, `[H, W]` float32."""
    pad = int(3 * sigma_px) + 1
    white = rng.standard_normal((shape[0] + 2 * pad, shape[1] + 2 * pad)).astype(np.float32)
    out = cv2.GaussianBlur(white, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)
    out = out[pad : pad + shape[0], pad : pad + shape[1]]
    return (out - out.mean()) / (out.std() + 1e-8)


def grid_mm(shape: tuple[int, int], px_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates `(x, y)` in mm, each `[H, W]`, origin at the field centre."""
    h, w = shape
    x = (np.arange(w, dtype=np.float32) - (w - 1) / 2) * px_mm
    y = (np.arange(h, dtype=np.float32) - (h - 1) / 2) * px_mm
    return np.meshgrid(x, y)


def _rotate(x: np.ndarray, y: np.ndarray, deg: float) -> tuple[np.ndarray, np.ndarray]:
    t = math.radians(deg)
    return x * math.cos(t) + y * math.sin(t), -x * math.sin(t) + y * math.cos(t)


def _profile(a: np.ndarray, width: float) -> np.ndarray:
    """Rounded thread cross-section in [0, 1] at local offset `a` in [-0.5, 0.5) of a cell."""
    r = np.clip(1.0 - (2.0 * a / max(width, 1e-3)) ** 2, 0.0, 1.0)
    return np.sqrt(r)


def _cells(u: np.ndarray, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell index and local offset in [-0.5, 0.5) of coordinate `u` for a given pitch."""
    s = u / pitch
    i = np.floor(s)
    return i.astype(np.int64), (s - i - 0.5).astype(np.float32)


def _lift(pattern: np.ndarray, i: np.ndarray, v: np.ndarray, pitch: float) -> np.ndarray:
    """Over/under state of thread column `i` along `v`, smoothly interpolated, in [0, 1]."""
    s = v / pitch - 0.5
    j0 = np.floor(s).astype(np.int64)
    t = s - j0
    w = 0.5 - 0.5 * np.cos(np.pi * t)
    rows, cols = pattern.shape
    p0 = pattern[j0 % rows, i % cols]
    p1 = pattern[(j0 + 1) % rows, i % cols]
    return (p0 * (1 - w) + p1 * w).astype(np.float32)


# --- weave families -----------------------------------------------------------------------


def _pattern(family: str) -> np.ndarray:
    """Interlacing matrix `[rows, cols]`: 1 where the warp (column) thread lies on top."""
    i, j = np.meshgrid(np.arange(12), np.arange(12))
    if family == "plain":
        p = (i + j) % 2 == 0
    elif family == "twill":
        p = (i + j) % 3 < 2  # 2/1 twill
    elif family == "denim":
        p = (i - j) % 4 < 3  # 3/1 twill, the other diagonal
    elif family == "satin":
        p = (2 * i + j) % 5 != 0  # 5-harness satin: long warp floats
    elif family == "basket":
        p = (i // 2 + j // 2) % 2 == 0
    else:
        raise ValueError(family)
    return p.astype(np.float32)


def _woven(fc: FabricClass, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    pattern = _pattern(fc.family)
    pu, pv = fc.pitch, fc.pitch * fc.aspect
    i, a = _cells(u, pu)
    j, b = _cells(v, pv)
    warp_lift = _lift(pattern, i, v, pv)
    weft_lift = 1.0 - _lift(pattern.T, j, u, pu)
    warp = fc.thickness * _profile(a, fc.width) + fc.depth * warp_lift
    weft = fc.thickness * _profile(b, fc.width) + fc.depth * weft_lift
    return np.maximum(warp, weft)


def _rib(fc: FabricClass, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    _, a = _cells(u, fc.pitch)
    _, b = _cells(v, fc.pitch * 0.3)
    return fc.thickness * _profile(a, fc.width) * (0.9 + 0.1 * _profile(b, 0.9))


def _knit(fc: FabricClass, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Stockinette: columns of V-shaped loops (two slanted legs per column and row)."""
    pv = fc.pitch * fc.aspect
    _, b = _cells(v, pv)
    slant = 0.35 * b
    _, a1 = _cells(u + slant * fc.pitch, fc.pitch)
    _, a2 = _cells(u - slant * fc.pitch + 0.5 * fc.pitch, fc.pitch)
    legs = np.maximum(_profile(a1, fc.width * 0.6), _profile(a2, fc.width * 0.6))
    return fc.thickness * legs + fc.depth * _profile(b, 0.95)


def _mesh(fc: FabricClass, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Square grid of round holes between threads."""
    _, a = _cells(u, fc.pitch)
    _, b = _cells(v, fc.pitch)
    r = np.sqrt(a * a + b * b)
    hole = np.clip((r - fc.width) / 0.12, 0.0, 1.0)
    return fc.thickness * (hole**0.5)


def _waffle(fc: FabricClass, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Raised square ridges around sunken cells."""
    _, a = _cells(u, fc.pitch)
    _, b = _cells(v, fc.pitch)
    edge = np.maximum(np.abs(a), np.abs(b))
    return fc.thickness * np.clip((edge - 0.5 + fc.width) / fc.width, 0.0, 1.0) ** 2


def _terry(fc: FabricClass, shape, px_mm: float, rng: np.random.Generator) -> np.ndarray:
    """Dense random loops: blobs of about one pitch, placed at random."""
    area = shape[0] * shape[1] * px_mm**2
    n = int(2.2 * area / fc.pitch**2)
    img = np.zeros(shape, np.float32)
    ys = rng.integers(0, shape[0], n)
    xs = rng.integers(0, shape[1], n)
    np.add.at(img, (ys, xs), rng.uniform(0.6, 1.0, n).astype(np.float32))
    sigma = 0.3 * fc.pitch / px_mm
    img = cv2.GaussianBlur(img, (0, 0), max(sigma, 0.6), borderType=cv2.BORDER_REFLECT)
    img = img / (np.percentile(img, 99.5) + 1e-8)
    return fc.thickness * np.clip(img, 0.0, 1.0) ** 0.7


def texture(
    fc: FabricClass, shape: tuple[int, int], px_mm: float, rng: np.random.Generator
) -> np.ndarray:
    """Fabric surface relief `[H, W]` float32 in mm (0 = valleys), for one jittered sample."""
    x, y = grid_mm(shape, px_mm)
    x = x + rng.uniform(-5, 5)  # random phase of the weave under the sensor
    y = y + rng.uniform(-5, 5)
    if fc.irregular > 0:  # warped coordinates: uneven threads
        sig = 1.5 * fc.pitch / px_mm
        x = x + fc.irregular * fc.pitch * smooth_noise(rng, shape, sig)
        y = y + fc.irregular * fc.pitch * smooth_noise(rng, shape, sig)
    u, v = _rotate(x, y, fc.angle)
    if fc.family in ("plain", "twill", "denim", "satin", "basket"):
        z = _woven(fc, u, v)
    elif fc.family == "rib":
        z = _rib(fc, u, v)
    elif fc.family == "knit":
        z = _knit(fc, u, v)
    elif fc.family == "mesh":
        z = _mesh(fc, u, v)
    elif fc.family == "waffle":
        z = _waffle(fc, u, v)
    elif fc.family == "terry":
        z = _terry(fc, shape, px_mm, rng)
    else:
        raise ValueError(f"unknown fabric family {fc.family}")
    slub = 1.0 + 0.15 * smooth_noise(rng, shape, 2.0 * fc.pitch / px_mm)  # thickness varies
    return (z * slub).astype(np.float32)


# --- placements and reach -----------------------------------------------------------------


def _line_distance(x, y, angle_deg: float, offset: float) -> np.ndarray:
    """Signed distance (mm) to a line through `offset` along its normal at `angle_deg`."""
    t = math.radians(angle_deg)
    return x * math.cos(t) + y * math.sin(t) - offset


def placement(
    kind: str, shape: tuple[int, int], px_mm: float, rng: np.random.Generator
) -> np.ndarray:
    """Macro shape of the fabric `[H, W]` mm: flat, one fold (a ridge) or random wrinkles."""
    x, y = grid_mm(shape, px_mm)
    if kind == "flat":
        t = math.radians(rng.uniform(0, 360))
        slope = rng.uniform(0.0, 0.01)  # almost level
        return (slope * (x * math.cos(t) + y * math.sin(t))).astype(np.float32)
    if kind == "fold":
        half = 0.5 * min(shape) * px_mm
        d = _line_distance(x, y, rng.uniform(0, 180), rng.uniform(-0.4, 0.4) * half)
        width = rng.uniform(1.2, 3.0)
        height = rng.uniform(0.5, 1.2)
        ridge = height / np.cosh(d / width) ** 2
        layer = rng.uniform(0.1, 0.25) * (d > 0)  # the folded-over side has two layers
        return (ridge + cv2.GaussianBlur(layer.astype(np.float32), (0, 0), 2.0)).astype(np.float32)
    if kind == "random":
        sig = rng.uniform(2.0, 4.0) / px_mm
        n1 = smooth_noise(rng, shape, sig)
        n2 = smooth_noise(rng, shape, 0.6 * sig)
        wrinkles = (1.0 - np.abs(n2)) ** 2  # sharp-topped ridges where n2 crosses zero
        return (rng.uniform(0.25, 0.6) * n1 + rng.uniform(0.3, 0.7) * wrinkles).astype(np.float32)
    raise ValueError(f"unknown placement {kind}")


def reach_limit(
    kind: str,
    shape: tuple[int, int],
    px_mm: float,
    rng: np.random.Generator,
    max_depth: float,
) -> np.ndarray:
    """Elevation change `[H, W]` mm that keeps part of the field out of reach.

    `edge`: the fabric lies on an object whose edge crosses the field; beyond it the
    surface drops by a few mm. `tilt`: the surface is tilted so steeply that the deepest press
    only covers a band. `full`: zeros.
    """
    x, y = grid_mm(shape, px_mm)
    if kind == "full":
        return np.zeros(shape, np.float32)
    angle = rng.uniform(0, 360)
    d = _line_distance(x, y, angle, 0.0)
    lo, hi = float(d.min()), float(d.max())
    share = rng.uniform(0.15, 0.4)  # reachable share of the field's extent along d
    if kind == "edge":
        edge = hi - share * (hi - lo)
        drop = np.clip((edge - d) / 0.6, 0.0, 1.0)  # rounded object edge, 0.6 mm
        return (-3.0 * drop**2).astype(np.float32)
    if kind == "tilt":
        slope = max_depth / max(share * (hi - lo), 1e-3)
        return (slope * (d - hi)).astype(np.float32)
    raise ValueError(f"unknown reach {kind}")
