"""Simulated fabric presses rendered with taxim: press sequences, markers, sensor noise, truth.

A contact event is one press: a fabric sample (class texture + placement, optionally limited
reach) is pressed deeper frame by frame. Depths are chosen from the distribution of the
gap between fabric and gel, so the true contact grows from a touch to (nearly) the whole
field; partial-reach events (object edge, tilt) stay low for the whole press. Every event is a
pure function of `np.random.default_rng([seed, event_id])` and of its chunk (`event_chunks`:
a few consecutive events whose frames are rendered together in fixed-size taxim batches),
so it does not depend on how many processes share the rendering.

Ground truth: a pixel is in contact where the fabric presses into the gel *surface* (for the
domed `gelsight` gel, height <= gel height, not <= 0, or a flat press would touch everywhere
at once) by at least `TRUE_CONTACT_MM`, with gaps between touching threads narrower than
2 x `TRUE_CLOSE_MM` bridged (the apparent contact area that `findContours` measures).
taxim's `contact_scale` is lowered to 0.05 so the gel takes the fabric's shape over that
whole area. How well detection agrees with this truth, per gel, is measured on held-out
presses by `bench/data_throughput.py --contact` (bench/RESULTS.md). Two known gaps: a flat gel
pressed flat keeps its normals, so taxim shows only the fabric's own relief there and weakly
textured contact stays below any threshold that noise allows (full-contact frames of flat
placements are slightly under-detected); beside thin contact bands taxim's deformation spreads
past the truth (low-contact frames read slightly too large).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import warnings
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from tacmae_jax import config as config_lib
from tacmae_jax.config import Config, SynthConfig
from tacmae_jax.data.writer import field_window
from tacmae_jax.sim import textures

# Marker grid of the gel (fixed per sensor): spacing, dot radius (mm), darkness.
MARKER_SPACING_MM = 1.3
MARKER_RADIUS_MM = 0.22
MARKER_DARKNESS = 0.75
MARKER_SHIFT = 0.6  # marker displacement (mm) per unit slope of the pressed gel
# The gel layer (about 2 mm of elastomer) spreads a surface load over about its thickness, so
# its surface (and the markers on it) moves with the press's mm-scale shape, not each thread.
MARKER_SMOOTH_MM = 1.5
# Sensor noise as tactile-mnist adds it (std on the 0-1 scale).
NOISE_FRAME_1F = 0.004
NOISE_FIXED = 0.009
NOISE_GAIN = 0.05
NOISE_OFFSET = 0.01
# True contact: pressed at least this deep (mm), gaps narrower than 2x the radius bridged.
TRUE_CONTACT_MM = 0.02
TRUE_CLOSE_MM = 1.0
# Far enough from the gel that nothing touches: the no-contact reference.
_NO_CONTACT_MM = 5.0


@dataclasses.dataclass(frozen=True)
class EventSpec:
    """One simulated press: which class, how the fabric lies, how much of it is reachable."""

    event_id: int
    label: int
    placement: str  # flat | fold | random
    reach: str  # full | edge | tilt

    @property
    def name(self) -> str:
        return f"e{self.event_id:05d}"


@dataclasses.dataclass
class SimEvent:
    """A rendered press at render size: frames `[F, H, W, 3]` uint8, reference `[H, W, 3]` uint8,
    true contact `[F, H, W]` bool, penetration `[F, H, W]` mm, press depths `[F]` mm."""

    spec: EventSpec
    class_name: str
    frames: np.ndarray
    reference: np.ndarray
    true_masks: np.ndarray
    penetration: np.ndarray
    depths: np.ndarray


# paper: about 10 flat, 15 fold and 15 random presses per fabric
_PLACEMENT_CYCLE = ("flat", "fold", "random", "fold", "random", "flat", "fold", "random")


def event_specs(cfg: SynthConfig) -> list[EventSpec]:
    """All events, class by class; placements 2:3:3, partial reach spread evenly (edge/tilt)."""
    n = cfg.events_per_class
    n_partial = round(cfg.partial_event_fraction * n)
    partial_at = {int(i) for i in np.floor(np.arange(n_partial) * n / max(n_partial, 1) + 0.5)}
    specs = []
    for label in range(cfg.num_classes):
        k = 0
        for i in range(n):
            reach = "full"
            if i in partial_at:
                reach = ("edge", "tilt")[k % 2]
                k += 1
            placement = _PLACEMENT_CYCLE[(i + label) % len(_PLACEMENT_CYCLE)]
            specs.append(EventSpec(len(specs), label, placement, reach))
    return specs


# --- the simulator ------------------------------------------------------------------------


def calibration_folder(name: str) -> Path:
    import taxim

    return {"gelsight": taxim.CALIB_GELSIGHT, "gelsight_mini": taxim.CALIB_GELSIGHT_MINI}[name]


def sensor_px_mm(cfg: SynthConfig) -> float:
    """mm per render pixel: the calibration's field width (taxim's `params.json`) / render width."""
    sensor = json.loads((calibration_folder(cfg.calibration) / "params.json").read_text())["sensor"]
    return sensor["w"] * sensor["pixmm"] / cfg.render_hw[1]


@functools.lru_cache(maxsize=4)
def _taxim(calibration: str, contact_scale: float):
    """taxim's JAX simulator, built once per process and setting."""
    from taxim import Taxim

    params = {"simulator": {"contact_scale": contact_scale}}
    with warnings.catch_warnings():  # taxim passes `device=` to jax.jit (deprecated)
        warnings.simplefilter("ignore", DeprecationWarning)
        return Taxim(calib_folder=calibration_folder(calibration), params=params, backend="jax")


