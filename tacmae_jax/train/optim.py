"""The one optimizer factory: AdamW with a decay mask, linear warmup + cosine decay, an
optional global-norm clip and optional per-parameter lr scales.

Every training path builds its optimizer here: pretraining (`state.make_optimizer`), the CNN
baselines (`supervised.baseline_optimizer`) and whole-model fine-tuning
(`finetune.optimizer`, whose layer-wise lr decay is one use of the lr scales).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

Params = Any

# Parameter names that never get weight decay (besides every 1-D array: biases, norm scales).
NO_DECAY_NAMES = ("mask_token",)


def decay_mask(params: Params) -> Params:
    """True where weight decay applies: matrices only, never tokens, biases or norms."""

    def keep(path: tuple, leaf: jax.Array) -> bool:
        names = [getattr(p, "key", str(p)) for p in path]
        return leaf.ndim > 1 and not any(n in NO_DECAY_NAMES for n in names)

    return jax.tree_util.tree_map_with_path(keep, params)


def warmup_cosine(peak: float, steps: int, warmup_steps: int, end: float) -> optax.Schedule:
    """Per-step linear warmup from 0 to `peak` (at most `steps - 1` steps), then cosine decay
    to `end` at `steps`."""
    warmup = min(warmup_steps, max(steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=peak,
        warmup_steps=warmup,
        decay_steps=max(steps, warmup + 1),
        end_value=end,
    )


def scale_by_tree(scales: Params) -> optax.GradientTransformation:
    """Multiply each update leaf by its constant in `scales` (a per-parameter lr)."""

    def update(updates, state, params=None):
        del params
        return jax.tree_util.tree_map(
            lambda u, s: u * jnp.asarray(s, u.dtype), updates, scales
        ), state

    return optax.GradientTransformation(lambda _: optax.EmptyState(), update)


def adamw(
    schedule: optax.Schedule,
    *,
    weight_decay: float,
    b1: float = 0.9,
    b2: float = 0.999,
    clip_norm: float = 0.0,
    lr_scales: Params | None = None,
) -> optax.GradientTransformation:
    """AdamW on `schedule`, decay masked by `decay_mask`; `clip_norm > 0` clips the global
    gradient norm first; `lr_scales` (a pytree of floats like the params) scales each leaf's
    update afterwards, weight decay included (as a per-group lr does in PyTorch)."""
    tx = optax.adamw(schedule, b1=b1, b2=b2, weight_decay=weight_decay, mask=decay_mask)
    if clip_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(clip_norm), tx)
    if lr_scales is not None:
        tx = optax.chain(tx, scale_by_tree(lr_scales))
    return tx
