"""Simulated objects for the transfer study (the paper's six YCB objects), rendered with taxim.

Each object is a procedural surface in the spirit of its YCB namesake, in mm of elevation on
the render grid (larger = closer to the sensor):

- abrasive_sponge: a coarse random grit of pits and peaks (the scouring side);
- tomato_soup_can: a cylinder (radius 33 mm) with rounded circumferential beads, 3 mm pitch;
- tuna_fish_can: a wider cylinder (42 mm) with fine shallow ribs, 1.4 mm pitch;
- baseball: a sphere (37 mm) of grained leather crossed by the seam and its two rows of
  slanted stitches (the seam moves with the touch, so some touches miss it);
- spatula: flat smooth plastic with long slots (holes) every 5 mm;
- metal_plate: a nearly flat smooth plate with faint brushing: the hardest, as in the paper.

Two data sets in the on-disk format of `tacmae_jax.data`, so they load with `load_dataset`:

- fine-tuning (`ensure_objects(...).finetune`): full presses of every object, pressed deeper
  frame by frame as the fabric presses are, with the paper's selection (adequate contact >
  50%, partial 10-40%) and 7:2:1 splits by event;
- attempts (`.attempts`): per object `transfer.attempts` touches where an obstruction leaves
  only a small patch reachable (an ellipse covering `attempt_fraction +- attempt_spread` of
  the field), its centre moved by up to `shift_mm` between attempts; one frame each (the
  press frame whose true contact is nearest the attempt's target), all in the test split.

Every event is a pure function of `(transfer.seed, kind, object, event index)`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tacmae_jax import config as config_lib
from tacmae_jax.config import Config, TransferConfig
from tacmae_jax.data.contact import event_contact
from tacmae_jax.data.dataset import read_info
from tacmae_jax.data.writer import DatasetWriter, contact_settings, field_window
from tacmae_jax.errors import TacMAEError
from tacmae_jax.sim import synth
from tacmae_jax.sim.textures import _rotate, grid_mm, smooth_noise

FINETUNE_DIR = "finetune"
ATTEMPTS_DIR = "attempts"
_OBSTRUCTION_DROP_MM = 4.0  # the surface beyond the reachable patch is this much farther away
# Metal plate relief (mm): brushing pitch and depth, scratch depth; the faintest that the
# contact detector still sees over the whole field of a full press.
PLATE_PITCH, PLATE_AMP, PLATE_SCRATCH = 0.8, 0.015, 0.04


# --- surfaces -----------------------------------------------------------------------------


def _cylinder(u: np.ndarray, radius: float) -> np.ndarray:
    return -(u * u) / (2.0 * radius)


def _sponge(x, y, px_mm, rng) -> np.ndarray:
    shape = x.shape
    coarse = smooth_noise(rng, shape, 0.28 / px_mm)
    fine = smooth_noise(rng, shape, 0.1 / px_mm)
    peaks = np.maximum(coarse, 0.0) ** 0.7
    pits = np.minimum(coarse + 0.8, 0.0)
    return 0.16 * peaks + 0.1 * pits + 0.03 * fine


def _ribbed_can(x, y, px_mm, rng, radius, pitch, height, sharp) -> np.ndarray:
    u, v = _rotate(x, y, rng.uniform(-12.0, 12.0))  # u across the can, v along its axis
    phase = rng.uniform(0.0, pitch)
    p = pitch * rng.uniform(0.96, 1.04)
    ribs = (0.5 + 0.5 * np.cos(2.0 * math.pi * (v + phase) / p)) ** sharp
    paint = 0.004 * smooth_noise(rng, x.shape, 0.3 / px_mm)
    return _cylinder(u, radius * rng.uniform(0.95, 1.05)) + height * ribs + paint


def _baseball(x, y, px_mm, rng) -> np.ndarray:
    r = 37.0 * rng.uniform(0.97, 1.03)
    z = -(x * x + y * y) / (2.0 * r)
    z = z + 0.012 * smooth_noise(rng, x.shape, 0.12 / px_mm)  # leather grain
    u, v = _rotate(x, y, rng.uniform(0.0, 180.0))
    wave, amp = rng.uniform(18.0, 26.0), rng.uniform(1.0, 3.0)
    d = v - (rng.uniform(-4.0, 4.0) + amp * np.sin(2.0 * math.pi * u / wave))  # to the seam
    z = z - 0.08 * np.exp(-((d / 0.35) ** 2))  # the seam's groove
    pitch = 1.5
    for side in (-1.0, 1.0):  # two rows of stitches, slanted into a V
        along = (0.5 + 0.5 * np.cos(2.0 * math.pi * (u + side * 0.6 * d) / pitch)) ** 4
        z = z + 0.22 * np.exp(-(((d - side * 0.9) / 0.38) ** 2)) * along
    return z


def _spatula(x, y, px_mm, rng) -> np.ndarray:
    u, _ = _rotate(x, y, rng.uniform(-20.0, 20.0))
    spacing, width = 5.0 * rng.uniform(0.97, 1.03), 1.8
    off = np.abs(((u + rng.uniform(0, spacing)) % spacing) - spacing / 2)  # to a slot centre
    slot = np.clip((width / 2 + 0.25 - off) / 0.5, 0.0, 1.0)  # rounded slot edges
    plastic = 0.004 * smooth_noise(rng, x.shape, 0.5 / px_mm)
    return plastic - 1.2 * slot


def _metal_plate(x, y, px_mm, rng) -> np.ndarray:
    u, v = _rotate(x, y, rng.uniform(0.0, 180.0))
    grain = smooth_noise(rng, x.shape, 0.05 / px_mm)
    brushed = np.sin(2.0 * math.pi * v / PLATE_PITCH + rng.uniform(0, 2 * math.pi))
    scratches = np.zeros_like(x)
    for _ in range(int(rng.integers(2, 6))):  # a few long, thin scratches
        su, sv = _rotate(x - rng.uniform(-6, 6), y - rng.uniform(-6, 6), rng.uniform(0, 180))
        scratches = scratches - np.exp(-((sv / 0.15) ** 2))
    dish = (u * u + v * v) / (2.0 * 400.0)  # a very shallow dish
    return dish + 0.004 * grain + PLATE_AMP * brushed + PLATE_SCRATCH * scratches


def object_surface(name: str, hw: tuple[int, int], px_mm: float, rng) -> np.ndarray:
    """Elevation `[H, W]` mm of one touch of object `name` (random pose and phase)."""
    x, y = grid_mm(hw, px_mm)
    x = x + rng.uniform(-3.0, 3.0)
    y = y + rng.uniform(-3.0, 3.0)
    if name == "abrasive_sponge":
        z = _sponge(x, y, px_mm, rng)
    elif name == "tomato_soup_can":
        z = _ribbed_can(x, y, px_mm, rng, radius=33.0, pitch=3.0, height=0.16, sharp=2.0)
    elif name == "tuna_fish_can":
        z = _ribbed_can(x, y, px_mm, rng, radius=42.0, pitch=1.4, height=0.07, sharp=1.0)
    elif name == "baseball":
        z = _baseball(x, y, px_mm, rng)
    elif name == "spatula":
        z = _spatula(x, y, px_mm, rng)
    elif name == "metal_plate":
        z = _metal_plate(x, y, px_mm, rng)
    else:
        raise TacMAEError(f"unknown object '{name}' (one of {config_lib.OBJECTS})")
    return np.asarray(z, np.float32)


def reachable_patch(
    hw: tuple[int, int],
    window: tuple[slice, slice],
    px_mm: float,
    fraction: float,
    centre_mm: tuple[float, float],
    rng: np.random.Generator,
) -> np.ndarray:
    """Elevation change `[H, W]` mm of an obstruction: 0 on an ellipse covering `fraction`
    of the field window, dropping by `_OBSTRUCTION_DROP_MM` over 0.5 mm outside it."""
    x, y = grid_mm(hw, px_mm)
    field = (window[0].stop - window[0].start) * (window[1].stop - window[1].start)
    area = fraction * field * px_mm * px_mm  # mm^2
    aspect = rng.uniform(1.0, 2.0)
    a = math.sqrt(area * aspect / math.pi)
    b = area / (math.pi * a)
    u, v = _rotate(x - centre_mm[0], y - centre_mm[1], rng.uniform(0.0, 180.0))
    rho = np.sqrt((u / a) ** 2 + (v / b) ** 2)  # 1 on the ellipse
    outside = np.clip((rho - 1.0) * min(a, b) / 0.5, 0.0, 1.0)
    return (-_OBSTRUCTION_DROP_MM * outside).astype(np.float32)


# --- events -------------------------------------------------------------------------------


def _spec(event_id: int, label: int, reach: str) -> synth.EventSpec:
    return synth.EventSpec(event_id, label, "object", reach)


def _pending(
    elevation: np.ndarray, spec, r: synth.Renderer, region: np.ndarray, frames: int, rng
) -> synth._Pending:
    gap = -elevation - r.gel
    gap = gap - gap[region].min()
    depths = synth.press_depths(gap[region], frames, r.cfg.max_depth_mm, rng)
    return synth._Pending(spec, rng, gap.astype(np.float32), depths)


def _render(pending: list, r: synth.Renderer, names: list[str]) -> list[synth.SimEvent]:
    f = len(pending[0].depths)
    heights = np.concatenate(
        [p.gap[None] + r.gel[None] - p.depths[:, None, None] for p in pending]
    ).astype(np.float32)
    rendered = r.render(heights)
    return [
        synth._finish_event(p, rendered[i * f : (i + 1) * f], r, names)
        for i, p in enumerate(pending)
    ]


def _window_mask(hw, window) -> np.ndarray:
    m = np.zeros(hw, bool)
    m[window] = True
    return m


def finetune_events(cfg: Config, r: synth.Renderer, window):
    """Full presses of every object, `events_per_object` each, in chunks of rendered events."""
    t = cfg.transfer
    names = list(t.objects)
    region = _window_mask(r.hw, window)
    jobs = [(o, i) for o in range(len(names)) for i in range(t.events_per_object)]
    for start in range(0, len(jobs), 8):
        pending = []
        for o, i in jobs[start : start + 8]:
            rng = np.random.default_rng([t.seed, 0, o, i])
            z = object_surface(names[o], r.hw, r.px_mm, rng)
            spec = _spec(o * t.events_per_object + i, o, "full")
            pending.append(_pending(z, spec, r, region, t.frames_per_event, rng))
        yield from _render(pending, r, names)


def attempt_events(cfg: Config, r: synth.Renderer, window):
    """`attempts` partial touches per object; yields (event, target fraction)."""
    t = cfg.transfer
    names = list(t.objects)
    (ys, xs), px = window, r.px_mm
    half_w = (xs.stop - xs.start) * px / 2
    half_h = (ys.stop - ys.start) * px / 2
    cx0 = ((xs.start + xs.stop) / 2 - r.hw[1] / 2) * px
    cy0 = ((ys.start + ys.stop) / 2 - r.hw[0] / 2) * px
    jobs = [(o, i) for o in range(len(names)) for i in range(t.attempts)]
    for start in range(0, len(jobs), 8):
        pending, targets = [], []
        for o, i in jobs[start : start + 8]:
            base = np.random.default_rng([t.seed, 1, o])  # where the gap between obstacles is
            bx = cx0 + base.uniform(-0.4, 0.4) * half_w
            by = cy0 + base.uniform(-0.4, 0.4) * half_h
            rng = np.random.default_rng([t.seed, 2, o, i])
            target = rng.uniform(
                t.attempt_fraction - t.attempt_spread, t.attempt_fraction + t.attempt_spread
            )
            rad, ang = t.shift_mm * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
            cx = float(np.clip(bx + rad * math.cos(ang), cx0 - 0.6 * half_w, cx0 + 0.6 * half_w))
            cy = float(np.clip(by + rad * math.sin(ang), cy0 - 0.6 * half_h, cy0 + 0.6 * half_h))
            z = object_surface(names[o], r.hw, r.px_mm, rng)
            patch = reachable_patch(r.hw, window, px, target, (cx, cy), rng)
            z = z + patch
            spec = _spec(o * t.attempts + i, o, "attempt")
            region = (patch == 0) & _window_mask(r.hw, window)
            if not region.any():
                region = _window_mask(r.hw, window)
            pending.append(_pending(z, spec, r, region, t.frames_per_event, rng))
            targets.append(target)
        for ev, target in zip(_render(pending, r, names), targets, strict=True):
            yield ev, target


# --- data sets ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ObjectData:
    finetune: Path
    attempts: Path


def object_settings(cfg: Config) -> dict:
    """What the two object data sets depend on (reused only while these are unchanged)."""
    t: TransferConfig = cfg.transfer
    keys = (
        "objects",
        "events_per_object",
        "frames_per_event",
        "attempts",
        "attempt_fraction",
        "attempt_spread",
        "shift_mm",
        "seed",
    )
    sim = dataclasses.asdict(cfg.data.synth)
    sim.pop("num_classes"), sim.pop("events_per_class"), sim.pop("frames_per_event")
    out = {k: getattr(t, k) for k in keys}
    out["objects"] = list(t.objects)
    out["sensor"] = {k: list(v) if isinstance(v, tuple) else v for k, v in sim.items()}
    out["image_size"] = list(cfg.data.image_size)
    out["channels"], out["fit"] = cfg.data.channels, cfg.data.fit
    out["contact"] = contact_settings(cfg.data.contact)
    return json.loads(json.dumps(out))


def _attempts_config(cfg: Config) -> Config:
    """Every attempt keeps its one frame as partial contact, all in the test split."""
    select = {
        "adequate_min": 0.99,
        "partial_min": 0.0,
        "partial_max": 0.99,
        "partial_per_event": 1,
        "split": (0.0, 0.0, 1.0),
    }
    return config_lib.replace(cfg, data={"select": dataclasses.replace(cfg.data.select, **select)})


def _matches(path: Path, settings: dict) -> bool:
    try:
        return read_info(path).get("objects") == settings
    except TacMAEError:
        return False


def ensure_objects(cfg: Config, out_dir: str | Path, progress: bool = True) -> ObjectData:
    """Simulate (or reuse) the fine-tuning and attempt data sets under `out_dir`."""
    out = Path(out_dir)
    want = object_settings(cfg)
    paths = ObjectData(out / FINETUNE_DIR, out / ATTEMPTS_DIR)
    r = synth.Renderer(cfg.data.synth)
    window = field_window(r.hw, cfg.data.image_size, cfg.data.fit)
    names = list(cfg.transfer.objects)
    extra = {"calibration": cfg.data.synth.calibration, "px_mm": r.px_mm, "objects": want}
    t = cfg.transfer
    if not _matches(paths.finetune, want):  # every frame offered to the paper's selection
        events = ((ev, list(range(len(ev.frames)))) for ev in finetune_events(cfg, r, window))
        n = len(names) * t.events_per_object
        _write_set(paths.finetune, cfg, "objects", names, extra, events, n, window, progress)
    if not _matches(paths.attempts, want):  # the frame nearest each touch's target share
        events = (
            (ev, [int(np.argmin(np.abs(ev.true_masks[(slice(None), *window)].mean((1, 2)) - a)))])
            for ev, a in attempt_events(cfg, r, window)
        )
        n = len(names) * t.attempts
        _write_set(
            paths.attempts,
            _attempts_config(cfg),
            "attempts",
            names,
            extra,
            events,
            n,
            window,
            progress,
        )
    return paths


def _write_set(path, cfg, source, names, extra, events, total, window, progress) -> None:
    """One data set, written atomically: `events` yields (event, frame indices to offer)."""
    with DatasetWriter(
        path, cfg, source=source, class_names=names, overwrite=True, extra=extra
    ) as w:
        bar = tqdm(
            events, total=total, desc=source, unit="event", disable=not progress, leave=False
        )
        for ev, keep in bar:
            _write(w, ev, cfg, window, keep)
        w.commit()


def _write(w: DatasetWriter, ev: synth.SimEvent, cfg: Config, window, keep: list[int]) -> None:
    frames = ev.frames[(slice(None), *window)][keep]
    masks = ev.true_masks[(slice(None), *window)][keep]
    ref = ev.reference[window]
    fractions, found = event_contact(frames, ref, cfg.data.contact)
    w.add_event(
        ev.spec.name,
        ev.spec.label,
        ev.spec.reach,
        ref,
        frames,
        fractions,
        frame_indices=keep,
        true_fractions=masks.mean(axis=(1, 2)).tolist(),
        true_masks=masks,
        contact_masks=found,
    )
