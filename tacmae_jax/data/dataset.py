"""The on-disk data-set format (shared by simulated and real data) and the batch loader.

A data set is a folder::

    dataset.json            summary: format, class names, image size, counts, settings
    manifest.csv            one row per image (columns `COLUMNS`), human-readable
    images/<event>/<frame>.png      lossless frames at the configured size
    references/<event>.png          the event's no-contact reference frame
    masks/<event>/<frame>.png       true contact masks (simulated data only)
    contact/<event>/<frame>.png     detected contact masks: the detection that chose the
                                    frame, made at the frames' own resolution, resized

`dataset.json` is written last into a temporary folder that is then renamed, so a folder
that loads is complete. `load_dataset` validates the manifest; `TrainLoader` delivers
batches that are a pure function of `(seed, step)`.
"""

from __future__ import annotations

import csv
import hashlib
import json
import queue
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from tacmae_jax import fs
from tacmae_jax.config import AUGMENTATIONS, augmentation_names
from tacmae_jax.errors import TacMAEError

FORMAT = "tacmae-dataset"
VERSION = 1
COLUMNS = (
    "path",
    "reference",
    "mask",
    "contact_mask",
    "label",
    "class_name",
    "event_id",
    "frame_index",
    "placement",
    "contact_fraction",
    "true_fraction",
    "role",
    "split",
)
OPTIONAL_COLUMNS = ("contact_mask",)  # data sets written before it load without it
ROLES = ("adequate", "partial")
SPLITS = ("train", "val", "test")
FILE_COLUMNS = ("path", "reference", "mask", "contact_mask")  # files, relative to the folder
NORMALIZE = ("raw", "diff")


PNG_START = b"\x89PNG\r\n\x1a\n"
PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # every PNG ends with this empty IEND chunk


def png_whole(data: bytes) -> bool:
    """Whether `data` starts and ends as a PNG file does (a cut one lacks its IEND chunk)."""
    return data[:8] == PNG_START and data.endswith(PNG_END)


_PNG_COLOURS = {0: "gray", 2: "RGB", 3: "palette", 4: "gray+alpha", 6: "RGBA"}  # IHDR types


def png_kind(data: bytes) -> str:
    """What a PNG's header says it holds, e.g. `8-bit RGB` (the data-set writer's frames),
    `8-bit gray` (its masks), `16-bit RGB`."""
    if len(data) < 26 or data[12:16] != b"IHDR":
        return "headerless"
    depth, colour = data[24], data[25]
    return f"{depth}-bit {_PNG_COLOURS.get(colour, f'colour type {colour}')}"


def png_bad_chunk(data: bytes) -> str | None:
    """The name of the first chunk of a whole PNG whose CRC-32 does not match its bytes (a
    flipped bit), or None. Cheap beside the decode, and it keeps libpng's own message
    (`IDAT: incorrect data check`) off stderr."""
    at = 8
    while at + 12 <= len(data):
        size = int.from_bytes(data[at : at + 4], "big")
        end = at + 8 + size
        if end + 4 > len(data):
            return data[at + 4 : at + 8].decode("latin-1")
        if zlib.crc32(data[at + 4 : end]) != int.from_bytes(data[end : end + 4], "big"):
            return data[at + 4 : at + 8].decode("latin-1")
        at = end + 4
    return None


def png_problem(data: bytes) -> str | None:
    """What is wrong with a PNG file's bytes before any decoder sees them (a cut or foreign
    file, a flipped bit), or None."""
    if not png_whole(data):
        return "truncated or not a PNG file"
    if (bad := png_bad_chunk(data)) is not None:
        return f"damaged (its {bad!r} chunk fails its CRC check)"
    return None


