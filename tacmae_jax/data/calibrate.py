"""Calibrate contact detection from labelled presses (`tacmae calibrate-contact`).

A calibration folder holds what a GelSight user records: `reference.png` (a no-contact
frame; `ref`, `background`, `bg` or `no_contact` as `prepare` takes them), press frames
(`*.png|jpg`), and labels, either `circles.csv` (columns `file, x, y, r` in pixels; also
`filename` / `image`, `cx` / `center_x`, `radius`, ..., or no header), `circles.json`
(`{"press_0.png": [x, y, r], ...}` or `[{"file", "x", "y", "r"}, ...]`), or one mask per frame
(`<frame>_mask.png`, white = contact). The fit searches a small grid of the detector's
sensor-dependent constants for the best mean IoU against the labels: first the work width
(`WIDTH_SCALES`: frames cropped to a part of the gel show a contact larger in its pixels),
then which colour channels carry the sensor's shading (`CHANNEL_GRID`), then the texture
threshold and the smooth-contact peak in noise floors, the rim share and the two erosions
(`GRID`; with `textured`, labels of textured contacts such as fabric masks, also the texture's
share of its peak, which depends on how strongly the sensor shades a contact: `TEXTURE_GRID`),
then at that point the edge refinement's share, step and convexity, or none
(`EDGE_GRID`); the evidence maps are computed once per channel weighting and work width, a
smooth contact once per value of the settings
it reads, an edge redrawn once per mask and edge setting.
Last, at the best point, the sensor's slope balance (`contact.slope_balance`, estimated from
the frames without their labels: a ball's slopes face every way alike, so the colour
response's anisotropy is the sensor's) is kept where it raises the mean IoU.
The result is a JSON file that `prepare` and `synth` take with `--contact FILE`.

Two such files ship with the package (`PRESETS`, `--contact gelsight` / `gelsight_mini`):
the calibrations of the two sensors whose real ball presses taxim ships
(`data.real_presses`), written by `bench/contact_presets.py`.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import json
from pathlib import Path

import cv2
import numpy as np

from tacmae_jax import config as config_lib
from tacmae_jax import fs, intervals
from tacmae_jax.config import Config, ContactConfig
from tacmae_jax.data.contact import (
    EDGE_SETTINGS,
    SMOOTH_SETTINGS,
    detect,
    edge_map,
    evidence_maps,
    mask_iou,
    noise_floor,
    prepare_reference,
    refine_edges,
    slope_balance,
    smooth_contact,
)
from tacmae_jax.data.dataset import png_bytes
from tacmae_jax.data.ingest import (
    IMAGE_EXT,
    decoded,
    find_reference,
    header_columns,
    is_recording,
    is_reference,
    natural_key,
    read_csv,
    read_image,
    to_8bit,
)
from tacmae_jax.errors import TacMAEError

# A circle smaller than this (pixels) is not a contact a frame can show: most likely a label in
# normalised units.
MIN_RADIUS = 2.0
# A fit that reaches no better mean IoU than this against its labels has found no contact the
# labels mark (labels of other frames, another sensor's reference): no calibration is written.
MIN_FIT_IOU = 0.2

# The constants that depend on a sensor's gain, optics and gel; the rest stay as configured.
GRID = {
    "threshold": (1.2, 1.6, 2.4, 3.5),
    "smooth_peak": (4.0, 8.0, 12.0, 18.0),
    "smooth_rel": (0.5, 0.7),
    "smooth_erode": (0, 1, 2, 3, 4),  # 3: the default (the high-pass spread and the bulge)
    "erode": (3, 5),
}
# Searched with GRID only where the labelled presses are textured contacts (`textured`, the
# command's `--textured`): the texture's share of its region's peak (0.1: the default; more
# for a sensor that shades strongly). A smooth indenter's only texture is the ring its edge
# lights, whose share of the peak says nothing of a fabric's: fitted on the domed GelSight's
# ball presses it rose to 0.25 (+0.011 IoU on those balls, held out), which cost the
# simulated fabric presses of that gel 0.14-0.18 IoU (`bench/contact_presets.py --fabric`).
TEXTURE_GRID = {"tex_rel": (0.0, 0.1, 0.25)}
# Searched at the best point of GRID: a strong contact's edge at a share of its peak, where the
# difference steps down by a share of it and the region is convex, and a blob's where it fades
# to a number of floors (`contact.refine_edges`); edge_width 0 is off.
EDGE_GRID = {
    "edge_width": (0, 256),
    "edge_rel": (0.3, 0.4, 0.5),
    "edge_step": (0.25, 0.45),
    "edge_convex": (0.8, 0.9),
    "edge_floors": (12.0, 18.0, 26.0),
}

# Searched first, at the configured settings: the work width as a share of the configured one.
# The detector's pixel sizes are at the work width, set for frames that show the whole gel; a
# recording cropped to a part of it (a zoomed camera) shows a contact larger in those pixels,
# and a narrower work width brings it back to the sizes the settings expect.
WIDTH_SCALES = (1.0, 0.75, 0.5, 0.375)

# Searched next, at the width found: which colour channels carry the sensor's shading
# (`ContactConfig.channel_weights`): equal, or one channel weighted 2x or 3x.
CHANNEL_GRID = ((1.0, 1.0, 1.0),) + tuple(
    tuple(k if c == i else 1.0 for c in range(3)) for k in (2.0, 3.0) for i in range(3)
)


def _frames(src: Path) -> list[Path]:
    files = [
        p
        for p in src.iterdir()
        if is_recording(p) and p.is_file() and p.suffix.lower() in IMAGE_EXT
    ]
    files = [p for p in files if not is_reference(p) and not p.stem.endswith("_mask")]
    return sorted(files, key=lambda p: natural_key(p.name))


# Column names a labelling tool may give the circles (the first of each is the documented one).
_CSV_COLUMNS = {
    "file": ("file", "filename", "image", "frame", "name", "path"),
    "x": ("x", "cx", "center_x", "x_center"),
    "y": ("y", "cy", "center_y", "y_center"),
    "r": ("r", "radius"),
}


def _csv_circles(path: Path) -> dict[str, tuple[float, float, float]]:
    """circles.csv: a header naming `file, x, y, r` (or `filename` / `image`, `cx` /
    `center_x`, `radius`, ...), or no header and those four columns in that order."""
    rows = read_csv(path, "circles")
    try:
        float(rows[0][1][1])
        cols, body, width = (0, 1, 2, 3), rows, 4  # no header: file, x, y, r
    except (IndexError, ValueError):
        found = header_columns(rows[0][1], _CSV_COLUMNS)
        if None in found.values():
            missing = [k for k, i in found.items() if i is None]
            raise TacMAEError(
                f"{path}: needs columns file, x, y, r (no column for {', '.join(missing)})"
            ) from None
        cols, body = tuple(found[k] for k in ("file", "x", "y", "r")), rows[1:]
        width = len(rows[0][1])
    out, lines = {}, {}
    for n, row in body:
        try:
            if len(row) > width:  # a value too many: which four are the circle is a guess
                raise ValueError
            f, x, y, r = (row[i].strip() for i in cols)
            xyr = (float(x), float(y), float(r))
        except (IndexError, ValueError):
            raise TacMAEError(f"{path}: line {n}: expected file, x, y, r, got {row}") from None
        _check_numbers(xyr, f"{path}: line {n}")
        if f in out:
            raise TacMAEError(f"{path}: line {n}: a second circle for {f} (line {lines[f]})")
        out[f], lines[f] = xyr, n
    return out


def _check_numbers(xyr: tuple, where: str) -> None:
    """x, y and r of a circle are finite numbers (a NaN passes every bounds check)."""
    for name, v in zip("xyr", xyr):
        if not np.isfinite(v):
            raise TacMAEError(f"{where}: {name} = {v} is not a finite number")


def _once_each(path: Path, where: str = ""):
    """A JSON `object_pairs_hook` (and a builder of dicts from pairs) that refuses a key named
    twice, naming `path`: a file labelled twice, or a hand edit added above the old value
    (which of them holds?)."""

    def pairs(items: list) -> dict:
        twice = sorted(k for k, n in collections.Counter(k for k, _ in items).items() if n > 1)
        if twice:
            raise TacMAEError(f"{path}: names {twice[0]} twice{where}")
        return dict(items)

    return pairs


def _json_circles(path: Path) -> dict[str, tuple[float, float, float]]:
    """circles.json: `{"press_0.png": [x, y, r], ...}`, or a list of `{"file", "x", "y",
    "r"}` objects (`radius` for `r` too)."""
    pairs = _once_each(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"), object_pairs_hook=pairs)
        if isinstance(data, list):
            items = [
                (str(d["file"]), (float(d["x"]), float(d["y"]), float(d.get("r", d.get("radius")))))
                for d in data
            ]
            out = pairs(items)
        else:
            out = {k: tuple(float(v) for v in xyr) for k, (*xyr,) in data.items()}
    except TacMAEError:  # a file named twice: said as it is
        raise
    except (ValueError, TypeError, AttributeError, KeyError, UnicodeDecodeError) as e:
        raise TacMAEError(
            f"{path}: needs {{file: [x, y, r]}} or [{{file, x, y, r}}] ({type(e).__name__}: {e})"
        ) from e
    for f, xyr in out.items():
        _check_numbers(xyr, f"{path}: {f}")
    return out


def _circles(src: Path) -> dict[str, tuple[float, float, float]] | None:
    """`file -> (x, y, r)` from circles.csv or circles.json, or None if neither exists. A
    file may be named by its name, its stem or a path ending in it (`_label_for`)."""
    if (src / "circles.csv").exists() and (src / "circles.json").exists():
        raise TacMAEError(f"{src}: both circles.csv and circles.json: keep the one to use")
    if (src / "circles.csv").exists():
        circles = _csv_circles(src / "circles.csv")
    elif (src / "circles.json").exists():
        circles = _json_circles(src / "circles.json")
    else:
        return None
    bad = [xyr for xyr in circles.values() if len(xyr) != 3]
    if bad:
        raise TacMAEError(f"{src}: a circle needs x, y and r, got {list(bad[0])}")
    return circles


def _label_for(name: str, circles: dict, where: Path) -> str | None:
    """The key of `circles` that names frame `name`: the name itself, its stem, or a path
    whose last part is the name; two of them (`press_0.png` and `press_0`) are an error."""
    stem = Path(name).stem
    hits = [k for k in circles if Path(k).name == name or k == stem]
    if len(hits) > 1:
        raise TacMAEError(f"{where}: a second circle for {name} (as {hits[0]} and {hits[1]})")
    return hits[0] if hits else None


def _disk_mask(hw: tuple[int, int], xyr: tuple[float, float, float], where: str) -> np.ndarray:
    x, y, r = xyr
    h, w = hw
    if not r > 0:
        raise TacMAEError(f"{where}: circle radius r={r:g} is not positive")
    if r < MIN_RADIUS:
        raise TacMAEError(
            f"{where}: circle radius r={r:g} is under {MIN_RADIUS:g} px (circles are in pixels "
            "of the frame, not normalised units)"
        )
    if x - r < -0.5 or y - r < -0.5 or x + r > w - 0.5 or y + r > h - 0.5:
        raise TacMAEError(
            f"{where}: circle x={x:g}, y={y:g}, r={r:g} lies outside the {w}x{h} frame"
        )
    m = np.zeros(hw, np.uint8)
    cv2.circle(m, (round(x * 16), round(y * 16)), round(r * 16), 1, -1, cv2.LINE_8, shift=4)
    return m.astype(bool)


def _read_mask(path: Path, hw: tuple[int, int], frame: str) -> np.ndarray:
    """A label mask: contact where it is above half its largest value, so 0/1, 0/255 and
    0/65535 masks, grey or coloured, mean the same; where the colour is the same everywhere,
    the painted (opaque) part of an RGBA mask. An empty mask, or one marking every pixel, is
    an error: a calibration press shows a contact, and the gel around it. A cut or damaged PNG
    is refused before OpenCV decodes it (it would log its own error too)."""
    data = png_bytes(path)
    m = (decoded(data, cv2.IMREAD_UNCHANGED) or [None])[0]
    if m is None:
        raise TacMAEError(f"{path}: cannot be decoded as an image")
    if m.shape[:2] != hw:
        (h, w), (fh, fw) = m.shape[:2], hw
        raise TacMAEError(
            f"{path}: {w}x{h}, its frame {frame} {fw}x{fh}: a mask is its frame's size"
        )
    if m.ndim == 3:
        colour = m[..., :3].max(axis=2)
        alpha = m[..., 3] if m.shape[2] == 4 else None
        plain = colour.min() == colour.max()  # the colour marks nothing: the alpha may
        m = alpha if alpha is not None and plain else colour
    top = int(m.max())
    if top == 0:
        raise TacMAEError(
            f"{path}: marks no contact (every pixel 0): a calibration press's label shows its "
            "contact (leave no-contact frames out)"
        )
    if m.min() > top / 2:
        raise TacMAEError(
            f"{path}: marks every pixel as contact: a calibration press's label marks its "
            "contact alone"
        )
    return m > top / 2


def read_folder(src: str | Path) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray]]:
    """Frames (RGB uint8), the reference and the labelled contact masks of a calibration
    folder; a missing reference or labels, or a label off the frame, raises."""
    src = Path(src)
    if not src.is_dir():
        what = "is a file, not a calibration folder" if src.exists() else "does not exist"
        raise TacMAEError(f"{src}: {what} (reference.png, frames and their labels)")
    ref_path = find_reference(src)
    if ref_path is None:
        raise TacMAEError(f"{src}: no reference.png (a no-contact frame of the sensor)")
    ref = read_image(ref_path)
    circles = _circles(src)
    labels = src / ("circles.csv" if (src / "circles.csv").exists() else "circles.json")
    frames, masks = [], []
    used = set()

    def read_frame(p: Path) -> np.ndarray:
        img = read_image(p)
        if img.shape[:2] != ref.shape[:2]:
            (h, w), (rh, rw) = img.shape[:2], ref.shape[:2]
            raise TacMAEError(
                f"{p}: {w}x{h}, the reference ({ref_path.name}) {rw}x{rh}: a calibration "
                "folder holds one sensor's frames at one size"
            )
        return img

    for p in _frames(src):
        mask_file = p.with_name(f"{p.stem}_mask.png")
        key = _label_for(p.name, circles, labels) if circles is not None else None
        if key is not None:
            img = read_frame(p)
            masks.append(_disk_mask(img.shape[:2], circles[key], f"{src}/{p.name}"))
            used.add(key)
        elif mask_file.exists():
            img = read_frame(p)
            masks.append(_read_mask(mask_file, img.shape[:2], p.name))
        else:
            continue
        frames.append(img)
    if circles is not None:
        missing = sorted(set(circles) - used)
        if missing:
            raise TacMAEError(f"{src}: labels name frames that do not exist ({missing[0]})")
    if not frames:
        raise TacMAEError(
            f"{src}: no labelled frames (circles.csv, circles.json or <frame>_mask.png)"
        )
    (ref, *frames), _ = to_8bit([ref, *frames], src)  # as `prepare` stores them
    return frames, ref, masks


def fit(
    frames: list[np.ndarray],
    reference: np.ndarray,
    masks: list[np.ndarray],
    base: ContactConfig | None = None,
    grid: dict | None = None,
    edge_grid: dict | None = None,
    channel_grid: tuple | None = None,
    balance: bool | tuple[float, ...] = True,
    width_scales: tuple[float, ...] | None = None,
    textured: bool = False,
) -> tuple[ContactConfig, float, float]:
    """Best settings for mean IoU against `masks`: the work width, `base`'s times each of
    `width_scales` (default `WIDTH_SCALES`; (): keep `base`'s), then the channel weights of
    `channel_grid` (default `CHANNEL_GRID`; (): keep `base`'s) there, then the best point of
    `grid` (default `GRID`, and `TEXTURE_GRID` with it where `textured`), then of `edge_grid`
    (default `EDGE_GRID`; {}: none) around it, then the frames' slope balance or `base`'s
    there (`balance` False: `base`'s; a tuple: that balance or `base`'s). Returns (settings,
    their IoU, IoU of `base`)."""
    c = calibrate(
        frames,
        reference,
        masks,
        base,
        grid,
        edge_grid,
        channel_grid,
        folds=0,
        balance=balance,
        width_scales=width_scales,
        textured=textured,
    )
    return c.settings, c.iou, c.base_iou


@dataclasses.dataclass(frozen=True)
class Calibration:
    """What `calibrate` found. `settings` were fitted on every press and score `iou` on them
    (`base_iou`: the configured settings). With `folds` >= 2, `held_out[i]` is press i's IoU
    under the settings fitted on the other folds' presses alone (press i in fold i % folds),
    and `base[i]` its IoU under the configured settings: the held-out mean estimates what the
    calibration gives on presses it did not see, which a few presses can overfit."""

    settings: ContactConfig
    iou: float
    base_iou: float
    base: np.ndarray
    held_out: np.ndarray | None = None
    folds: int = 0

    def held_out_summary(self) -> dict | None:
        """The held-out IoU and the configured settings' on the same presses, each with its
        95% bootstrap interval over the presses, and their paired difference with its verdict
        (`holds`: ahead on presses the fit did not see; unresolved from fewer than
        `intervals.MIN_ITEMS` presses; `tacmae_jax.intervals`). None without folds."""
        if self.held_out is None:
            return None
        got, was = intervals.mean_interval(self.held_out), intervals.mean_interval(self.base)
        d = intervals.paired_mean_difference(self.held_out, self.base)
        return {
            "folds": self.folds,
            "iou": got["mean"],
            "iou_ci": [got["lo"], got["hi"]],
            "default_iou": was["mean"],
            "default_iou_ci": [was["lo"], was["hi"]],
            "difference": d["diff"],
            "difference_ci": [d["lo"], d["hi"]],
            "verdict": d["verdict"],
            "presses": d["clusters"],
        }


def calibrate(
    frames: list[np.ndarray],
    reference: np.ndarray,
    masks: list[np.ndarray],
    base: ContactConfig | None = None,
    grid: dict | None = None,
    edge_grid: dict | None = None,
    channel_grid: tuple | None = None,
    folds: int = 5,
    balance: bool | tuple[float, ...] = True,
    width_scales: tuple[float, ...] | None = None,
    textured: bool = False,
) -> Calibration:
    """`fit` on every press, and (`folds` >= 2, at most one fold a press) the same search
    again without each fold, scored on the fold it left out. Every setting is scored once on
    every press and the scores are shared by the searches, so the folds cost only the
    settings the full search did not visit. The slope balance is estimated once, from every
    frame: it reads no label, so each fold still chooses it on its own presses' labels.
    `textured`: the labels mark textured contacts (fabric), so the default grid also searches
    `TEXTURE_GRID`; left False for smooth indenters (balls), which cannot inform it."""
    base = base or ContactConfig()
    s = _Search(frames, reference, masks, base)
    grid = (GRID | (TEXTURE_GRID if textured else {})) if grid is None else grid
    edge_grid = EDGE_GRID if edge_grid is None else edge_grid
    channel_grid = CHANNEL_GRID if channel_grid is None else channel_grid
    scales = WIDTH_SCALES if width_scales is None else width_scales
    widths = tuple(dict.fromkeys(max(16, round(base.work_width * k)) for k in scales))
    balances = (base.slope_balance,)
    b = slope_balance(frames, s.reference, base) if balance is True else balance or ()
    if b and tuple(b) != base.slope_balance:
        balances += (tuple(b),)
    every = np.arange(len(frames))
    best, best_iou = s.fit(every, grid, edge_grid, channel_grid, balances, widths)
    k = min(folds, len(frames))
    held = None
    if k >= 2:
        held = np.zeros(len(frames))
        for f in range(k):
            out = every % k == f
            chosen, _ = s.fit(every[~out], grid, edge_grid, channel_grid, balances, widths)
            held[out] = s.ious(chosen)[out]
    base_ious = s.ious(s.base)
    return Calibration(
        best, best_iou, float(np.mean(base_ious)), base_ious, held, k if held is not None else 0
    )


class _Search:
    """The grid search of `calibrate`: IoU per press of any settings, memoised, and the staged
    search for the best mean over a subset of the presses."""

    def __init__(self, frames, reference, masks, base: ContactConfig):
        self.frames, self.masks, self.base = frames, masks, base
        self.reference = prepare_reference(reference)
        # the maps depend on the slope balance and the channel weights, the fine maps on those
        # and the width alone
        self.evidence: dict[tuple, tuple[list, float]] = {}
        self.fine: dict[tuple[tuple, int], list] = {}
        self.labels: dict[tuple[int, int], list[np.ndarray]] = {}
        self.memo: dict[ContactConfig, np.ndarray] = {}
        # the stages' results, shared by the settings that agree on what each stage reads
        # (most of the grid moves the texture path alone, and most masks come out the same)
        self.smooth: dict[tuple, np.ndarray] = {}
        self.refined: dict[tuple, np.ndarray] = {}

    @staticmethod
    def maps_key(cfg: ContactConfig) -> tuple:
        """What the evidence maps depend on: the channel weights, the slope balance and the
        work width."""
        return cfg.channel_weights, cfg.slope_balance, cfg.work_width

    def maps_of(self, cfg: ContactConfig) -> tuple[list, float]:
        key = self.maps_key(cfg)
        if key not in self.evidence:
            at = dataclasses.replace(
                self.base, channel_weights=key[0], slope_balance=key[1], work_width=key[2]
            )
            maps = [evidence_maps(f, self.reference, at) for f in self.frames]
            self.evidence[key] = maps, min(noise_floor(tex, at) for tex, _ in maps)
        return self.evidence[key]

    def fine_maps(self, cfg: ContactConfig) -> list:
        key = (*self.maps_key(cfg), cfg.edge_width)
        if key not in self.fine:
            at = dataclasses.replace(
                self.base,
                channel_weights=key[0],
                slope_balance=key[1],
                work_width=key[2],
                edge_width=key[3],
            )
            self.fine[key] = [edge_map(f, self.reference, at) for f in self.frames]
        return self.fine[key]

    def label(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        if shape not in self.labels:
            self.labels[shape] = [
                cv2.resize(m.astype(np.uint8), shape[::-1], interpolation=cv2.INTER_AREA) > 0
                for m in self.masks
            ]
        return self.labels[shape][i]

    def ious(self, cfg: ContactConfig) -> np.ndarray:
        if cfg not in self.memo:
            maps, floor = self.maps_of(cfg)
            maps_key = self.maps_key(cfg)
            smooth_key = maps_key + tuple(getattr(cfg, k) for k in SMOOTH_SETTINGS)
            edge_key = (cfg.edge_width,) + tuple(getattr(cfg, k) for k in EDGE_SETTINGS)
            out = []
            for i, (t, sm) in enumerate(maps):
                key = (i,) + smooth_key
                if key not in self.smooth:
                    self.smooth[key] = smooth_contact(sm, floor, cfg, t)
                m = detect(t, sm, floor, cfg, self.smooth[key])[0]
                if cfg.edge_width > 0:
                    key = (i,) + maps_key + edge_key + (m.shape, m.tobytes())
                    if key not in self.refined:
                        self.refined[key] = refine_edges(m, self.fine_maps(cfg)[i], cfg)
                    m = self.refined[key]
                out.append(mask_iou(m > 0, self.label(i, m.shape)))
            self.memo[cfg] = np.array(out, np.float64)
        return self.memo[cfg]

    def score(self, cfg: ContactConfig, idx: np.ndarray) -> float:
        return float(np.mean(self.ious(cfg)[idx]))

    def search(self, start, start_iou, g: dict, idx) -> tuple[ContactConfig, float]:
        best, best_iou, seen = start, start_iou, set()
        keys = list(g)
        for values in itertools.product(*(g[k] for k in keys)):
            cfg = dataclasses.replace(start, **dict(zip(keys, values, strict=True)))
            if cfg.edge_width == 0:  # the refinement's other settings do nothing then
                cfg = dataclasses.replace(
                    cfg,
                    edge_rel=start.edge_rel,
                    edge_step=start.edge_step,
                    edge_convex=start.edge_convex,
                    edge_floors=start.edge_floors,
                )
            if cfg in seen:
                continue
            seen.add(cfg)
            iou = self.score(cfg, idx)
            if iou > best_iou + 1e-9:
                best, best_iou = cfg, iou
        return best, best_iou

    def fit(
        self, idx, grid, edge_grid, channel_grid, balances=(), widths=()
    ) -> tuple[ContactConfig, float]:
        best, best_iou = self.base, self.score(self.base, idx)
        if len(widths) > 1:  # first: the scale every other setting's pixel sizes are at
            best, best_iou = self.search(best, best_iou, {"work_width": tuple(widths)}, idx)
        if channel_grid:
            best, best_iou = self.search(
                best, best_iou, {"channel_weights": tuple(channel_grid)}, idx
            )
        best, best_iou = self.search(best, best_iou, grid, idx)
        if edge_grid:
            best, best_iou = self.search(best, best_iou, edge_grid, idx)
        if len(balances) > 1:  # last: the folds share the searches before it
            best, best_iou = self.search(best, best_iou, {"slope_balance": balances}, idx)
        return best, best_iou


def save(
    path: str | Path,
    cfg: ContactConfig,
    iou: float,
    base_iou: float,
    src: str,
    held_out: dict | None = None,
    textured: bool = False,
) -> Path:
    """The calibration file, written atomically: `{"contact": {...}, "iou": ..., "default_iou":
    ..., "src": ..., "textured": ...}` and, where the presses were cross-validated,
    `"held_out": {...}` (the held-out IoU and its comparison with the configured settings)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TacMAEError(f"could not write {path}: {fs.reason(e)}") from e
    doc = {
        "contact": dataclasses.asdict(cfg),
        "iou": iou,
        "default_iou": base_iou,
        "src": src,
        "textured": textured,
    }
    if held_out is not None:
        doc["held_out"] = held_out
    return fs.write_text(path, json.dumps(doc, indent=1) + "\n")


# The calibrations that ship with the package, by sensor: `presets/<name>.json`, each fitted
# by `bench/contact_presets.py` on the real ball presses of that sensor that taxim ships.
PRESETS_DIR = Path(__file__).with_name("presets")
PRESETS = ("gelsight", "gelsight_mini")


def calibration_file(name: str | Path) -> Path:
    """The calibration file `name` names: a path, or where no file is there, one of `PRESETS`
    (a bare name: `gelsight_mini`). A one-line error names what is wrong."""
    path = Path(name)
    if path.is_file():
        return path
    if str(name) in PRESETS:
        return PRESETS_DIR / f"{name}.json"
    what = "is a folder" if path.is_dir() else "does not exist"
    raise TacMAEError(
        f"{path}: calibration file {what}, and it is not a preset ({', '.join(PRESETS)})"
    )


def load_contact(path: str | Path) -> ContactConfig:
    """The detector settings of a calibration file or of a preset named by its sensor
    (`calibration_file`: `load_contact("gelsight_mini")`), checked as a config's are."""
    path = calibration_file(path)
    once = _once_each(path, " in one object")
    try:
        doc = json.loads(path.read_text(encoding="utf-8-sig"), object_pairs_hook=once)
        values = doc["contact"]
    except TacMAEError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise TacMAEError(f"{path}: not a calibration file of tacmae calibrate-contact") from e
    try:
        group = config_lib.build_group(ContactConfig, values, "data.contact")
        config_lib.validate_contact(group)
    except (TacMAEError, ValueError) as e:  # a bad value: say which file holds it
        raise TacMAEError(f"{path}: {e}") from e
    return group


def with_contact(cfg: Config, path: str | Path) -> Config:
    """`cfg` with its `data.contact` group taken from a calibration file or a preset's name
    (`load_contact`)."""
    return config_lib.replace(cfg, data={"contact": load_contact(path)})