class Renderer:
    """taxim at one render size: gel surface, no-contact reference, batched rendering."""

    def __init__(self, cfg: SynthConfig):
        self.cfg = cfg
        self.hw = tuple(cfg.render_hw)
        self.sim = _taxim(cfg.calibration, cfg.contact_scale)
        self.px_mm = sensor_px_mm(cfg)
        self.gel = self._gel_surface()
        self._reference = None

    def _gel_surface(self) -> np.ndarray:
        """The gel's rest surface `[H, W]` mm (0 = farthest point), as taxim computes it."""
        import jax

        raw = np.load(calibration_folder(self.cfg.calibration) / "gelmap.npy").astype(np.float32)
        sx, sy = self.sim.sim_params.deform_final_sigma(raw.shape)
        gel = cv2.GaussianBlur(raw, (0, 0), sigmaX=sx, sigmaY=sy) * self.sim.sensor_params.pixmm
        gel = gel - gel.max()
        return np.asarray(jax.image.resize(gel, self.hw, method="linear"), np.float32)

    def reference(self) -> np.ndarray:
        """The no-contact frame `[H, W, 3]` float32 in [0, 1]."""
        if self._reference is None:
            far = np.full((1,) + self.hw, _NO_CONTACT_MM, np.float32)
            self._reference = self.render(far)[0]
        return self._reference

    def render(self, heights: np.ndarray) -> np.ndarray:
        """taxim height maps `[N, H, W]` mm -> frames `[N, H, W, 3]` float32, in fixed batches."""
        b = self.cfg.render_batch
        out = []
        for start in range(0, len(heights), b):
            chunk = heights[start : start + b]
            pad = b - len(chunk)
            if pad:  # keep one batch shape: one compilation
                chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
            img = self.sim.render(np.ascontiguousarray(chunk), with_shadow=self.cfg.shadow)
            out.append(np.asarray(img)[: b - pad])
        return np.concatenate(out).astype(np.float32)


# --- one press ----------------------------------------------------------------------------


def fabric_elevation(
    spec: EventSpec, fc: textures.FabricClass, r: Renderer, rng: np.random.Generator
) -> np.ndarray:
    """Elevation of the fabric under the sensor `[H, W]` mm: texture + placement + reach."""
    cfg = r.cfg
    sample = textures.jitter_class(fc, rng, cfg.jitter)
    z = textures.texture(sample, r.hw, r.px_mm, rng)
    z = z + textures.placement(spec.placement, r.hw, r.px_mm, rng)
    return z + textures.reach_limit(spec.reach, r.hw, r.px_mm, rng, cfg.max_depth_mm)


def press_depths(
    gap_field: np.ndarray, frames: int, max_depth: float, rng: np.random.Generator
) -> np.ndarray:
    """Depths `[F]` (mm past first touch) of a press at roughly constant speed, slowing a little
    at the start, down to where the whole field touches (plus up to 0.3 mm), capped at
    `max_depth`: true contact rises from a touch to the whole field, or to what is reachable."""
    full = float(np.quantile(gap_field, rng.uniform(0.97, 1.0)))
    end = min(full + rng.uniform(0.0, 0.3), max_depth)
    t = (np.arange(frames) + rng.uniform(-0.25, 0.25, frames)) / (frames - 1)
    t = np.sort(np.clip(t, 0.0, 1.0))
    t[0] = 0.0
    return (end * t ** rng.uniform(1.0, 1.5)).astype(np.float32)


