"""Losses for one example (vmapped over the batch by the train step).

- `masked_mse`: squared error averaged over a patch's values, then over masked patches only.
- `norm_pix` targets: per-patch `(t - mean) / sqrt(var + 1e-6)` with the unbiased variance.
- `cross_entropy`: softmax cross-entropy of the head's logits.
- `total_loss`: `lambda_rec * rec + lambda_ce * ce`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

NORM_PIX_EPS = 1e-6


def normalize_targets(target_NxD: jax.Array) -> jax.Array:
    """Per-patch standardisation with torch's unbiased variance (ddof=1), as the reference."""
    mean = jnp.mean(target_NxD, axis=-1, keepdims=True)
    var = jnp.var(target_NxD, axis=-1, keepdims=True, ddof=1)
    return (target_NxD - mean) / jnp.sqrt(var + NORM_PIX_EPS)


def unnormalize_pred(pred_NxD: jax.Array, target_NxD: jax.Array) -> jax.Array:
    """Map norm_pix predictions back to pixels with each patch's own mean and variance."""
    mean = jnp.mean(target_NxD, axis=-1, keepdims=True)
    var = jnp.var(target_NxD, axis=-1, keepdims=True, ddof=1)
    return pred_NxD * jnp.sqrt(var + NORM_PIX_EPS) + mean


def masked_mse(
    pred_NxD: jax.Array, target_NxD: jax.Array, mask_N: jax.Array, norm_pix: bool = False
) -> jax.Array:
    """Mean over masked patches (mask 1) of the per-patch mean squared error; a scalar."""
    if norm_pix:
        target_NxD = normalize_targets(target_NxD)
    per_patch = jnp.mean(jnp.square(pred_NxD.astype(jnp.float32) - target_NxD), axis=-1)
    return jnp.sum(per_patch * mask_N) / jnp.maximum(jnp.sum(mask_N), 1.0)


def cross_entropy(logits_K: jax.Array, label: jax.Array) -> jax.Array:
    """Softmax cross-entropy for integer labels; works with or without a batch axis."""
    return optax.softmax_cross_entropy_with_integer_labels(logits_K.astype(jnp.float32), label)


def total_loss(rec: jax.Array, ce: jax.Array, lambda_rec: float, lambda_ce: float) -> jax.Array:
    return lambda_rec * rec + lambda_ce * ce
