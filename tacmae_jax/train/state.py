"""The train state, and pretraining's optimizer and lr schedule from its config groups."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from tacmae_jax.config import OptConfig, TrainConfig
from tacmae_jax.models.tacmae import Params, TacMAE
from tacmae_jax.train import jit as jit_lib
from tacmae_jax.train import optim
from tacmae_jax.train.optim import NO_DECAY_NAMES, decay_mask  # noqa: F401 - re-exported


@flax.struct.dataclass
class TrainState:
    """Everything that changes during training (a pytree; the optimizer itself is static)."""

    step: jax.Array  # int32 scalar: optimizer steps taken
    params: Params
    opt_state: Any


def peak_lr(opt: OptConfig, batch_size: int) -> float:
    """The linear scaling rule: lr = base_lr * batch / 256."""
    return opt.base_lr * batch_size / 256.0


def schedule(opt: OptConfig, train: TrainConfig) -> optim.WarmupCosine:
    """Per-step linear warmup from 0, then cosine decay to `min_lr` (at most the peak) at
    `train.steps`, as a function of the step and the peak (`optim.WarmupCosine`)."""
    return optim.WarmupCosine(train.steps, opt.warmup_steps, floor=opt.min_lr)


def lr_schedule(opt: OptConfig, train: TrainConfig) -> optax.Schedule:
    """The configured learning rate of each step: `schedule` at `peak_lr`."""
    return schedule(opt, train).at(peak_lr(opt, train.batch_size))


def _update_settings(opt: OptConfig, train: TrainConfig) -> dict:
    """What `make_optimizer`'s update computes with, less the peak learning rate."""
    return {
        "schedule": schedule(opt, train),
        "weight_decay": opt.weight_decay,
        "b1": opt.b1,
        "b2": opt.b2,
        "clip_norm": opt.clip_norm,
    }


def make_optimizer(opt: OptConfig, train: TrainConfig) -> optax.GradientTransformation:
    """AdamW (betas b1/b2, decay masked off biases/norms/tokens), optional global-norm clip;
    its peak learning rate `peak_lr` is in its state (`optim.with_peak`)."""
    return optim.adamw(peak=peak_lr(opt, train.batch_size), **_update_settings(opt, train))


def optimizer_key(opt: OptConfig, train: TrainConfig) -> tuple:
    """`make_optimizer`'s settings less the peak learning rate (data of its state,
    `optim.with_peak`): optimizers of equal keys run the same update, so one compiled train
    step serves them all (`experiments.groups`)."""
    return tuple(sorted(_update_settings(opt, train).items()))


def init_state(params: Params, tx: optax.GradientTransformation) -> TrainState:
    """Step 0 of training `params` with `tx`."""
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=tx.init(params))


def create_state(model: TacMAE, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    """Fresh state: `model.init(key)` (for a concrete key its weight matrices are cut out on
    the host, `tacmae.host_params`) and the optimizer state under one jit; traced as a whole
    under someone's jit or vmap (a replica group's init)."""
    if isinstance(key, jax.core.Tracer):  # under someone's jit: compiler options are theirs
        return _create(model, tx, key)
    return _init_state_jit(model.init(key), tx)


compiler_options = jit_lib.compiler_options  # the name older callers import


def _create(model: TacMAE, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    return init_state(model.init(key), tx)


_init_state_jit = jit_lib.per_setting(init_state, static_argnums=(1,))  # one program a setting


def abstract_state(model: TacMAE, tx: optax.GradientTransformation) -> TrainState:
    """Shapes and dtypes of the state, for restoring a checkpoint without building one."""
    return jax.eval_shape(lambda k: _create(model, tx, k), jax.random.key(0))
