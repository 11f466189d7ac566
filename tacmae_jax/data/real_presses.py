"""Real GelSight frames with labelled contact: the calibration presses that ship with taxim.

taxim fitted each sensor's optical model on real recordings, and its calibration folder keeps
them (`taxim/calib/<sensor>/dataPack.npz`): one no-contact frame of the sensor (`f0`), a
calibration ball pressed at many places of the field (`imgs`, 480x640, stored BGR as OpenCV
reads them) and the contact circle annotated on each press (`touch_center` x, y and
`touch_radius`, pixels). These are the frames every GelSight user records to calibrate a
sensor, so they are what the contact detector has to hold on: the domed GelSight (48 presses,
contact 3.5-4.3% of the field, shaded as a bright ring at the contact's edge) and the flat
GelSight Mini (24 presses, 1.3-3.3%, shaded as a blob that fades out through the edge).

    presses = real_presses.load("gelsight_mini")
    masks = presses.masks()                       # bool [N, 480, 640], the annotated disks
    real_presses.write_calibration_folder("cal", presses, presses.halves()[0])
    # tacmae calibrate-contact --src cal --out contact.json

`halves` splits a sensor's presses in two interleaved halves (even / odd index), one to
calibrate on and one held out, so a calibrated figure is never read on its own presses.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import cv2
import numpy as np

from tacmae_jax.errors import TacMAEError

SENSORS = ("gelsight", "gelsight_mini")


@dataclasses.dataclass(frozen=True)
class RealPresses:
    """One sensor's labelled presses: RGB uint8 `frames [N, H, W, 3]`, its no-contact
    `reference [H, W, 3]` and the annotated contact `circles [N, 3]` (x, y, r in pixels)."""

    sensor: str
    frames: np.ndarray
    reference: np.ndarray
    circles: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    def masks(self) -> np.ndarray:
        """The annotated contact disks, bool `[N, H, W]`."""
        h, w = self.reference.shape[:2]
        ys, xs = np.mgrid[0:h, 0:w]
        x, y, r = (self.circles[:, k, None, None] for k in range(3))
        return (xs - x) ** 2 + (ys - y) ** 2 <= r**2

    def halves(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the even and of the odd presses: one half to calibrate on, one held out
        (interleaved, so both halves span the whole recording)."""
        idx = np.arange(len(self))
        return idx[0::2], idx[1::2]


def calib_dir(sensor: str) -> Path:
    """taxim's calibration folder of `sensor`."""
    if sensor not in SENSORS:
        raise TacMAEError(f"sensor '{sensor}' is not one of {', '.join(SENSORS)}")
    from taxim.calibration import CALIB_ROOT

    return Path(CALIB_ROOT) / sensor


def load(sensor: str) -> RealPresses:
    """The real calibration presses of `sensor` (one of `SENSORS`) from the installed taxim."""
    path = calib_dir(sensor) / "dataPack.npz"
    if not path.is_file():
        raise TacMAEError(f"{path}: not found (taxim without its calibration data?)")
    with np.load(path, allow_pickle=False) as pack:
        missing = {"f0", "imgs", "touch_center", "touch_radius"} - set(pack.files)
        if missing:
            raise TacMAEError(f"{path}: no {', '.join(sorted(missing))} in the data pack")
        bgr, ref = np.asarray(pack["imgs"]), np.asarray(pack["f0"])
        centre = np.asarray(pack["touch_center"], np.float64)
        radius = np.asarray(pack["touch_radius"], np.float64)
    frames = np.ascontiguousarray(bgr[..., ::-1])
    reference = np.ascontiguousarray(ref[..., ::-1])
    circles = np.concatenate([centre.reshape(-1, 2), radius.reshape(-1, 1)], axis=1)
    return RealPresses(sensor, frames, reference, circles)


def write_calibration_folder(
    out: str | Path, presses: RealPresses, indices: np.ndarray | None = None
) -> Path:
    """A calibration folder of `presses[indices]` (all by default), in the layout that
    `tacmae calibrate-contact` reads: `reference.png`, `press_<i>.png` and `circles.csv`
    (file, x, y, r px)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    indices = np.arange(len(presses)) if indices is None else np.asarray(indices)
    cv2.imwrite(str(out / "reference.png"), cv2.cvtColor(presses.reference, cv2.COLOR_RGB2BGR))
    rows = []
    for i in indices:
        name = f"press_{int(i):02d}.png"
        cv2.imwrite(str(out / name), cv2.cvtColor(presses.frames[i], cv2.COLOR_RGB2BGR))
        rows.append((name, *(float(v) for v in presses.circles[i])))
    with open(out / "circles.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["file", "x", "y", "r"])
        w.writerows(rows)
    return out
