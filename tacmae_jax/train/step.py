"""The one update of every training path, and the pretraining objective it is given.

`update(tx, state, per_example_loss, batch, key)` vmaps a loss written for one example over
the batch with one key per example (`fold_in(fold_in(key, step), example_index)`, so masks
differ per sample and depend only on the seed, the step and the example's place in the
global batch), averages, differentiates and applies the optimizer. Pretraining
(`train_step`), the CNN baselines (`supervised`) and fine-tuning (`finetune`) each supply
their per-example loss; `jit.jit` compiles the result.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from tacmae_jax import losses
from tacmae_jax.models.ops import per_example_vmap
from tacmae_jax.models.tacmae import Params, TacMAE
from tacmae_jax.patches import full_mask, random_masking
from tacmae_jax.train import optim
from tacmae_jax.train.jit import jit
from tacmae_jax.train.state import TrainState

Batch = dict[str, jax.Array]  # {"image": [B, H, W, C] float32, "label": [B] int32}
Metrics = dict[str, jax.Array]
# (params, one example {"image": [H, W, C], "label": []}, its key) -> (loss, aux scalars)
ExampleLoss = Callable[[Any, dict[str, jax.Array], jax.Array], tuple[jax.Array, Metrics]]


def example_loss(
    model: TacMAE, params: Params, image: jax.Array, label: jax.Array, key: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Loss of one example [H, W, C] under the model's variant; returns (loss, aux scalars)."""
    cfg = model.cfg
    ratio = cfg.effective_mask_ratio
    m = random_masking(key, model.num_patches, ratio) if ratio > 0 else full_mask(model.num_patches)
    latents = model.encode(params["encoder"], image, m.ids_keep)
    zero = jnp.zeros((), jnp.float32)
    rec = ce = correct = zero
    if cfg.has_decoder:
        pred = model.decode(params["decoder"], latents, m.ids_restore)
        rec = losses.masked_mse(pred, model.patchify(image), m.mask, cfg.norm_pix_loss)
    if cfg.has_head:
        logits = model.classify(params["head"], latents)
        ce = losses.cross_entropy(logits, label)
        correct = (jnp.argmax(logits) == label).astype(jnp.float32)
    lam_rec = cfg.lambda_rec if cfg.has_decoder else 0.0
    lam_ce = cfg.lambda_ce if cfg.has_head else 0.0
    if cfg.variant == "vit":
        lam_ce = 1.0  # supervised only: the cross-entropy is the whole objective
    loss = losses.total_loss(rec, ce, lam_rec, lam_ce)
    return loss, {"rec": rec, "ce": ce, "acc": correct}


def example_keys(key: jax.Array, step: jax.Array, batch_size: int, offset: int = 0) -> jax.Array:
    """One key per example: fold in the step, then the example's global index."""
    step_key = jax.random.fold_in(key, step)
    idx = jnp.arange(batch_size) + offset
    return jax.vmap(lambda i: jax.random.fold_in(step_key, i))(idx)


