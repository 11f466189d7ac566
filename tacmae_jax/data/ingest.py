"""Real tactile recordings -> the data-set format (`tacmae prepare --src DIR --out DIR`).

Four layouts, detected automatically (`layout="auto"`):

* folders: `SRC/<class>/<event>/<frame>.png|jpg`, frames in natural name order;
* videos: `SRC/<class>/<event>.mp4|avi|mkv|...` (`VIDEO_EXT`), read with OpenCV; NumPy array files
  `SRC/<class>/<event>.npy|npz` (`read_array`; an .npz file may hold its own reference);
  folders, videos and array files may be mixed within a class, and grouped in folders below
  it (`SRC/<class>/<session>/<event>/...`; an event is named by its path below its class);
* loose frames: `SRC/<class>/<frame>.png|jpg` (an image-classification layout), each frame a
  touch of its own, an event of one frame; they need a no-contact reference in the class
  folder or in SRC, and their noise floor is measured over the class folder's loose frames
  together (a lone frame in full contact has no untouched field to measure it on);
* gelfabric: the paper's fabric data set, files `F<fabric>_<flat|fold|rand2>_<frame>_<date>.jpg`
  anywhere under SRC; one event per (fabric, date), frames by number, the first as reference;
* or any arrangement with a labels file (`scan_labelled`, `prepare --labels`): `event,class`
  rows naming folders, videos, array files or single images below SRC.

The no-contact reference of a folder or video event is the nearest of: a `reference.png|jpg`
(or `ref`, `background`, `bg`, `no_contact`) in the event's folder, in a group folder above it,
in its class folder (one reference per sensor, shared by the class's events), in SRC itself;
else the event's first frame. Each event records which (`RawEvent.reference`; `prepare`
counts them).

Frames are cropped to the configured aspect, measured for contact against the reference,
selected (adequate/partial) and stored at the configured size. Bad input raises a
`TacMAEError` naming the file, or with `skip_bad` skips that event and records why.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import sys
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from tacmae_jax.config import Config
from tacmae_jax.data.contact import event_contact, evidence_maps, noise_floor, prepare_reference
from tacmae_jax.data.dataset import FORMAT as DATASET_FORMAT
from tacmae_jax.data.dataset import png_problem
from tacmae_jax.data.writer import DatasetWriter, field_window
from tacmae_jax.errors import TacMAEError

IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
REFERENCE_STEMS = ("reference", "ref", "background", "bg", "no_contact", "nocontact")
VIDEO_EXT = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")
ARRAY_EXT = (".npy", ".npz")
RECORDING_EXT = IMAGE_EXT + VIDEO_EXT + ARRAY_EXT  # a file that holds frames
ARRAY_FRAMES = ("frames", "images", "imgs")  # names of an .npz file's frames
ARRAY_REFERENCES = ("reference", "ref", "background", "bg", "f0")  # ... and of its reference
LAYOUTS = ("auto", "folders", "gelfabric")
GELFABRIC = re.compile(
    r"^F(?P<fabric>\d+)_(?P<kind>flat|fold|rand2)_(?P<frame>\d+)_(?P<date>.+)\.jpe?g$", re.I
)
_PLACEMENT = {"flat": "flat", "fold": "fold", "rand2": "random"}
# folders an operating system or archiver adds beside recordings (a zip made on macOS holds a
# `__MACOSX/` tree of `._name` resource forks)
_SYSTEM_DIRS = ("__macosx", "$recycle.bin", "system volume information")


@dataclasses.dataclass
class RawEvent:
    """One recorded press, read on demand: `load() -> (reference, frames, frame_indices)`."""

    class_name: str
    name: str
    placement: str
    source: Path
    load: Callable[[], tuple[np.ndarray, list[np.ndarray], list[int]]]
    reference: str = "first frame"  # where its reference is: event | class | source | first frame
    floor_group: str = ""  # events measured against one noise floor (loose frames of a folder)


def natural_key(name: str) -> tuple[list, str]:
    """Sort key with digit runs compared as numbers: frame2 < frame10. Names it cannot tell
    apart (`Denim` / `denim`, `take1` / `take01`) are ordered by the name itself, so that
    the order never depends on the order they were found in (a set's, run to run)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)], name


# --- reading files ------------------------------------------------------------------------


def jpeg_whole(data: bytes) -> bool:
    """Whether a JPEG file's bytes run from its start (SOI) through every segment and scan
    to an end marker (EOI): segments are skipped by their lengths (an EXIF thumbnail's own
    markers lie inside one), a scan's data runs to the next marker that is not a stuffed
    0xFF00 or a restart. Bytes after the EOI (a camera's trailer) are allowed; a file cut
    short anywhere has no EOI after its last scan."""
    n = len(data)
    if data[:2] != b"\xff\xd8":
        return False
    i = 2
    while i + 2 <= n:
        if data[i] != 0xFF:
            return False
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker == 0xD9:
            return True
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # restart, TEM: no length
            i += 2
            continue
        if i + 4 > n:
            return False
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if length < 2:
            return False
        i += 2 + length
        if marker == 0xDA:  # start of scan: entropy-coded data up to the next real marker
            while True:
                j = data.find(b"\xff", i)
                if j < 0 or j + 1 >= n:
                    return False
                follow = data[j + 1]
                if follow == 0x00 or 0xD0 <= follow <= 0xD7:
                    i = j + 2
                elif follow == 0xFF:
                    i = j + 1
                else:
                    i = j
                    break
    return False


def read_image(path: Path) -> np.ndarray:
    """An image file as RGB `[H, W, 3]`, uint8 or (a 16-bit PNG / TIFF) uint16, a grayscale
    one repeated to three channels; unreadable or truncated files raise. `to_8bit` brings a
    press's 16-bit images to 8 bits."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise TacMAEError(f"{path}: cannot be read ({e.strerror})") from e
    ext = path.suffix.lower()
    if ext in (".jpg", ".jpeg") and not jpeg_whole(data):
        raise TacMAEError(f"{path}: truncated or not a JPEG file")
    if ext == ".png" and (problem := png_problem(data)) is not None:
        raise TacMAEError(f"{path}: {problem}")
    pages = decoded(data, cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH, ext in (".tif", ".tiff"))
    if len(pages) > 1:  # read as its first page, the press's other frames were dropped
        raise TacMAEError(
            f"{path}: a TIFF of {len(pages)} pages; a frame file holds one frame (save a press "
            "as a folder of frames, a video or an array file)"
        )
    img = pages[0] if pages else None
    if img is None:
        raise TacMAEError(f"{path}: cannot be decoded as an image")
    if img.dtype not in (np.uint8, np.uint16):
        raise TacMAEError(f"{path}: {img.dtype} pixels; expected 8- or 16-bit integers")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decoded(data: bytes, flags: int, pages: bool = False) -> list[np.ndarray]:
    """The image an image file's bytes hold (with `pages`, every page of a TIFF), none where it
    cannot be decoded. The decoders' reports of a damaged file (OpenCV's "[ERROR] ..." lines on
    stderr: a BMP cut short, libtiff's TIFF_Error) are silenced: the caller's one line names
    the file."""
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        if pages:
            ok, images = cv2.imdecodemulti(np.frombuffer(data, np.uint8), flags)
            return list(images) if ok else []
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        return [] if img is None else [img]
    except cv2.error:
        return []
    finally:
        log.setLogLevel(level)


SENSOR_DEPTHS = (10, 12, 14, 16)  # the bit depths cameras deliver in 16-bit files


def to_8bit(
    images: list[np.ndarray], where: Path, depth: int | None = None
) -> tuple[list[np.ndarray], int]:
    """One press's images (its reference and frames) as uint8, and the bit depth they held.

    A 16-bit file holds a camera's 10-, 12-, 14- or 16-bit values (12-bit data is 0-4095: a
    plain `>> 8`, OpenCV's conversion, would leave 16 grey levels). Every image is shifted by
    `depth - 8`: the given `depth` (a whole source's, `source_depth`, or the configured
    `data.bit_depth`), else the smallest of those depths that holds the press's largest
    value, so that the differences to the reference keep one scale."""
    kinds = {im.dtype for im in images}
    if kinds == {np.dtype(np.uint8)}:
        return images, 8
    if len(kinds) > 1:
        raise TacMAEError(f"{where}: the press mixes 8-bit and 16-bit images; keep one depth")
    peak = max(int(im.max()) for im in images)
    if depth is None:
        depth = depth_of(peak)
    elif peak >= 2**depth:
        raise TacMAEError(
            f"{where}: holds the value {peak}, beyond {depth}-bit data (data.bit_depth)"
        )
    return [(im >> (depth - 8)).astype(np.uint8) for im in images], depth


def depth_of(peak: int) -> int:
    """The smallest camera bit depth (`SENSOR_DEPTHS`) that holds the value `peak`."""
    return next(d for d in SENSOR_DEPTHS if peak < 2**d)


def read_video(path: Path) -> list[np.ndarray]:
    """All frames of a video as RGB uint8; unreadable, empty or truncated videos raise."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # errors are ours to report
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise TacMAEError(f"{path}: cannot be opened as a video")
        expected = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        frames = []
        while True:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not frames:
        raise TacMAEError(f"{path}: contains no readable frames")
    if len(frames) == 1 and (kind := _image_kind(path)):  # FFmpeg reads an image as a video
        raise TacMAEError(
            f"{path}: is a {kind} image, not a video; give it its image extension to read it "
            "as a frame"
        )
    if expected > 0 and len(frames) < expected - video_count_slack(expected):
        raise TacMAEError(f"{path}: truncated video ({len(frames)} of {expected} frames read)")
    return frames


_IMAGE_MAGIC = {
    b"\x89PNG": "PNG", b"\xff\xd8\xff": "JPEG", b"BM": "BMP", b"II*\x00": "TIFF", b"MM\x00*": "TIFF"
}


def _image_kind(path: Path) -> str | None:
    """The image format a file's first bytes name (`_IMAGE_MAGIC`), else None."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return None
    return next((kind for magic, kind in _IMAGE_MAGIC.items() if head.startswith(magic)), None)


def video_count_slack(expected: int) -> int:
    """Frames a complete video may fall short of its stated count. OpenCV's count is the
    container's where it stores one, else the duration times the mean frame rate: an estimate
    that a variable-rate recording (a USB sensor such as the GelSight Mini, recorded as a
    webcam) can overshoot by a frame or two. A truncated file loses its tail, far more."""
    return max(2, expected // 50)


def _as_rgb(a: np.ndarray, what: str) -> np.ndarray:
    """One image of an array file as `[H, W, 3]` uint8/uint16 (grayscale repeated)."""
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3 or not a.size:
        raise TacMAEError(f"{what}: shape {a.shape}; expected [H, W], [H, W, 1] or [H, W, 3]")
    return np.ascontiguousarray(a)


def _native(a: np.ndarray) -> np.ndarray:
    """An array in this machine's byte order: big-endian uint16 (`>u2`, as MATLAB or a camera
    SDK may save it) is uint16 data."""
    return a if a.dtype.isnative else a.astype(a.dtype.newbyteorder("="))


def read_array(path: Path) -> tuple[list[np.ndarray], np.ndarray | None]:
    """A press stored as a NumPy array file: its frames (RGB `[H, W, 3]`, uint8 or uint16,
    grayscale repeated) and its reference if the file holds one (else None).

    `.npy`: one array `[T, H, W]`, `[T, H, W, 1]` or `[T, H, W, 3]`. `.npz`: the frames are
    the array named `frames`, `images` or `imgs`, or the file's only array; the reference the
    array named `reference`, `ref`, `background`, `bg` or `f0` (taxim's data packs), `[H, W]`
    or `[H, W, C]`. No pickled objects are read."""
    magic = {".npy": (b"\x93NUMPY", "a .npy array file"), ".npz": (b"PK", "a .npz archive")}
    want, what = magic.get(path.suffix.lower(), magic[".npz"])
    try:
        with open(path, "rb") as f:
            head = f.read(len(want))
    except OSError as e:
        raise TacMAEError(f"{path}: cannot be read ({e.strerror or e})") from e
    if head != want:  # else NumPy calls any other file pickled data
        raise TacMAEError(f"{path}: is not {what} (it does not start as NumPy writes one)")
    try:
        if path.suffix.lower() == ".npy":
            arrays = {"frames": np.load(path, allow_pickle=False)}
        else:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
    except Exception as e:  # OSError, ValueError (pickled, truncated), BadZipFile, zlib.error
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise TacMAEError(f"{path}: cannot be read as a NumPy array file ({reason})") from e
    named = [k for k in ARRAY_FRAMES if k in arrays]
    refs = [k for k in ARRAY_REFERENCES if k in arrays]
    for kind, names in (("frames", named), ("a reference", refs)):
        if len(names) > 1:  # which one is meant cannot be told (two reference images: an error)
            raise TacMAEError(f"{path}: holds {kind} under {len(names)} names {names}; keep one")
    if named:
        frames = arrays[named[0]]
    elif len(arrays) - len(refs) == 1:
        frames = next(v for k, v in arrays.items() if k not in refs)
    else:
        raise TacMAEError(
            f"{path}: holds arrays {sorted(arrays)}; name the frames one of {ARRAY_FRAMES}"
        )
    frames = _native(frames)
    if frames.dtype not in (np.uint8, np.uint16):
        what = "not floats: scale them" if frames.dtype.kind == "f" else "convert them"
        raise TacMAEError(
            f"{path}: {frames.dtype} frames; expected uint8 or uint16 pixels (a camera's values, "
            f"{what} to uint8 first)"
        )
    if frames.ndim not in (3, 4) or 0 in frames.shape:
        raise TacMAEError(
            f"{path}: frames of shape {frames.shape}; expected [T, H, W] or [T, H, W, C]"
        )
    if frames.ndim == 3 and frames.shape[-1] in (3, 4):  # frames 3 or 4 px wide: no sensor's
        raise TacMAEError(
            f"{path}: frames of shape {frames.shape} read as {frames.shape[0]} frames "
            f"{frames.shape[-1]} px wide: one {frames.shape[-1]}-channel image? An array file "
            "holds a stack [T, H, W] or [T, H, W, C] (save frames[None] for one frame)"
        )
    images = [_as_rgb(f, f"{path}: frame {i}") for i, f in enumerate(frames)]
    ref = None
    if refs:
        ref = _native(arrays[refs[0]])
        if ref.dtype != frames.dtype:
            raise TacMAEError(f"{path}: reference is {ref.dtype}, frames {frames.dtype}")
        ref = _as_rgb(ref, f"{path}: {refs[0]}")
    return images, ref


def _array_reference(path: Path) -> bool:
    """Whether an .npz file holds a reference (read lazily: only the zip's directory)."""
    if path.suffix.lower() != ".npz":
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return any(k in z.files for k in ARRAY_REFERENCES)
    except Exception:  # reported when the event loads
        return False


def _same_size(images: list[np.ndarray], names: list, where: Path) -> None:
    first = images[0].shape[:2]
    for img, name in zip(images, names, strict=True):
        if img.shape[:2] != first:
            raise TacMAEError(
                f"{where}: frames differ in size ({name} is {img.shape[1]}x{img.shape[0]}, "
                f"{names[0]} is {first[1]}x{first[0]})"
            )


# --- layouts ------------------------------------------------------------------------------


def is_recording(p: Path) -> bool:
    """Whether a file or folder can hold recordings: not hidden (`.DS_Store`, the `._frame.png`
    resource forks macOS writes beside every file on a foreign disk, `.git`) and not a folder an
    operating system adds (`__MACOSX`, `$RECYCLE.BIN`, ...)."""
    return not p.name.startswith(".") and p.name.lower() not in _SYSTEM_DIRS


def _images_in(folder: Path) -> list[Path]:
    files = [
        p
        for p in folder.iterdir()
        if is_recording(p) and p.is_file() and p.suffix.lower() in IMAGE_EXT
    ]
    return sorted(files, key=lambda p: natural_key(p.name))


def is_reference(p: Path) -> bool:
    return p.stem.lower() in REFERENCE_STEMS


def find_reference(folder: Path) -> Path | None:
    """The no-contact reference image directly in `folder` (`REFERENCE_STEMS`), or None; two
    of them are an error (which one is meant cannot be told)."""
    return _reference_among(_images_in(folder), folder)


def _reference_among(files: list[Path], folder: Path) -> Path | None:
    refs = [p for p in files if is_reference(p)]
    if len(refs) > 1:
        names = ", ".join(p.name for p in refs)
        raise TacMAEError(f"{folder}: more than one reference image ({names}); keep one")
    return refs[0] if refs else None


def _with_reference(
    reference: Path | np.ndarray | None,
    frames: list[np.ndarray],
    names: list[str],
    where: Path,
    what: str,
) -> tuple[np.ndarray, list[np.ndarray], list[int]]:
    """(reference, frames, frame indices): the given reference (an image file, or an array
    the event's own file held) if any, else the first frame."""
    if reference is not None:
        if not frames:
            raise TacMAEError(f"{where}: event has a reference but no frames")
        if isinstance(reference, np.ndarray):
            ref, name = reference, "its reference"
        else:
            ref, name = read_image(reference), str(reference)
        _same_size([ref, *frames], [name, *names], where)
        return ref, frames, list(range(len(frames)))
    if len(frames) < 2:
        raise TacMAEError(
            f"{where}: event has no usable reference ({what}; add reference.png to the event, "
            "its class folder or the source folder)"
        )
    _same_size(frames, names, where)
    return frames[0], frames[1:], list(range(1, len(frames)))


def _folder_loader(folder: Path, shared: Path | None):
    def load():
        files = _images_in(folder)
        own = _reference_among(files, folder)
        frames = [p for p in files if not is_reference(p)]
        images = [read_image(p) for p in frames]
        what = "a single frame" if frames else "no frames"
        return _with_reference(own or shared, images, [p.name for p in frames], folder, what)

    return load


def _frame_loader(path: Path, shared: Path):
    def load():
        return _with_reference(shared, [read_image(path)], [path.name], path, "a loose frame")

    return load


def _array_loader(path: Path, shared: Path | None):
    def load():
        frames, own = read_array(path)
        names = [f"frame {i}" for i in range(len(frames))]
        return _with_reference(
            shared if own is None else own, frames, names, path, "a single frame"
        )

    return load


def _video_loader(path: Path, shared: Path | None):
    def load():
        frames = read_video(path)
        names = [f"frame {i}" for i in range(len(frames))]
        return _with_reference(shared, frames, names, path, "a single frame")

    return load


def _outside_classes(src: Path, src_ref: Path | None, skipped: list | None) -> None:
    """Files directly in SRC, beside its class folders, whose class cannot be told. A video or
    array file is a recording left out: an error (`skipped`: noted). An image other than the
    reference may be a picture of the set-up or a `--preview` written there: left out, with
    a note naming it."""
    files = sorted(
        (p for p in src.iterdir() if is_recording(p) and p.is_file() and p != src_ref),
        key=lambda p: natural_key(p.name),
    )
    for p in files:
        if p.suffix.lower() in VIDEO_EXT + ARRAY_EXT:
            _bad(
                f"{p}: a recording directly in the source folder, outside any class folder: its "
                f"class cannot be told; move it into {src}/<class>/ (or name it in --labels)",
                p,
                skipped,
            )
    images = [p.name for p in files if p.suffix.lower() in IMAGE_EXT]
    if images:
        shown = ", ".join(images[:3]) + (f" and {len(images) - 3} more" if len(images) > 3 else "")
        print(f"tacmae: note: {src}: {len(images)} image(s) directly in the source folder, outside "
              f"any class folder, left out ({shown}); a frame belongs in {src}/<class>/",
              file=sys.stderr)


def scan_folders(src: Path, skipped: list | None = None) -> list[RawEvent]:
    """Events of the folder/video layout, class folders in natural order."""
    classes = sorted(
        (p for p in src.iterdir() if is_recording(p) and p.is_dir()),
        key=lambda p: natural_key(p.name),
    )
    if not classes:
        raise TacMAEError(f"{src}: empty source (no class folders and no GelFabric frames)")
    src_ref = find_reference(src)
    _outside_classes(src, src_ref, skipped)
    events = []
    seen = {os.path.realpath(src): src}
    for cdir in classes:
        _once(cdir, seen)
        files = _images_in(cdir)  # its reference and its loose frames, listed once
        class_ref = _reference_among(files, cdir)
        shared, level = (class_ref, "class") if class_ref else (src_ref, "source")
        found = _events_below(cdir, cdir, shared, level, seen, skipped)
        loose = [p for p in files if not is_reference(p)]
        if loose and shared is None:
            _bad(
                f"{cdir}: {len(loose)} frames lie directly in the class folder and there is no "
                f"no-contact reference for them (add reference.png to {cdir} or to {src}, or "
                "put each press's frames in a folder of its own)",
                cdir,
                skipped,
            )
        elif loose:
            group = str(cdir)
            found += [
                RawEvent(
                    cdir.name, p.stem, "", p, _frame_loader(p, shared), level, floor_group=group
                )
                for p in loose
            ]
        if not found and not loose:
            _bad(
                f"{cdir}: class folder contains no events (sub-folders of frames, videos or "
                "frames beside a reference)",
                cdir,
                skipped,
            )
        events += found
    return events


def _holds_events(folder: Path) -> bool:
    """Whether a folder is a group of events (a session, a sensor, a day) rather than an event:
    it holds no frames of its own, but folders, videos or array files."""
    entries = [e for e in folder.iterdir() if is_recording(e)]
    if any(e.is_file() and e.suffix.lower() in IMAGE_EXT and not is_reference(e) for e in entries):
        return False
    return any(e.is_dir() or e.suffix.lower() in VIDEO_EXT + ARRAY_EXT for e in entries)


def _nested_recordings(event_dir: Path) -> list[Path]:
    """The folders inside an event's folder that hold recordings (frames, videos, arrays),
    at any depth below them."""
    return [
        sub
        for sub in sorted(event_dir.iterdir(), key=lambda p: natural_key(p.name))
        if is_recording(sub)
        and sub.is_dir()
        and any(p.suffix.lower() in RECORDING_EXT for p in _files_under(sub))
    ]


def _dangling_links(src: Path, skipped: list | None) -> None:
    """Every link below `src` whose target is gone (an unmounted disk, a moved folder) and that
    names a recording (an image, video or array file, or a folder: no suffix): an error naming
    it (`skipped`: each noted), since the recordings behind it would be left out without a
    word. A link to a notes file is no recording."""
    seen = set()
    for root, dirs, files in os.walk(src, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:  # a link to a folder walked already, or above it (a loop: `_once`)
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = [d for d in dirs if is_recording(Path(d))]
        for name in sorted(dirs + files):
            p = Path(root) / name
            if (
                is_recording(p)
                and p.is_symlink()
                and not p.exists()
                and (p.suffix == "" or p.suffix.lower() in RECORDING_EXT)
            ):  # a frame, a video, an array file or (no suffix) a folder: a recording lost
                _bad(
                    f"{p}: a link to {os.readlink(p)}, which does not exist (a disk not "
                    "mounted, a folder moved): its recordings cannot be read; restore the "
                    "target or remove the link",
                    p,
                    skipped,
                )


def _recording_event(
    cls: str, name: str, path: Path, shared: Path | None, level: str
) -> RawEvent | None:
    """The event of a folder of frames, a video or an array file (None for anything else),
    named `name`, its reference its own (a folder's or an array file's), else `shared` (found
    at `level`), else its first frame."""
    ext = path.suffix.lower()
    if path.is_dir():
        own, load = _quiet_ref(path) is not None, _folder_loader(path, shared)
    elif ext in VIDEO_EXT:
        own, load = False, _video_loader(path, shared)
    elif ext in ARRAY_EXT:
        own, load = _array_reference(path), _array_loader(path, shared)
    else:
        return None
    where = "event" if own else (level if shared else "first frame")
    return RawEvent(cls, name, "", path, load, where)


def _is_data_set(folder: Path) -> bool:
    """Whether `folder` holds a tacmae data set: a `dataset.json` of that format (a recording
    tool may write a file of that name too)."""
    try:
        info = json.loads((folder / "dataset.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(info, dict) and info.get("format") == DATASET_FORMAT


def _once(entry: Path, seen: dict[str, Path]) -> None:
    """Note that `entry` is read; a second path to one recording or folder (a link, or a link
    to a folder above it: a loop) is an error naming both."""
    if entry.is_dir() and _is_data_set(entry):
        raise TacMAEError(
            f"{entry}: a prepared tacmae data set (dataset.json) inside the source: move it out "
            "(prepare reads recordings, not data sets)"
        )
    real = os.path.realpath(entry)
    if real in seen:
        raise TacMAEError(
            f"{entry}: the same recording or folder as {seen[real]} (a link): the source would "
            "read it twice; remove the link"
        )
    seen[real] = entry


def _events_below(
    cdir: Path,
    folder: Path,
    shared: Path | None,
    level: str,
    seen: dict[str, Path],
    skipped: list | None = None,
) -> list[RawEvent]:
    """The events in `folder` (the class folder or a group below it): folders of frames,
    videos and array files. A folder of groups is searched in turn, its reference (if any)
    shared by the events below it; an event is named by its path below the class folder.
    `seen`: the real paths read so far (`_once`). A folder of recordings inside an event's
    folder is an error (`skipped`: noted and left out), since an event reads its own
    frames only: a second take saved inside the first would be lost without a word."""
    found = []
    for entry in sorted(folder.iterdir(), key=lambda p: natural_key(p.name)):
        if not is_recording(entry):
            continue
        if entry.is_dir() or entry.suffix.lower() in VIDEO_EXT + ARRAY_EXT:
            _once(entry, seen)
        if entry.is_dir() and _holds_events(entry):
            group_ref = _quiet_ref(entry)
            level_below = "group" if group_ref else level
            found += _events_below(cdir, entry, group_ref or shared, level_below, seen, skipped)
            continue
        if entry.is_dir():
            for sub in _nested_recordings(entry):
                _bad(
                    f"{sub}: a folder of recordings inside the event folder {entry} (which holds "
                    "frames of its own): an event reads its own frames only; move it beside "
                    f"{entry.name} to make it an event of its own, or out of the source",
                    sub,
                    skipped,
                )
        stack = entry.suffix.lower() in VIDEO_EXT + ARRAY_EXT
        if stack and entry.is_file() and is_reference(entry):  # not an image: read as a press
            _bad(
                f"{entry}: a video or array file named as a no-contact reference: a reference is "
                f"an image ({entry.stem}.png); save one frame of it as that, or rename it if it "
                "is a press",
                entry,
                skipped,
            )
            continue
        name = entry.relative_to(cdir).as_posix()
        name = name if entry.is_dir() else name.removesuffix(entry.suffix)
        ev = _recording_event(cdir.name, name, entry, shared, level)
        if ev is not None:
            found.append(ev)
    return found


def _quiet_ref(folder: Path) -> Path | None:
    """`find_reference` for the scan's bookkeeping; an ambiguous event folder is reported
    when its event loads (and, with `skip_bad`, skipped alone)."""
    try:
        return find_reference(folder)
    except TacMAEError:
        return None


def _gelfabric_loader(items: list[tuple[int, Path]], where: Path):
    def load():
        items.sort()
        numbers = [n for n, _ in items]
        if len(set(numbers)) != len(numbers):
            raise TacMAEError(f"{where}: event repeats a frame number")
        if len(items) < 2:
            raise TacMAEError(f"{where}: event has no usable reference (a single frame)")
        images = [read_image(p) for _, p in items]
        _same_size(images, [p.name for _, p in items], where)
        return images[0], images[1:], numbers[1:]

    return load


def scan_gelfabric(src: Path, skipped: list | None = None) -> list[RawEvent]:
    """Events of the GelFabric naming, one per (fabric, date)."""
    groups: dict[tuple[int, str], list[tuple[int, Path, str]]] = defaultdict(list)
    for p in _files_under(src):
        m = GELFABRIC.match(p.name)
        if m:
            key = (int(m["fabric"]), m["date"])
            groups[key].append((int(m["frame"]), p, _PLACEMENT[m["kind"].lower()]))
    if not groups:
        raise TacMAEError(f"{src}: no files named F<fabric>_<flat|fold|rand2>_<frame>_<date>.jpg")
    events = []
    for (fabric, date), items in sorted(groups.items()):
        where = items[0][1].parent / f"F{fabric}_*_{date}"
        kinds = sorted({k for _, _, k in items})
        if len(kinds) > 1:
            _bad(
                f"{where}: one event (fabric {fabric}, date {date}) mixes placements {kinds}",
                where,
                skipped,
            )
            continue
        pairs = [(n, p) for n, p, _ in items]
        events.append(
            RawEvent(
                f"F{fabric}", f"F{fabric}_{date}", kinds[0], where, _gelfabric_loader(pairs, where)
            )
        )
    return events


def _bad(message: str, where: Path, skipped: list | None) -> None:
    if skipped is None:
        raise TacMAEError(message)
    skipped.append({"source": str(where), "reason": message})


def detect_layout(src: Path) -> str:
    """'gelfabric' if most frames under SRC follow that naming, else 'folders'. Where both
    kinds are present the other kind is left out, and a note on stderr names one of them
    (`--layout` chooses)."""
    named, other = [], []
    for p in _files_under(src):
        if p.suffix.lower() in RECORDING_EXT and not is_reference(p):
            (named if GELFABRIC.match(p.name) else other).append(p)
    layout = "gelfabric" if len(named) > len(other) else "folders"
    if named and other:
        how = (
            f"{len(other)} others left out (e.g. {other[0].relative_to(src)})"
            if layout == "gelfabric"
            else f"those {len(named)} are frames of their folders (e.g. "
            f"{named[0].relative_to(src)})"
        )
        print(
            f"tacmae: note: {src}: {len(named)} GelFabric-named frames and {len(other)} other "
            f"recordings, read as the {layout} layout: {how}; --layout chooses",
            file=sys.stderr,
        )
    return layout


def _files_under(src: Path):
    """Every recording file below `src` (`is_recording`: hidden and system entries, and all
    below them, left out)."""
    seen = set()
    for root, dirs, files in os.walk(src, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:  # a link to a folder already walked (or above it: a loop)
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = sorted(d for d in dirs if is_recording(Path(d)))
        for name in sorted(files):
            if is_recording(Path(name)):
                yield Path(root) / name


# Column names a labels file may give (the first of each is the documented one).
_LABEL_COLUMNS = {
    "event": ("event", "path", "file", "folder", "video", "recording", "name"),
    "class": ("class", "label", "class_name", "material", "category", "object"),
}


def read_csv(path: Path, what: str) -> list[tuple[int, list[str]]]:
    """A CSV file's rows with their line numbers, blank lines left out (a BOM too); an
    unreadable or empty file, or one holding NUL bytes, raises, naming `what` it should hold."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            rows = [(reader.line_num, r) for r in reader if any(c.strip() for c in r)]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise TacMAEError(f"{path}: cannot be read ({e})") from e
    if not rows:
        raise TacMAEError(f"{path}: holds no {what}")
    for line, r in rows:  # what a crash leaves of a file: its last blocks zeroed
        if any("\0" in c for c in r):
            raise TacMAEError(f"{path}:{line}: holds NUL bytes (a file zeroed or cut by a "
                              "crash or a disk fault, or not text)")
    return rows


def header_columns(row: list[str], aliases: dict[str, tuple[str, ...]]) -> dict[str, int | None]:
    """Which column of a header row holds each field: the first of its `aliases` the row
    names (case and spaces ignored), else None."""
    head = [c.strip().lower() for c in row]
    return {
        k: next((head.index(a) for a in names if a in head), None) for k, names in aliases.items()
    }


def read_labels(path: Path) -> list[tuple[int, str, str]]:
    """`(line, event path, class)` rows of a labels file: CSV with a header naming `event`
    and `class` (or `path` / `file` / `folder`, `label` / `material` / ...), or no header and
    those two columns in that order; blank lines left out."""
    rows = read_csv(path, "labels")
    cols = header_columns(rows[0][1], _LABEL_COLUMNS)
    if all(v is not None for v in cols.values()):
        rows = rows[1:]
        if not rows:
            raise TacMAEError(f"{path}: holds no labels (a header only)")
    elif any(v is not None for v in cols.values()):
        raise TacMAEError(
            f"{path}:{rows[0][0]}: a header needs an event column ({_LABEL_COLUMNS['event'][0]}, "
            f"path, file, ...) and a class column ({_LABEL_COLUMNS['class'][0]}, label, ...)"
        )
    else:
        cols = {"event": 0, "class": 1}
    out, seen = [], {}
    for line, r in rows:
        if len(r) <= max(cols.values()):
            raise TacMAEError(f"{path}:{line}: expected an event and a class, got {r}")
        event, cls = r[cols["event"]].strip(), r[cols["class"]].strip()
        if not event or not cls:
            raise TacMAEError(f"{path}:{line}: an empty event or class")
        event = event.replace("\\", "/") if "\\" in event and "/" not in event else event
        if event in seen:  # other spellings of one path: `scan_labelled`, by the real path
            raise TacMAEError(f"{path}:{line}: {event} is labelled again (line {seen[event]})")
        seen[event] = line
        out.append((line, event, cls))
    return out


def _nearest_reference(folder: Path, src: Path) -> tuple[Path | None, str]:
    """The reference nearest `folder` among it and its parents up to `src`, and its level."""
    for d in [folder, *folder.parents]:
        ref = find_reference(d)
        if ref is not None:
            return ref, "source" if d == src else "group"
        if d == src:
            break
    return None, "source"


def scan_labelled(src: Path, labels: Path, skipped: list | None = None) -> list[RawEvent]:
    """Events named by a labels file (`read_labels`): each row a path below `src` (a folder of
    frames, a video, an array file, or one image: an event of one frame) and its class. The
    reference is the nearest, as in the folder layout: the event's own, one in a folder above
    it, one in `src`; recordings under `src` that no row names are not read."""
    events = []
    src_abs = src.resolve()
    named: dict[Path, int] = {}  # resolved path -> line: one recording named twice (a link)
    rows = read_labels(labels)
    labelled = {(src / rel).resolve() for _, rel, _ in rows}
    for line, rel, cls in rows:
        path = src / rel
        where = f"{labels}:{line}"
        if not path.exists():
            _bad(f"{where}: {path} does not exist", path, skipped)
            continue
        real = path.resolve()
        if not real.is_relative_to(src_abs):
            _bad(f"{where}: {rel} lies outside {src}", path, skipped)
            continue
        if real in named:
            raise TacMAEError(
                f"{where}: {rel} is labelled again (line {named[real]}): the same recording, "
                "by another spelling of its path or a link"
            )
        named[real] = line
        if path.is_dir():  # what a labelled folder holds is read as a folder event's is
            _dangling_links(path, skipped)
            for sub in _nested_recordings(path):
                if sub.resolve() in labelled:  # an event of its own row
                    continue
                _bad(f"{where}: {sub} is a folder of recordings inside the labelled event {rel}: "
                     "an event reads its own frames only; label it on a row of its own", sub,
                     skipped)
        name = Path(rel).as_posix().removesuffix(path.suffix if path.is_file() else "")
        shared, level = _nearest_reference(path.parent, src)
        ev = _recording_event(cls, name, path, shared, level)
        if ev is not None:
            events.append(ev)
        elif path.suffix.lower() in IMAGE_EXT and shared is not None:
            events.append(
                RawEvent(cls, name, "", path, _frame_loader(path, shared), level,
                         floor_group=str(path.parent))
            )
        elif path.suffix.lower() in IMAGE_EXT:
            _bad(f"{where}: {rel} is a single frame and has no no-contact reference beside it or "
                 f"above it (add reference.png to its folder or to {src})", path, skipped)
        else:
            _bad(f"{where}: {rel} is not a folder of frames, a video, an array file or an "
                 "image", path, skipped)
    return events


def scan(
    src: str | Path,
    layout: str = "auto",
    skipped: list | None = None,
    labels: str | Path | None = None,
) -> list[RawEvent]:
    """All events under `src` (not yet read). `skipped`: collect instead of raising.
    `labels`: a labels file naming the events and their classes (`scan_labelled`) instead of
    class folders."""
    src = Path(src)
    if not src.is_dir():
        raise TacMAEError(f"{src}: source folder does not exist")
    if layout not in LAYOUTS:
        raise TacMAEError(f"layout '{layout}' is not one of {LAYOUTS}")
    if labels is not None:
        if not Path(labels).is_file():
            raise TacMAEError(f"{labels}: labels file does not exist")
        return scan_labelled(src, Path(labels), skipped)
    _dangling_links(src, skipped)
    if layout == "auto":
        layout = detect_layout(src)
    return scan_gelfabric(src, skipped) if layout == "gelfabric" else scan_folders(src, skipped)


# --- prepare ------------------------------------------------------------------------------


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "event"


def _event_ids(events: list[RawEvent], layout_gelfabric: bool) -> list[str]:
    ids, seen = [], set()
    for ev in events:
        base = _safe(ev.name if layout_gelfabric else f"{ev.class_name}__{ev.name}")
        eid, k = base, 1
        while eid in seen:
            k += 1
            eid = f"{base}_{k}"
        seen.add(eid)
        ids.append(eid)
    return ids


def source_depth(events: list[RawEvent], cfg: Config, progress: bool = False) -> int | None:
    """The bit depth of a source's 16-bit images, one for all its presses: the configured
    `data.bit_depth`, else the smallest camera depth that holds the largest value of any of
    them (a dim press of a 12-bit camera holds 12-bit data too, and must be scaled as its
    bright ones are). None when the first event that loads holds 8-bit images (no second
    pass is made). Events that do not load are left to `prepare` to report."""
    if cfg.data.bit_depth:
        return cfg.data.bit_depth

    def wide(ev: RawEvent) -> list[np.ndarray] | None:
        try:
            ref, frames, _ = ev.load()
        except TacMAEError:
            return None
        return [im for im in (ref, *frames) if im.dtype == np.uint16]

    rest = iter(events)
    first = next((w for w in map(wide, rest) if w is not None), None)
    if not first:
        return None
    peak = max(int(im.max()) for im in first)
    for ev in tqdm(list(rest), desc="bit depth", unit="event", disable=not progress):
        peak = max([peak, *(int(im.max()) for im in wide(ev) or [])])
    return depth_of(peak)


def _load_field(
    ev: RawEvent, cfg: Config, depth: int | None = None
) -> tuple[np.ndarray, list, list[int], int]:
    """An event's reference and frames as uint8 (`to_8bit` at `depth`), cropped to the field;
    and the bit depth they held."""
    ref, frames, indices = ev.load()
    (ref, *frames), depth = to_8bit([ref, *frames], ev.source, depth)
    window = field_window(ref.shape[:2], cfg.data.image_size, cfg.data.fit)
    return ref[window], [f[window] for f in frames], indices, depth


def group_floors(
    events: list[RawEvent], cfg: Config, depth: int | None = None, progress: bool = False
) -> dict[str, float]:
    """The noise floor of each `floor_group`: the lowest of its frames' (`noise_floor`), as a
    press's is the lowest of its frames'. A frame that does not load is left out here (the
    event is reported, or skipped, when it is stored)."""
    ccfg = cfg.data.contact
    floors: dict[str, float] = {}
    loose = [ev for ev in events if ev.floor_group]
    for ev in tqdm(loose, desc="noise floor", unit="frame", disable=not progress or not loose):
        try:
            ref, frames, _, _ = _load_field(ev, cfg, depth)
            reference = prepare_reference(ref)
            for f in frames:
                floor = noise_floor(evidence_maps(f, reference, ccfg)[0], ccfg)
                floors[ev.floor_group] = min(floors.get(ev.floor_group, floor), floor)
        except TacMAEError:
            continue
    return floors


def _store_event(
    w: DatasetWriter,
    cfg: Config,
    eid: str,
    label: int,
    ev: RawEvent,
    floor: float | None = None,
    depth: int | None = None,
) -> tuple[list[float], int]:
    """Measure and write one event: its detected contact fractions and the bit depth its
    images held (`to_8bit` at the source's `depth`). `floor`: its group's noise floor
    (`group_floors`), else the event's own."""
    ref, frames, indices, depth = _load_field(ev, cfg, depth)
    try:
        fractions, found = event_contact(frames, ref, cfg.data.contact, floor)
    except TacMAEError as e:
        raise TacMAEError(f"{ev.source}: {e}") from e
    w.add_event(
        eid, label, ev.placement, ref, frames, fractions, frame_indices=indices, contact_masks=found
    )
    return fractions, depth


HIST_EDGES = (0.0, 0.01, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.75, 1.0001)


def contact_summary(fractions: dict[str, list[float]], cfg: Config) -> dict:
    """Per class: a histogram of detected contact fractions (`HIST_EDGES`) and how many
    frames fell below, inside, between and above the partial and adequate bands."""
    sel = cfg.data.select
    out = {}
    for name, fr in fractions.items():
        f = np.asarray(fr, float)
        out[name] = {
            "frames": int(f.size),
            "histogram": np.histogram(f, bins=HIST_EDGES)[0].tolist(),
            "below_partial": int((f < sel.partial_min).sum()),
            "partial": int(((f >= sel.partial_min) & (f <= sel.partial_max)).sum()),
            "between": int(((f > sel.partial_max) & (f <= sel.adequate_min)).sum()),
            "adequate": int((f > sel.adequate_min).sum()),
        }
    return out


def summary_lines(summary: dict, cfg: Config) -> list[str]:
    """The contact summary as text: one header, one line per class."""
    sel = cfg.data.select
    edges = [f"{100 * e:.0f}" for e in HIST_EDGES[:-1]] + ["100"]
    bins = " ".join(f"{a}-{b}%" for a, b in zip(edges[:-1], edges[1:], strict=True))
    lines = [
        f"detected contact per class: frames below partial (<{100 * sel.partial_min:.0f}%) / "
        f"partial / between / adequate (>{100 * sel.adequate_min:.0f}%); histogram {bins}"
    ]
    for name, c in summary.items():
        hist = " ".join(str(n) for n in c["histogram"])
        lines.append(
            f"  {name}: {c['frames']} frames, {c['below_partial']} / {c['partial']} / "
            f"{c['between']} / {c['adequate']}; [{hist}]"
        )
    return lines


def reference_counts(events: list[RawEvent]) -> dict[str, int]:
    """How many events take their reference from their own folder, their class folder, the
    source folder, or their first frame."""
    counts = {k: 0 for k in ("event", "group", "class", "source", "first frame")}
    for ev in events:
        counts[ev.reference] += 1
    return counts


def reference_line(counts: dict[str, int]) -> str:
    """The reference counts as one line of `prepare`'s output."""
    words = {
        "event": "their own folder's",
        "group": "their group folder's",
        "class": "their class folder's",
        "source": "the source folder's",
        "first frame": "their first frame as",
    }
    parts = [f"{n} {words[k]}" for k, n in counts.items() if n]
    return "no-contact reference: " + ", ".join(parts)


def loose_line(n: int) -> str | None:
    """The loose frames as one line of `prepare`'s output (None when there are none)."""
    if not n:
        return None
    return (
        f"{n} loose frames (single frames, not in a press's folder): each an event of one "
        "frame, measured on the noise floor of its folder's frames together"
    )


def depth_counts(depths: list[int]) -> dict[str, int]:
    """How many events held 8-bit images, and how many 16-bit files of each sensor depth."""
    return {str(d): n for d, n in sorted(Counter(depths).items())}


def depth_line(counts: dict[str, int]) -> str | None:
    """The 16-bit events as one line of `prepare`'s output (None when every event is 8-bit)."""
    wide = {d: n for d, n in counts.items() if d != "8"}
    if not wide:
        return None
    parts = ", ".join(f"{n} as {d}-bit data" for d, n in wide.items())
    return f"16-bit images, scaled to 8 bits by one shift for the source: {parts}"


def no_frame_kept(fractions: list[float], cfg: Config) -> str:
    """One sentence naming the likely cause when no frame reaches either band."""
    sel = cfg.data.select
    f = np.asarray(fractions, float)
    if f.size and f.max() < 0.01:
        return (
            f"all {f.size} frames detect under 1% contact: check the reference frame (a "
            "no-contact frame of the same sensor) or calibrate the detector "
            "(tacmae calibrate-contact)"
        )
    return (
        f"no frame detects partial ({100 * sel.partial_min:.0f}-{100 * sel.partial_max:.0f}%) "
        f"or adequate (>{100 * sel.adequate_min:.0f}%) contact (detected "
        f"{100 * f.min():.1f}-{100 * f.max():.1f}%): calibrate the detector "
        "(tacmae calibrate-contact) or change data.select"
    )


def _note_case_twins(src: Path, classes: list[str]) -> None:
    """One line on stderr for class names that differ only in case (`silk`, `Silk`: a typo in
    a labels file, or folders made on two systems); they stay two classes, as named."""
    twins: dict[str, list[str]] = defaultdict(list)
    for c in classes:
        twins[c.casefold()].append(c)
    groups = [g for g in twins.values() if len(g) > 1]
    if groups:
        shown = "; ".join(", ".join(repr(c) for c in g) for g in groups)
        print(f"tacmae: note: {src}: class names that differ only in case ({shown}) stay "
              "separate classes; rename them if they are one", file=sys.stderr)


def prepare(
    cfg: Config,
    src: str | Path,
    out_dir: str | Path,
    *,
    progress: bool = True,
    skip_bad: bool = False,
    layout: str = "auto",
    overwrite: bool = False,
    labels: str | Path | None = None,
) -> Path:
    """Ingest real recordings under `src` into a data set at `out_dir` (written atomically);
    `labels`: a labels file naming the events and their classes (`scan_labelled`)."""
    src_abs, out_abs = Path(src).resolve(), Path(out_dir).resolve()
    if out_abs == src_abs or out_abs.is_relative_to(src_abs):
        raise TacMAEError(
            f"{out_dir}: lies inside the source {src}: a later run would read the data set as "
            "recordings; write it outside the source"
        )
    if _is_data_set(Path(src)):
        raise TacMAEError(
            f"{src}: is a prepared tacmae data set (dataset.json), not recordings: train on it "
            "with --data"
        )
    skipped: list | None = [] if skip_bad else None
    events = scan(src, layout, skipped, labels)
    classes = sorted({ev.class_name for ev in events}, key=natural_key)
    if not events:
        raise TacMAEError(f"{src}: no usable events")
    _note_case_twins(src, classes)
    label = {c: i for i, c in enumerate(classes)}
    ids = _event_ids(events, all(ev.placement for ev in events))
    extra = {"src": str(Path(src).resolve())}
    with DatasetWriter(
        out_dir, cfg, source="prepare", class_names=classes, overwrite=overwrite, extra=extra
    ) as w:
        used: list[RawEvent] = []
        depths: list[int] = []
        fractions: dict[str, list[float]] = {c: [] for c in classes}
        depth = source_depth(events, cfg, progress)
        floors = group_floors(events, cfg, depth, progress)
        for eid, ev in tqdm(
            list(zip(ids, events, strict=True)), desc="prepare", unit="event", disable=not progress
        ):
            try:
                floor = floors.get(ev.floor_group)
                found, held = _store_event(w, cfg, eid, label[ev.class_name], ev, floor, depth)
                fractions[ev.class_name] += found
                used.append(ev)
                depths.append(held)
            except TacMAEError as e:
                if skipped is None:
                    raise
                skipped.append({"source": str(ev.source), "reason": str(e)})
        if not used:
            raise TacMAEError(f"{src}: no usable events (all {len(events)} were bad)")
        if not w.rows:
            every = [f for fr in fractions.values() for f in fr]
            raise TacMAEError(f"{src}: no frame kept; {no_frame_kept(every, cfg)}")
        w.extra["skipped"] = skipped or []
        w.extra["references"] = reference_counts(used)
        w.extra["bit_depths"] = depth_counts(depths)
        w.extra["loose_frames"] = sum(1 for ev in used if ev.floor_group)
        w.extra["contact_summary"] = contact_summary(fractions, cfg)
        return w.commit()