def png_bytes(path: Path) -> bytes:
    """A PNG file's bytes, or a one-line error naming it: unreadable, cut, foreign or damaged
    (checked before OpenCV decodes it, which would log its own error too)."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise TacMAEError(f"{path}: cannot be read ({fs.reason(e)})") from e
    if (problem := png_problem(data)) is not None:
        raise TacMAEError(f"{path}: {problem}")
    return data


def read_png(path: Path, shape: tuple[int, int, int]) -> np.ndarray:
    """A stored image as uint8 `[H, W, C]` (RGB or gray), checked against `shape` (`png_bytes`
    first)."""
    flag = cv2.IMREAD_GRAYSCALE if shape[2] == 1 else cv2.IMREAD_COLOR
    data = png_bytes(path)
    kind, want = png_kind(data), "8-bit gray" if shape[2] == 1 else "8-bit RGB"
    if kind != want:  # OpenCV would convert it without a word
        raise TacMAEError(f"{path}: the PNG is {kind}, the data set's images are {want}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        raise TacMAEError(f"{path}: cannot be read as an image")
    img = img[..., None] if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape != tuple(shape):
        raise TacMAEError(f"{path}: image is {img.shape}, the data set says {tuple(shape)}")
    return img


def normalize_images(frames: np.ndarray, refs: np.ndarray, normalize: str) -> np.ndarray:
    """uint8 frames and their references `[n, H, W, C]` -> float32 in [0, 1].

    `raw`: RGB / 255. `diff`: clip((frame - reference) / 255 + 0.5, 0, 1), as Sparsh.
    """
    if normalize == "raw":
        return frames.astype(np.float32) * (1.0 / 255.0)
    if normalize == "diff":
        d = (frames.astype(np.float32) - refs.astype(np.float32)) * (1.0 / 255.0) + 0.5
        return np.clip(d, 0.0, 1.0)
    raise TacMAEError(f"normalize: '{normalize}' is not one of {NORMALIZE}")


def require_batch(sub: Dataset, batch_size: int, what: str) -> None:
    """A one-line error naming `train.batch_size` where the split `what` a run trains on
    (e.g. "data/ adequate-contact train split") holds fewer frames than one batch."""
    if 0 < len(sub) < batch_size:
        raise TacMAEError(
            f"{what} has {len(sub)} frames, fewer than train.batch_size {batch_size} (a "
            "smaller batch, or more presses: data.synth.events_per_class)"
        )


class _Store:
    """Pixels of a whole data set, decoded once on first use and shared by all views."""

    def __init__(self, root: Path, paths: list[str], ref_paths: list[str], shape):
        self.root, self.paths, self.shape = root, paths, tuple(shape)
        self.ref_names = sorted(set(ref_paths))
        index = {p: i for i, p in enumerate(self.ref_names)}
        self.ref_index = np.array([index[p] for p in ref_paths], np.int64)
        self._frames = self._refs = None
        self._lock = threading.Lock()

    def frames(self) -> np.ndarray:
        with self._lock:
            if self._frames is None:
                self._frames = self._decode(self.paths)
            return self._frames

    def refs(self) -> np.ndarray:
        with self._lock:
            if self._refs is None:
                self._refs = self._decode(self.ref_names)
            return self._refs

    def _decode(self, names: list[str]) -> np.ndarray:
        out = np.empty((len(names),) + self.shape, np.uint8)
        for i, name in enumerate(names):
            out[i] = read_png(self.root / name, self.shape)
        return out


class Dataset:
    """A data set or a view of it (`select`). Rows follow the manifest order."""

    def __init__(
        self, root: Path, info: dict, rows: dict[str, np.ndarray], store: _Store, index: np.ndarray
    ):
        self.root, self.info, self._rows, self._store, self._index = root, info, rows, store, index
        self.class_names: list[str] = list(info["class_names"])
        self.num_classes = len(self.class_names)
        h, w = info["image_size"]
        self.image_shape: tuple[int, int, int] = (int(h), int(w), int(info["channels"]))

    def __len__(self) -> int:
        return len(self._index)

    def __repr__(self) -> str:
        return f"Dataset({self.root}, {len(self)} images, {self.num_classes} classes)"

    def column(self, name: str) -> np.ndarray:
        """One manifest column for the rows of this view."""
        if name not in self._rows:
            raise TacMAEError(f"column: '{name}' is not one of {', '.join(self._rows)}")
        return self._rows[name][self._index]

    @property
    def preprocessing(self) -> dict:
        """How the stored images were made from the sensor's frames, as `dataset.json`
        records it: `fit` (the crop to the field) and `contact` (the detector's settings, a
        calibration included: they chose the frames and drew the stored masks). A model
        trained on the data set keeps them (its export, `baseline.json`, `classifier.json`),
        so that `Classifier` prepares a new frame as these were prepared, whatever the
        config of the run said; keys a data set predates are left out."""
        settings = self.info.get("settings") or {}
        return {k: settings[k] for k in ("fit", "contact") if k in settings}

    @property
    def labels(self) -> np.ndarray:
        """`[n]` int32 class indices."""
        return self.column("label").astype(np.int32)

    @property
    def placements(self) -> list[str]:
        """'flat' | 'fold' | 'random', or '' for real data without that information."""
        return [str(p) for p in self.column("placement")]

    @property
    def event_ids(self) -> list[str]:
        return [str(e) for e in self.column("event_id")]

    @property
    def contact_fractions(self) -> np.ndarray:
        return self.column("contact_fraction").astype(np.float32)

    def select(
        self, role: str | None = None, split: str | None = None, placement: str | None = None
    ) -> Dataset:
        """A view with the rows of one role / split / placement (`None`: any); may be empty."""
        keep = np.ones(len(self._index), bool)
        for name, value, allowed in (("role", role, ROLES), ("split", split, SPLITS)):
            if value is not None:
                if value not in allowed:
                    raise TacMAEError(f"select: {name} '{value}' is not one of {allowed}")
                keep &= self.column(name) == value
        if placement is not None:
            keep &= self.column("placement") == placement
        return Dataset(self.root, self.info, self._rows, self._store, self._index[keep])

    def images(self) -> np.ndarray:
        """uint8 frames `[n, H, W, C]`."""
        return self._store.frames()[self._index]

    def references(self) -> np.ndarray:
        """uint8 no-contact reference of each row's event `[n, H, W, C]`."""
        return self._store.refs()[self._store.ref_index[self._index]]

    def true_masks(self) -> np.ndarray:
        """True contact masks of the rows, bool `[n, H, W]` (simulated data sets only)."""
        names = [str(m) for m in self.column("mask")]
        if any(not m for m in names):
            raise TacMAEError(f"{self.root}: has no true contact masks (simulated data only)")
        return self._masks(names)

    @property
    def has_contact_masks(self) -> bool:
        """Whether every row has its detected contact mask stored (`contact/`)."""
        return all(str(m) for m in self.column("contact_mask"))

    def contact_masks(self, rows=None) -> np.ndarray:
        """The detected contact masks stored with the rows (or with the view's `rows`, an
        index array), bool `[n, H, W]`: the detection at the frames' recorded resolution that
        measured `contact_fractions`, with the data set's contact settings
        (`info["settings"]["contact"]`)."""
        if not self.has_contact_masks:
            raise TacMAEError(
                f"{self.root}: stores no detected contact masks (written before they were kept)"
            )
        names = self.column("contact_mask")
        return self._masks([str(m) for m in (names if rows is None else names[rows])])

    def _masks(self, names: list[str]) -> np.ndarray:
        out = np.empty((len(names), *self.image_shape[:2]), bool)
        for i, name in enumerate(names):
            out[i] = read_png(self.root / name, (*self.image_shape[:2], 1))[..., 0] > 127
        return out

    def arrays(self, normalize: str = "raw") -> np.ndarray:
        """The whole view as float32 `[n, H, W, C]` in [0, 1] (for evaluation)."""
        if normalize not in NORMALIZE:  # an empty view too: the same call fails on a full one
            raise TacMAEError(f"normalize: '{normalize}' is not one of {NORMALIZE}")
        if len(self) == 0:
            return np.zeros((0,) + self.image_shape, np.float32)
        return normalize_images(self.images(), self.references(), normalize)

    def _source(self):
        """Frames, reference table and reference index of this view (for the loader)."""
        return self._store.frames(), self._store.refs(), self._index, self._store.ref_index