def batch_loss(
    model: TacMAE, params: Params, batch: Batch, keys: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Mean of the vmapped per-example losses (every example masks the same count)."""
    per_loss, aux = jax.vmap(example_loss, in_axes=(None, None, 0, 0, 0))(
        model, params, batch["image"], batch["label"], keys
    )
    return jnp.mean(per_loss), jax.tree_util.tree_map(jnp.mean, aux)


def update(
    tx: optax.GradientTransformation,
    state: TrainState,
    per_example_loss: ExampleLoss,
    batch: Batch,
    key: jax.Array,
    microbatches: int = 1,
) -> tuple[TrainState, Metrics]:
    """One optimizer step on the batch mean of `per_example_loss`, vmapped over `batch`.

    With `microbatches` m > 1 the batch is cut into m equal consecutive parts, each part's
    mean loss is differentiated in turn (`lax.scan`, so one part's activations are alive at a
    time) and the m gradients, losses and aux scalars are averaged: the batch mean, up to
    float rounding. Every example keeps its key (its place in the whole batch), so the masks
    are those of m = 1.

    Metrics: the mean loss, the mean of each aux scalar, the gradient's global norm, and the
    step's learning rate (`lr`) when the optimizer is `optim.adamw`, which keeps it."""
    keys = example_keys(key, state.step, batch["image"].shape[0])

    def loss_fn(params: Any, part: Batch, part_keys: jax.Array) -> tuple[jax.Array, Metrics]:
        with per_example_vmap():  # shared params: bf16 weight gradients batch over examples
            per, aux = jax.vmap(per_example_loss, in_axes=(None, 0, 0))(params, part, part_keys)
        return jnp.mean(per), jax.tree_util.tree_map(jnp.mean, aux)

    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    if microbatches == 1:
        (loss, aux), grads = grad_fn(state.params, batch, keys)
    else:
        (loss, aux), grads = _accumulated(grad_fn, state.params, batch, keys, microbatches)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, **aux, "grad_norm": optax.tree.norm(grads)}
    lr = optim.applied_lr(opt_state)
    if lr is not None:
        metrics["lr"] = lr
    return TrainState(step=state.step + 1, params=params, opt_state=opt_state), metrics


def _accumulated(grad_fn, params: Any, batch: Batch, keys: jax.Array, m: int):
    """`grad_fn(params, part, part_keys)` -> `((loss, aux), grads)` over `m` equal parts of
    `batch` and `keys`, one after another, averaged."""
    n = keys.shape[0]
    if n % m:
        raise ValueError(f"microbatches: {m} does not split a batch of {n} into equal parts")

    def split(x: jax.Array) -> jax.Array:
        return x.reshape(m, n // m, *x.shape[1:])

    parts, part_keys = jax.tree_util.tree_map(split, batch), split(keys)
    first = jax.tree_util.tree_map(lambda x: x[0], parts)
    shapes = jax.eval_shape(grad_fn, params, first, part_keys[0])
    zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def add(total, xs):
        part, k = xs
        return jax.tree_util.tree_map(jnp.add, total, grad_fn(params, part, k)), None

    total, _ = jax.lax.scan(add, zeros, (parts, part_keys))
    return jax.tree_util.tree_map(lambda x: x / m, total)


def train_step(
    model: TacMAE,
    tx: optax.GradientTransformation,
    state: TrainState,
    batch: Batch,
    key: jax.Array,
    microbatches: int = 1,
) -> tuple[TrainState, Metrics]:
    """One pretraining step on `batch`; `key` is the run's mask key (the step is folded in);
    `microbatches`: `update`'s (`train.microbatches`)."""

    def loss(params: Params, ex: dict[str, jax.Array], k: jax.Array):
        return example_loss(model, params, ex["image"], ex["label"], k)

    return update(tx, state, loss, batch, key, microbatches)


def make_train_step(model: TacMAE, tx: optax.GradientTransformation, microbatches: int = 1) -> Any:
    """`train_step` with the model and optimizer closed over, jitted once, state donated."""

    def step(state: TrainState, batch: Batch, key: jax.Array) -> tuple[TrainState, Metrics]:
        return train_step(model, tx, state, batch, key, microbatches)

    return jit(step, donate_argnums=0)


def make_parallel_train_step(step_fn: Any, state_sh: Any, mesh: Any) -> Any:
    """Jit `step_fn(state, batch, key) -> (state, metrics)` with mesh shardings (the batch
    over the data axis, the key and metrics replicated), state donated."""
    from tacmae_jax import distributed

    return jit(
        step_fn,
        in_shardings=(state_sh, distributed.batch_sharding(mesh), distributed.replicated(mesh)),
        out_shardings=(state_sh, distributed.replicated(mesh)),
        donate_argnums=0,
    )
