"""Supervised training of the CNN baselines: per-example cross-entropy vmapped over the batch,
AdamW with a linear warmup and a cosine decay."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from tacmae_jax import losses
from tacmae_jax.config import BaselineConfig
from tacmae_jax.models.cnn import Baseline
from tacmae_jax.train.state import TrainState, decay_mask


def baseline_optimizer(cfg: BaselineConfig, steps: int) -> optax.GradientTransformation:
    schedule = optax.warmup_cosine_decay_schedule(
        0.0,
        cfg.lr,
        warmup_steps=min(50, steps // 10),
        decay_steps=max(steps, 1),
        end_value=cfg.lr * 0.01,
    )
    return optax.adamw(schedule, weight_decay=cfg.weight_decay, mask=decay_mask)


def init_state(model: Baseline, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    params = model.init(key)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))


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
    del key

    def loss_fn(params):
        ce, acc = jax.vmap(example_loss, in_axes=(None, None, 0, 0))(
            model, params, batch["image"], batch["label"]
        )
        return jnp.mean(ce), jnp.mean(acc)

    (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new = TrainState(step=state.step + 1, params=params, opt_state=opt_state)
    return new, {"loss": loss, "ce": loss, "acc": acc}