# --- reading ------------------------------------------------------------------------------


def read_info(root: Path) -> dict:
    """`dataset.json` of a complete data set, or a `TacMAEError` saying what is wrong."""
    path = root / "dataset.json"
    if root.is_file():
        raise TacMAEError(f"{root}: a file; give the data-set folder that holds dataset.json")
    if not root.is_dir():
        raise TacMAEError(f"{root}: no such data-set folder")
    if not path.is_file():
        raise TacMAEError(f"{root}: not a complete data set (no dataset.json)")
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TacMAEError(f"{path}: unreadable ({e})") from e
    if not isinstance(info, dict) or info.get("format") != FORMAT or not info.get("complete"):
        raise TacMAEError(f"{path}: not a complete {FORMAT} summary")
    if info.get("version") != VERSION:
        raise TacMAEError(f"{path}: format version {info.get('version')}, expected {VERSION}")
    _check_info(info, path)
    return info


def _check_info(info: dict, path: Path) -> None:
    """The fields a reader relies on, with their types: a hand-edited or foreign summary is a
    one-line error here rather than a KeyError later."""
    names = info.get("class_names")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise TacMAEError(f"{path}: class_names must be a non-empty list of names")
    size = info.get("image_size")
    if not (
        isinstance(size, list)
        and len(size) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
    ):
        raise TacMAEError(f"{path}: image_size must be [height, width] in pixels, not {size!r}")
    ch = info.get("channels")
    if not isinstance(ch, int) or isinstance(ch, bool) or ch < 1:
        raise TacMAEError(f"{path}: channels must be a positive integer, not {ch!r}")
    counts = info.get("counts")
    if not isinstance(counts, dict) or not isinstance(counts.get("by_role_split"), dict):
        raise TacMAEError(f"{path}: counts.by_role_split missing")