def _marker_darkness(hw: tuple[int, int], px_mm: float, shift_px: np.ndarray | None) -> np.ndarray:
    """Marker dots `[H, W]` in [0, 1] (1 = dot), sampled at `pixel - shift` (`[H, W, 2]` x, y)."""
    ys, xs = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float32)
    if shift_px is not None:
        xs = xs - shift_px[..., 0]
        ys = ys - shift_px[..., 1]
    s = MARKER_SPACING_MM / px_mm
    ox, oy = (hw[1] / 2) % s, (hw[0] / 2) % s
    dx = xs - ox - np.round((xs - ox) / s) * s
    dy = ys - oy - np.round((ys - oy) / s) * s
    r = np.sqrt(dx * dx + dy * dy)
    return np.clip(MARKER_RADIUS_MM / px_mm - r + 0.5, 0.0, 1.0)


def marker_shift(penetration: np.ndarray, px_mm: float) -> np.ndarray:
    """Marker displacement `[H, W, 2]` px: outward, along the slope of the pressed gel
    smoothed over `MARKER_SMOOTH_MM` (the gel's elastic response, not the fabric's threads)."""
    sigma = MARKER_SMOOTH_MM / px_mm
    pen = cv2.GaussianBlur(penetration.astype(np.float32), (0, 0), sigma)
    gy, gx = np.gradient(pen)  # mm per pixel
    return np.stack([gx, gy], axis=-1) * (-MARKER_SHIFT / px_mm / px_mm)


def pink_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """1/f noise with unit std over the last-but-one two axes `[..., H, W, C]`."""
    *lead, h, w, c = shape
    white = rng.standard_normal((*lead, c, h, w), dtype=np.float32)  # FFT over contiguous axes
    fy = np.fft.fftfreq(h).astype(np.float32)[:, None]
    fx = np.fft.rfftfreq(w).astype(np.float32)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = np.inf  # no DC
    out = np.fft.irfft2(np.fft.rfft2(white) * (1.0 / f), s=(h, w))
    out = out / (out.std(axis=(-2, -1), keepdims=True) + 1e-8)
    return np.moveaxis(out, -3, -1).astype(np.float32)


