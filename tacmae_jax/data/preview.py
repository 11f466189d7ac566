"""A contact sheet of a data set: adequate and partial frames, flat/fold/random, with the
detected contact contour drawn (blue adequate, red partial, as in the paper's figure): the
mask the data set stores (the detection that measured the frame's fraction, at the recorded
size), or for an older data set the contour `cfg` detects on the stored frame against the
noise floor of its press's stored frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tacmae_jax import fs
from tacmae_jax.config import ContactConfig
from tacmae_jax.data.contact import contact_contours, event_floor
from tacmae_jax.data.dataset import Dataset, load_dataset
from tacmae_jax.errors import TacMAEError

_COLORS = {"adequate": (40, 90, 255), "partial": (255, 40, 40)}  # RGB
_TILE = 192
_LABEL_H = 18


def _tile(img: np.ndarray, role: str, text: str, contours: list):
    """One frame upscaled to `_TILE` with its contact `contours` and a caption, RGB uint8."""
    h, w = img.shape[:2]
    scale = _TILE / max(h, w)
    big = cv2.resize(img, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_NEAREST)
    if big.ndim == 2 or big.shape[2] == 1:
        big = cv2.cvtColor(big.reshape(big.shape[:2]), cv2.COLOR_GRAY2RGB)
    big = np.ascontiguousarray(big)
    contours = [np.round((c + 0.5) * scale - 0.5).astype(np.int32) for c in contours]
    cv2.drawContours(big, contours, -1, _COLORS[role], thickness=2, lineType=cv2.LINE_AA)
    tile = np.full((_TILE + _LABEL_H, _TILE, 3), 255, np.uint8)
    tile[_LABEL_H : _LABEL_H + big.shape[0], : big.shape[1]] = big
    cv2.putText(tile, text, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return tile


def write_preview(
    dataset: str | Path | Dataset, png: str | Path, cfg: ContactConfig | None = None, seed: int = 0
) -> Path:
    """Write a 2 x 3 sheet (adequate / partial x flat / fold / random) to `png`.

    Real data without placements fills the three columns with random frames instead.
    """
    cfg = cfg or ContactConfig()
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    rng = np.random.default_rng(seed)
    stored = ds.has_contact_masks
    has_placements = any(ds.placements)
    columns = ("flat", "fold", "random") if has_placements else (None, None, None)
    rows = []
    for role in ("adequate", "partial"):
        tiles = []
        for placement in columns:
            sub = ds.select(role=role, placement=placement)
            if len(sub) == 0:
                tiles.append(np.full((_TILE + _LABEL_H, _TILE, 3), 255, np.uint8))
                continue
            i = int(rng.integers(len(sub)))
            img, ref = sub.images()[i], sub.references()[i]
            if stored:
                found = sub.contact_masks([i])[0].astype(np.uint8)
                contours = cv2.findContours(found, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)[0]
            else:
                same = np.array(ds.event_ids) == sub.event_ids[i]  # the press's stored frames
                contours = contact_contours(img, ref, cfg, event_floor(ds.images()[same], ref, cfg))
            frac = float(sub.contact_fractions[i])
            text = f"{role} {placement or ''} {sub.class_names[sub.labels[i]]} {100 * frac:.0f}%"
            tiles.append(_tile(img, role, text, list(contours)))
        rows.append(np.concatenate(tiles, axis=1))
    sheet = np.concatenate(rows, axis=0)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    ext = png.suffix or ".png"
    params = [cv2.IMWRITE_PNG_COMPRESSION, 9] if ext.lower() == ".png" else []
    ok, encoded = cv2.imencode(ext, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise TacMAEError(f"{png}: OpenCV could not encode the preview as {png.suffix or '.png'}")
    return fs.write_bytes(png, encoded.tobytes())  # whole or not at all