def describe(path: str | Path) -> str:
    """One line: images per role and split, classes, events."""
    info = read_info(Path(path))
    c = info["counts"]
    parts = [
        f"{role} " + "/".join(str(c["by_role_split"][role][s]) for s in ("train", "val", "test"))
        for role in ("adequate", "partial")
    ]
    # a class with too few presses can get none in a split (7:2:1 by press): every number on
    # that split then covers the other classes only, which the totals do not show
    untested = {
        role: [k for k, v in c.get("by_class", {}).items() if v.get(role, {}).get("test") == 0]
        for role in ("adequate", "partial")
    }
    gaps = "; ".join(
        f"no {role} test frames of {', '.join(names)}" for role, names in untested.items() if names
    )
    return (
        f"{path}: {c['images']} images from {c['events']} events, "
        f"{len(info['class_names'])} classes; train/val/test {', '.join(parts)}"
        + (f"; skipped {len(info['skipped'])} bad inputs" if info.get("skipped") else "")
        + (f" ({gaps}: too few presses a class for the split)" if gaps else "")
    )


def _parse_row(row: dict, line: int, path: Path, class_names: list[str]) -> dict:
    where = f"{path} line {line}"
    try:
        label = int(row["label"])
        frac = float(row["contact_fraction"])
        frame = int(row["frame_index"])
        true = float(row["true_fraction"]) if row.get("true_fraction") else np.nan
    except (TypeError, ValueError) as e:
        raise TacMAEError(f"{where}: bad number ({e})") from e
    if not 0 <= label < len(class_names):
        raise TacMAEError(f"{where}: label {label} is out of range 0..{len(class_names) - 1}")
    if row["class_name"] != class_names[label]:
        raise TacMAEError(
            f"{where}: class_name '{row['class_name']}' is not label {label}'s class, "
            f"'{class_names[label]}' (dataset.json)"
        )
    if row["role"] not in ROLES or row["split"] not in SPLITS:
        raise TacMAEError(f"{where}: role '{row['role']}' / split '{row['split']}' unknown")
    if not 0.0 <= frac <= 1.0:  # nan fails too
        raise TacMAEError(f"{where}: contact_fraction {frac} is not a fraction in [0, 1]")
    if not (np.isnan(true) or 0.0 <= true <= 1.0):  # nan: not known (recorded data)
        raise TacMAEError(f"{where}: true_fraction {true} is not a fraction in [0, 1]")
    if frame < 0:
        raise TacMAEError(f"{where}: frame_index {frame} is negative")
    for key in FILE_COLUMNS:
        name = row.get(key) or ""
        if name and (Path(name).is_absolute() or ".." in Path(name).parts):
            raise TacMAEError(f"{where}: {key} '{name}' is not a path inside the data set")
    return {
        **row,
        "label": label,
        "contact_fraction": frac,
        "frame_index": frame,
        "true_fraction": true,
    }


