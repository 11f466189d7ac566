"""The two input modes of evaluation: what part of a frame a model is shown.

- `all`: every patch / pixel (the paper's "uncorrupted images").
- `contact`: the detected contact region only (`data.contact.contact_mask` of the frame
  against its no-contact reference: the mask a data set stores, detected at the recorded
  size, or for an older data set one detected on the stored frame). A ViT-family model sees the
  patches at least `COVERAGE` covered by the mask as its visible set (the best-covered patch
  when none is), which is how masked pretraining showed it adequate frames; a CNN sees the
  frame with every untouched pixel set to the no-contact background (the reference frame for
  `raw` input, the constant 0.5 for `diff`).

A robot's touch is a partial contact: `contact` asks whether a model recognises the texture
it touched without being distracted by the untouched gel around it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from tacmae_jax import waiting
from tacmae_jax.config import ContactConfig

MODES = ("all", "contact")
COVERAGE = 0.5  # a patch is visible in `contact` mode if at least this share of it is touched


PARALLEL_MIN = 512  # frames: below this, detecting in this process beats starting workers


def contact_masks(
    frames: np.ndarray,
    references: np.ndarray,
    cfg: ContactConfig | None = None,
    workers: int = 1,
    events: Sequence[str] | None = None,
    floor: float | None = None,
) -> np.ndarray:
    """Detected contact of uint8 frames `[n, H, W, C]` against their references:
    bool `[n, H, W]`.

    With `events` (one press id per frame) the frames of a press are detected against the
    press's noise floor (`data.contact.event_masks`: the lowest of its frames' floors, as data
    preparation measured them), else each frame against its own, which a frame in full contact
    overestimates (it has no untouched field to measure it on). A given `floor` (a sensor's
    noise floor on the 0-1 scale, measured on no-contact frames: `data.contact.event_floor`)
    replaces both estimates. `workers` > 1 (0: one per CPU core) detects chunks of presses in
    that many spawned processes (the same masks)."""
    if floor is not None and not (np.isfinite(float(floor)) and floor > 0):
        raise ValueError(f"must be a positive noise floor (0-1 scale), got {floor}")
    n = len(frames)
    if len(references) != n or (events is not None and len(events) != n):
        raise ValueError("contact_masks: one reference (and event id) per frame")
    ids = list(range(n)) if events is None else list(events)
    groups: dict = {}
    for i, e in enumerate(ids):
        groups.setdefault(e, []).append(i)
    jobs = list(groups.values())
    if workers == 0:
        from tacmae_jax.hardware import usable_cores

        workers = usable_cores()
    out = np.zeros(frames.shape[:3], bool)
    if workers <= 1 or n < PARALLEL_MIN:
        for rows in jobs:
            out[rows] = _detect(frames[rows], references[rows[0]], cfg, events is not None, floor)
        return out
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from tacmae_jax.sim.pipeline import stop_workers, worker_init  # no Ctrl-C of their own

    per = -(-len(jobs) // (4 * workers))  # a few chunks per worker, none waits long at the end
    chunks = [jobs[i : i + per] for i in range(0, len(jobs), per)]
    ctx = multiprocessing.get_context("spawn")  # JAX (imported here) is not fork-safe
    ex = ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=worker_init, initargs=(os.getpid(),)
    )
    try:
        futures = [
            (
                chunk,
                ex.submit(
                    _detect_chunk,
                    [frames[rows] for rows in chunk],
                    [references[rows[0]] for rows in chunk],
                    cfg,
                    events is not None,
                    floor,
                ),
            )
            for chunk in chunks
        ]
        for chunk, fut in futures:
            for rows, masks in zip(chunk, waiting.result(fut), strict=True):
                out[rows] = masks
    except BaseException:  # an error or Ctrl-C: stop the workers now
        stop_workers(ex)
        raise
    ex.shutdown(wait=True)
    return out


def dataset_masks(
    ds, cfg: ContactConfig | None = None, workers: int = 1, per_press: bool = True
) -> np.ndarray:
    """Contact masks of the frames of data-set view `ds`, bool `[n, H, W]`: the masks stored
    with it (`Dataset.contact_masks`: the detection that chose the frames, made at their
    recorded resolution with the data set's own settings, a calibration included: they define
    its contact, whatever `cfg` says), else, for a data set written before masks were kept,
    detected now with the settings `cfg` on the stored frames (`contact_masks`; `per_press`:
    each press against its floor over its stored frames, else each frame against its own)."""
    if ds.has_contact_masks:
        return ds.contact_masks()
    events = ds.event_ids if per_press else None
    return contact_masks(ds.images(), ds.references(), cfg, workers, events=events)


def _detect(frames, reference, cfg, one_press: bool, floor: float | None = None) -> np.ndarray:
    """Masks of frames sharing `reference`: one press's (its floor), or each on its own, or
    all against a given `floor`."""
    from tacmae_jax.data.contact import contact_mask, event_masks

    if one_press or floor is not None:
        return event_masks(frames, reference, cfg, floor)
    return np.stack([contact_mask(f, reference, cfg) for f in frames])


def _detect_chunk(frame_groups, references, cfg, one_press: bool, floor=None) -> list[np.ndarray]:
    return [
        _detect(f, r, cfg, one_press, floor)
        for f, r in zip(frame_groups, references, strict=True)
    ]


def background(references: np.ndarray, normalize: str) -> np.ndarray:
    """The model input of an untouched sensor, float32 `[n, H, W, C]`: the normalised reference
    (`raw`: reference / 255; `diff`: 0.5 everywhere)."""
    from tacmae_jax.data.dataset import normalize_images

    return normalize_images(references, references, normalize)


def patch_coverage(masks: np.ndarray, patch_size: int) -> np.ndarray:
    """Touched share of each patch, in `patchify` order: bool `[n, H, W]` -> float `[n, N]`."""
    n, h, w = masks.shape
    p = patch_size
    m = masks.reshape(n, h // p, p, w // p, p).astype(np.float32)
    return m.mean(axis=(2, 4)).reshape(n, -1)


def visible_patches(masks: np.ndarray, patch_size: int, threshold: float = COVERAGE) -> np.ndarray:
    """The `contact` visible set: patches covered >= `threshold`, or the best-covered one
    when none is (a model must see something): bool `[n, N]`."""
    cov = patch_coverage(masks, patch_size)
    keep = cov >= threshold
    empty = ~keep.any(axis=1)
    keep[np.flatnonzero(empty), np.argmax(cov[empty], axis=1)] = True
    return keep


def fill_background(images: np.ndarray, backgrounds: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """`images` with every pixel outside `masks` `[n, H, W]` taken from `backgrounds`."""
    return np.where(masks[..., None], images, backgrounds).astype(np.float32)


def model_inputs(
    mode: str,
    images: np.ndarray,
    masks: np.ndarray | None = None,
    backgrounds: np.ndarray | None = None,
    patch_size: int | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """(images, keep) for one mode: `keep` `[n, N]` is the visible set of a patch model
    (`patch_size` given) in `contact` mode, else None; a CNN (`patch_size=None`) in `contact`
    mode gets background-filled images."""
    if mode == "all":
        return images, None
    if mode != "contact":
        raise ValueError(f"input mode '{mode}' is not one of {MODES}")
    if masks is None:
        raise ValueError("the contact input mode needs contact masks")
    if patch_size is not None:
        return images, visible_patches(masks, patch_size)
    if backgrounds is None:
        raise ValueError("the contact input mode of a CNN needs background images")
    return fill_background(images, backgrounds, masks), None