def add_sensor_noise(
    frames: np.ndarray, reference: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame 1/f noise; per-event fixed pattern, gain and offset (shared with the reference).

    `frames [F, H, W, 3]`, `reference [H, W, 3]`, float in [0, 1]; returns both, clipped.
    """
    imgs = np.concatenate([reference[None], frames])
    fixed = NOISE_FIXED * rng.standard_normal(imgs.shape[1:]).astype(np.float32)
    gain = 1.0 + NOISE_GAIN * rng.standard_normal(3).astype(np.float32)
    offset = NOISE_OFFSET * rng.standard_normal(3).astype(np.float32)
    imgs = imgs * gain + offset + fixed + NOISE_FRAME_1F * pink_noise(rng, imgs.shape)
    imgs = np.clip(imgs, 0.0, 1.0)
    return imgs[1:], imgs[0]


def true_contact(penetration: np.ndarray, px_mm: float) -> np.ndarray:
    """Apparent contact `[..., H, W]` bool: the gel pressed by >= TRUE_CONTACT_MM, the gaps
    between touching threads (narrower than 2 x TRUE_CLOSE_MM) bridged by a closing."""
    r = max(1, round(TRUE_CLOSE_MM / px_mm))
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
    flat = penetration.reshape((-1,) + penetration.shape[-2:])
    out = np.empty(flat.shape, bool)
    for i, pen in enumerate(flat):
        touch = np.pad((pen > TRUE_CONTACT_MM).astype(np.uint8), r, mode="edge")
        out[i] = cv2.morphologyEx(touch, cv2.MORPH_CLOSE, disk)[r:-r, r:-r] > 0
    return out.reshape(penetration.shape)


def with_contrast(frames: np.ndarray, reference: np.ndarray, contrast: float) -> np.ndarray:
    """Rendered `frames` with their change from the no-contact `reference` render x `contrast`
    (before markers and noise): a sensor that shades the same deformation more strongly."""
    if contrast == 1.0:
        return frames
    return np.clip(reference + contrast * (frames - reference), 0.0, 1.0)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


@dataclasses.dataclass
class _Pending:
    spec: EventSpec
    rng: np.random.Generator
    gap: np.ndarray  # [H, W] mm of travel before each point touches
    depths: np.ndarray  # [F]


def _start_event(
    spec: EventSpec, fc: textures.FabricClass, r: Renderer, window, seed: int
) -> _Pending:
    rng = np.random.default_rng([seed, spec.event_id])
    elevation = fabric_elevation(spec, fc, r, rng)
    gap = -elevation - r.gel
    gap = gap - gap.min()
    depths = press_depths(gap[window], r.cfg.frames_per_event, r.cfg.max_depth_mm, rng)
    return _Pending(spec, rng, gap.astype(np.float32), depths)


def _finish_event(p: _Pending, rendered: np.ndarray, r: Renderer, names: list[str]) -> SimEvent:
    """Markers, noise and quantisation of one rendered press."""
    penetration = np.maximum(p.depths[:, None, None] - p.gap[None], 0.0)  # [F, H, W] mm
    frames, ref = rendered, r.reference().copy()
    frames = with_contrast(frames, ref, r.cfg.contrast)
    if r.cfg.markers:
        ref = ref * (1.0 - MARKER_DARKNESS * _marker_darkness(r.hw, r.px_mm, None))[..., None]
        frames = np.stack(
            [
                f
                * (
                    1.0
                    - MARKER_DARKNESS * _marker_darkness(r.hw, r.px_mm, marker_shift(pen, r.px_mm))
                )[..., None]
                for f, pen in zip(frames, penetration, strict=True)
            ]
        )
    if r.cfg.noise:
        frames, ref = add_sensor_noise(frames, ref, p.rng)
    return SimEvent(
        spec=p.spec,
        class_name=names[p.spec.label],
        frames=_to_uint8(frames),
        reference=_to_uint8(ref),
        true_masks=true_contact(penetration, r.px_mm),
        penetration=penetration,
        depths=p.depths,
    )


def event_chunks(cfg: SynthConfig, specs: list[EventSpec]) -> list[list[EventSpec]]:
    """`specs` in consecutive chunks of a few events whose frames fill whole taxim batches.

    A chunk is the unit of rendering: its frames are stacked and rendered in `render_batch`
    batches, so an event's pixels depend only on its chunk. Chunks depend on `cfg` and the
    spec list alone (never on how many processes render them).
    """
    f = cfg.frames_per_event
    per_chunk = max(1, min(16, math.lcm(f, cfg.render_batch) // f))
    return [specs[i : i + per_chunk] for i in range(0, len(specs), per_chunk)]


def render_chunk(cfg: Config, chunk: list[EventSpec], r: Renderer) -> list[SimEvent]:
    """Render one chunk of `event_chunks` (its frames in fixed-size taxim batches)."""
    classes = textures.fabric_classes(cfg.data.synth.num_classes)
    names = [c.name for c in classes]
    window = field_window(r.hw, cfg.data.image_size, cfg.data.fit)
    f = cfg.data.synth.frames_per_event
    pending = [_start_event(sp, classes[sp.label], r, window, cfg.data.synth.seed) for sp in chunk]
    heights = np.concatenate(
        [p.gap[None] + r.gel[None] - p.depths[:, None, None] for p in pending]
    ).astype(np.float32)
    rendered = r.render(heights)
    return [
        _finish_event(p, rendered[i * f : (i + 1) * f], r, names) for i, p in enumerate(pending)
    ]


def simulate(
    cfg: Config, specs: list[EventSpec] | None = None, renderer: Renderer | None = None
) -> Iterator[SimEvent]:
    """Render the events of `cfg.data.synth` (or `specs`) in order, chunk by chunk."""
    r = renderer or Renderer(cfg.data.synth)
    specs = event_specs(cfg.data.synth) if specs is None else specs
    for chunk in event_chunks(cfg.data.synth, specs):
        yield from render_chunk(cfg, chunk, r)


def held_out_presses(
    cfg: Config,
    calibration: str,
    contrast: float,
    seed: int,
    classes: int,
    events: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fabric presses for measuring the contact detector against taxim's truth: `cfg`'s
    simulation at `calibration`, `contrast` and `seed` (one of its own, not the data set's),
    `classes` x `events` presses, markers and noise on, each frame cropped to the field the
    data set stores. Returns frames, references (one per frame, a press's repeated), true
    masks and class labels, all stacked per frame."""
    s = dataclasses.replace(
        cfg.data.synth,
        calibration=calibration,
        seed=seed,
        num_classes=classes,
        events_per_class=events,
        markers=True,
        noise=True,
        contrast=float(contrast),
    )
    c = config_lib.replace(cfg, data={"synth": s})
    win = field_window(s.render_hw, c.data.image_size, c.data.fit)
    frames, refs, truth, labels = [], [], [], []
    for ev in simulate(c):
        frames += list(ev.frames[(slice(None), *win)])
        refs += [ev.reference[win]] * len(ev.frames)
        truth += list(ev.true_masks[(slice(None), *win)])
        labels += [ev.spec.label] * len(ev.frames)
    return np.array(frames), np.array(refs), np.array(truth), np.array(labels)