def _check_width(row: dict, width: int, where: str) -> None:
    """A row with fewer or more fields than the header (csv.DictReader fills the missing
    ones with None and files the extra ones under the key None)."""
    if None in row:
        raise TacMAEError(f"{where}: {width + len(row[None])} fields, the header has {width}")
    if None in row.values():
        n = sum(v is not None for v in row.values())
        raise TacMAEError(f"{where}: {n} fields, the header has {width}")


def read_manifest(root: Path, class_names: list[str]) -> dict[str, np.ndarray]:
    """`manifest.csv` as column arrays, every row checked: its label and class name agree
    with `class_names` (dataset.json's), its fractions lie in [0, 1], and every file it names
    exists inside `root`."""
    path = root / "manifest.csv"
    if not path.is_file():
        raise TacMAEError(f"{root}: no manifest.csv")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            have = reader.fieldnames or []
            missing = [c for c in COLUMNS if c not in have and c not in OPTIONAL_COLUMNS]
            if missing:
                raise TacMAEError(f"{path}: missing column(s) {', '.join(missing)}")
            rows = []
            for r in reader:
                _check_width(r, len(have), f"{path} line {reader.line_num}")
                rows.append(_parse_row(r, reader.line_num, path, class_names))
    except UnicodeDecodeError as e:
        raise TacMAEError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from e
    except csv.Error as e:
        raise TacMAEError(f"{path} line {reader.line_num}: not a readable CSV row ({e})") from e
    for r in rows:
        for key in FILE_COLUMNS:
            if r.get(key) and not (root / r[key]).is_file():
                raise TacMAEError(f"{path}: names missing file {root / r[key]}")
    cols = {c: np.array([r.get(c, "") for r in rows]) for c in COLUMNS}
    cols["label"] = cols["label"].astype(np.int32).reshape(-1)
    cols["contact_fraction"] = cols["contact_fraction"].astype(np.float32).reshape(-1)
    cols["true_fraction"] = cols["true_fraction"].astype(np.float32).reshape(-1)
    return cols


def load_dataset(path: str | Path) -> Dataset:
    """Open a data-set folder, validating its summary and manifest (pixels load lazily)."""
    root = Path(path)
    info = read_info(root)
    rows = read_manifest(root, list(info["class_names"]))
    h, w = info["image_size"]
    shape = (int(h), int(w), int(info["channels"]))
    store = _Store(root, [str(p) for p in rows["path"]], [str(p) for p in rows["reference"]], shape)
    return Dataset(root, info, rows, store, np.arange(len(rows["path"])))


def fingerprint(path: str | Path) -> str:
    """SHA-256 of what a data set holds: its class names and `manifest.csv` (every frame, its
    label, split, role and contact). A data set written again from the same settings has the
    same fingerprint, and so does one moved or copied elsewhere; a run checks it on resuming."""
    root = Path(path)
    h = hashlib.sha256(json.dumps(read_info(root)["class_names"]).encode())
    try:
        h.update((root / "manifest.csv").read_bytes())
    except OSError as e:
        raise TacMAEError(f"{root / 'manifest.csv'}: unreadable ({e.strerror or e})") from e
    return h.hexdigest()


# --- the loader ---------------------------------------------------------------------------


def _augment(
    images: np.ndarray,
    rng: np.random.Generator,
    ops: tuple[str, ...] = AUGMENTATIONS,
    max_crop: float = 0.15,
) -> np.ndarray:
    """Per image: random horizontal and vertical flips ("flip"); a random crop of 85-100% of
    the side, resized back ("crop"). `[B, H, W, C]` float32. The draws are the same whichever
    `ops` are on, so one seed gives the same flips with or without crops."""
    b, h, w, c = images.shape
    flips = rng.random((b, 2)) < 0.5
    scales = 1.0 - max_crop * rng.random(b)
    offsets = rng.random((b, 2))
    if "flip" not in ops:
        flips[:] = False
    if "crop" not in ops:
        scales[:] = 1.0
    out = np.empty_like(images)
    for i in range(b):
        img = images[i]
        ch, cw = max(1, round(h * scales[i])), max(1, round(w * scales[i]))
        y0, x0 = int(offsets[i, 0] * (h - ch + 1)), int(offsets[i, 1] * (w - cw + 1))
        img = img[y0 : y0 + ch, x0 : x0 + cw]
        if (ch, cw) != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR).reshape(h, w, c)
        if flips[i, 0]:
            img = img[:, ::-1]
        if flips[i, 1]:
            img = img[::-1]
        out[i] = img
    return out


