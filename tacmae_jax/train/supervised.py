"""Supervised training of the CNN baselines: the per-example cross-entropy given to the one
update (`step.update`), AdamW with a linear warmup and a cosine decay (`optim`)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from tacmae_jax import losses
from tacmae_jax.config import BaselineConfig
from tacmae_jax.models.cnn import Baseline
from tacmae_jax.train import optim
from tacmae_jax.train import state as state_lib
from tacmae_jax.train.state import TrainState
from tacmae_jax.train.step import update


def baseline_optimizer(cfg: BaselineConfig, steps: int) -> optax.GradientTransformation:
    """AdamW (0.9, 0.999) at `cfg.lr`, warmup for a tenth of the steps (at most 50), cosine
    decay to 1% of the lr."""
    schedule = optim.WarmupCosine(steps, min(50, steps // 10), floor_share=0.01)
    return optim.adamw(schedule, peak=cfg.lr, weight_decay=cfg.weight_decay)


def init_state(model: Baseline, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    return state_lib.init_state(model.init(key), tx)


def example_loss(model: Baseline, params: Any, image: jax.Array, label: jax.Array):
    logits, _ = model.apply(params, image)
    ce = losses.cross_entropy(logits, label)
    return ce, (jnp.argmax(logits) == label).astype(jnp.float32)


def train_step(
    model: Baseline,
    tx: optax.GradientTransformation,
    state: TrainState,
    batch: dict,
    key: jax.Array,
) -> tuple[TrainState, dict]:
    """One step; `key` is unused (no masking) but kept for the common replica interface."""
    if key is None:  # update() folds the step into a key for every example
        key = jax.random.key(0)

    def loss(params: Any, ex: dict, k: jax.Array):
        del k
        ce, acc = example_loss(model, params, ex["image"], ex["label"])
        return ce, {"ce": ce, "acc": acc}

    return update(tx, state, loss, batch, key)
