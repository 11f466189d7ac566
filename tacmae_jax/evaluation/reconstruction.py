"""Masked inputs and reconstructions in pixel space, for figures and notebooks."""

from __future__ import annotations

import jax
import numpy as np

from tacmae_jax.losses import unnormalize_pred
from tacmae_jax.models.tacmae import Params, TacMAE, reconstruct


def _parts(params: Params) -> Params:
    """The encoder and decoder alone: one params structure, so one compiled `reconstruct`,
    whatever else a caller's params hold (a head)."""
    return {k: params[k] for k in ("encoder", "decoder")}


def _padded(images: np.ndarray, batch_size: int) -> np.ndarray:
    """`images` filled up to `batch_size` rows by repeating the last (one compiled shape)."""
    pad = batch_size - len(images)
    return np.concatenate([images, np.repeat(images[-1:], pad, axis=0)]) if pad > 0 else images


def reconstruct_images(
    model: TacMAE,
    params: Params,
    images: np.ndarray,
    key: jax.Array,
    mask_ratio: float,
    fill: float = 0.5,
    batch_size: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images `[B, H, W, C]` -> (masked input, reconstruction, mask `[B, N]`), as NumPy.

    The masked input has its hidden patches set to `fill`; the reconstruction is the decoder's
    prediction on the hidden patches (mapped back to pixels with each patch's own mean and
    variance when `norm_pix_loss` is on) with the visible patches pasted from the input.
    `params` needs "encoder" and "decoder". `batch_size`: run a batch of that many rows (the
    images, their last repeated), so that a few images reuse the program `loss_by_contact`
    compiled at that batch size; each image keeps its mask (its key is its row's).
    """
    n = len(images)
    batch = images if batch_size is None else _padded(images, batch_size)
    pred, mask = reconstruct(model, _parts(params), batch, key, mask_ratio)
    pred, mask = pred[:n], mask[:n]
    target = model.patchify(images)
    if model.cfg.norm_pix_loss:
        pred = unnormalize_pred(pred, target)
    m = mask[..., None]
    masked = model.unpatchify(target * (1 - m) + fill * m)
    pasted = model.unpatchify(target * (1 - m) + pred * m)
    return np.asarray(masked), np.asarray(pasted), np.asarray(mask)


def patch_errors(
    model: TacMAE, params: Params, images: np.ndarray, key: jax.Array, mask_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-patch reconstruction error in the training loss's target space (norm_pix when
    the model was trained with it), and the mask: `[B, N]` each (1 = hidden)."""
    import jax.numpy as jnp

    from tacmae_jax.losses import normalize_targets

    pred, mask = reconstruct(model, _parts(params), images, key, mask_ratio)
    target = model.patchify(jnp.asarray(images))
    if model.cfg.norm_pix_loss:
        target = normalize_targets(target)
    err = jnp.mean(jnp.square(pred.astype(jnp.float32) - target), axis=-1)
    return np.asarray(err), np.asarray(mask)


def loss_by_contact(
    model: TacMAE,
    params: Params,
    images: np.ndarray,
    touched: np.ndarray,
    mask_ratio: float,
    batch_size: int = 256,
    seed: int = 0,
) -> dict:
    """The reconstruction loss on hidden patches, split by contact.

    `touched` `[n, N]` marks the patches the sensor touched (`inputs.visible_patches`' rule).
    With `diff` input an untouched patch's norm_pix target is what is left of the markers, the
    gel's faint bend and its noise, scaled to unit variance (noise alone costs about 0.27 there
    and 0.015 on a touched patch: `bench/rec_floor.py`); the split says how much of a loss
    above 0.6 lies on the untouched patches. Returns `rec` (every hidden patch, the training loss),
    `rec_touched`, `rec_untouched` (NaN when there are none) and `untouched_share` (of the
    hidden patches)."""
    key = jax.random.key(seed)
    errs, masks = [], []
    n = len(images)
    for i, start in enumerate(range(0, n, batch_size)):
        chunk = images[start : start + batch_size]
        rows = len(chunk)
        e, m = patch_errors(
            model, params, _padded(chunk, batch_size), jax.random.fold_in(key, i), mask_ratio
        )
        errs.append(e[:rows])
        masks.append(m[:rows])
    err, hidden = np.concatenate(errs), np.concatenate(masks) > 0.5
    touched = np.asarray(touched, bool)

    def mean(sel):
        return float(err[sel].mean()) if sel.any() else float("nan")

    return {
        "rec": mean(hidden),
        "rec_touched": mean(hidden & touched),
        "rec_untouched": mean(hidden & ~touched),
        "untouched_share": float((hidden & ~touched).sum() / max(hidden.sum(), 1)),
        "frames": n,
        "mask_ratio": mask_ratio,
    }