_END = object()


class TrainLoader:
    """Shuffled batches `{"image": float32 [B, H, W, C], "label": int32 [B]}` of a view.

    The batch at step `s` is a pure function of `(seed, s)`: epoch `s // steps_per_epoch`
    uses the permutation `default_rng([seed, epoch])`, augmentation (`augment`: names of
    `AUGMENTATIONS`, True every one) uses `default_rng([seed, epoch, s])`. Drops the
    remainder of each epoch. A background thread keeps `prefetch` batches ready (0: none).
    """

    def __init__(
        self,
        ds: Dataset,
        batch_size: int,
        *,
        seed: int = 0,
        normalize: str = "raw",
        augment: bool | tuple[str, ...] = (),
        prefetch: int = 2,
    ):
        if normalize not in NORMALIZE:
            raise TacMAEError(f"normalize: '{normalize}' is not one of {NORMALIZE}")
        for name, value in (("batch_size", batch_size), ("seed", seed)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise TacMAEError(f"{name}: expected a whole number, got {value!r}")
        if seed < 0:
            raise TacMAEError(f"seed: {seed} is negative")
        if len(ds) == 0 or len(ds) < batch_size:  # an empty subset says so, whatever the size
            raise TacMAEError(
                f"the data subset has {len(ds)} images, fewer than the batch size {batch_size}"
            )
        if batch_size < 1:
            raise TacMAEError(f"batch_size: {batch_size} images; it must be at least 1")
        self.batch_size, self.seed, self.normalize = batch_size, seed, normalize
        self.augment, self.prefetch = augmentation_names(augment), prefetch
        self._frames, self._refs, self._index, self._ref_index = ds._source()
        self._labels = ds.labels
        self.steps_per_epoch = len(ds) // batch_size

    def indices(self, step: int) -> np.ndarray:
        """Row positions (into the view) of the batch at `step`."""
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 0:
            raise TacMAEError(f"step: expected a whole number >= 0, got {step!r}")
        epoch, k = divmod(step, self.steps_per_epoch)
        perm = np.random.default_rng([self.seed, epoch]).permutation(len(self._index))
        return perm[k * self.batch_size : (k + 1) * self.batch_size]

    def batch(self, step: int) -> dict[str, np.ndarray]:
        """The batch at `step`, computed directly."""
        pos = self.indices(step)
        rows = self._index[pos]
        refs = self._refs[self._ref_index[rows]] if self.normalize == "diff" else None
        images = normalize_images(self._frames[rows], refs, self.normalize)
        if self.augment:
            epoch = step // self.steps_per_epoch
            rng = np.random.default_rng([self.seed, epoch, step])
            images = _augment(images, rng, self.augment)
        return {"image": images, "label": self._labels[pos]}

    def iterate(
        self, start_step: int = 0, num_steps: int | None = None
    ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """`(step, batch)` from `start_step`, for `num_steps` steps (None: forever)."""
        end = None if num_steps is None else start_step + num_steps
        if self.prefetch <= 0:
            step = start_step
            while end is None or step < end:
                yield step, self.batch(step)
                step += 1
            return
        yield from self._prefetched(start_step, end)

    def _prefetched(self, start: int, end: int | None):
        q: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()

        def put(item) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.05)
                    return True
                except queue.Full:
                    continue
            return False

        def work():
            step = start
            try:
                while (end is None or step < end) and put((step, self.batch(step))):
                    step += 1
                put(_END)
            except BaseException as e:  # noqa: BLE001 - handed to the consumer
                put(e)

        thread = threading.Thread(target=work, name="tacmae-prefetch", daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if item is _END:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            thread.join(timeout=5)
