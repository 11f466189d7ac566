"""Masked inputs and reconstructions in pixel space, for figures and notebooks."""

from __future__ import annotations

import jax
import numpy as np

from tacmae_jax.losses import unnormalize_pred
from tacmae_jax.models.tacmae import Params, TacMAE, reconstruct


def reconstruct_images(
    model: TacMAE,
    params: Params,
    images: np.ndarray,
    key: jax.Array,
    mask_ratio: float,
    fill: float = 0.5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images `[B, H, W, C]` -> (masked input, reconstruction, mask `[B, N]`), as NumPy.

    The masked input has its hidden patches set to `fill`; the reconstruction is the decoder's
    prediction on the hidden patches (mapped back to pixels with each patch's own mean and
    variance when `norm_pix_loss` is on) with the visible patches pasted from the input.
    `params` needs "encoder" and "decoder".
    """
    pred, mask = reconstruct(model, params, images, key, mask_ratio)
    target = model.patchify(images)
    if model.cfg.norm_pix_loss:
        pred = unnormalize_pred(pred, target)
    m = mask[..., None]
    masked = model.unpatchify(target * (1 - m) + fill * m)
    pasted = model.unpatchify(target * (1 - m) + pred * m)
    return np.asarray(masked), np.asarray(pasted), np.asarray(mask)
