"""The one optimizer factory: AdamW with a decay mask, linear warmup + cosine decay, an
optional global-norm clip and optional per-parameter lr scales.

Every training path builds its optimizer here: pretraining (`state.make_optimizer`), the CNN
baselines (`supervised.baseline_optimizer`) and whole-model fine-tuning
(`finetune.optimizer`, whose layer-wise lr decay is one use of the lr scales).

The schedule's peak learning rate is data, not code: it lives in the optimizer state
(`PeakLrState`), so one compiled step trains at any rate, and the replicas of a vmapped group
each at their own (`with_peak`): the learning-rate search trains its rates side by side in
the program that then trains the seeds. The state also keeps the rate of its last update,
which the train step logs (`applied_lr`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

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


@dataclasses.dataclass(frozen=True)
class WarmupCosine:
    """Per-step linear warmup from 0 to the peak (in at most `steps - 1` steps), then cosine
    decay to `end = min(floor, floor_share * peak)` at `steps` and after: a function of the
    step count and of the peak, `schedule(count, peak)`, in float32."""

    steps: int
    warmup_steps: int
    floor: float = math.inf  # an absolute end value (pretraining: `opt.min_lr`)
    floor_share: float = 1.0  # or a share of the peak (the CNNs, fine-tuning: 0.01)

    def __call__(self, count: jax.Array, peak: jax.Array) -> jax.Array:
        warm = min(self.warmup_steps, max(self.steps - 1, 0))
        decay = max(self.steps, warm + 1) - warm
        c = jnp.asarray(count, jnp.float32)
        peak = jnp.asarray(peak, jnp.float32)
        end = jnp.minimum(jnp.float32(self.floor), jnp.float32(self.floor_share) * peak)
        rising = peak * (c / max(warm, 1))
        t = jnp.clip(c - warm, 0.0, float(decay)) / decay
        falling = end + (peak - end) * (0.5 * (1.0 + jnp.cos(jnp.pi * t)))
        return jnp.where(c < warm, rising, falling)

    def at(self, peak: float) -> optax.Schedule:
        """The schedule at a fixed peak, as a function of the step count alone."""
        return lambda count: self(count, peak)


class PeakLrState(NamedTuple):
    """State of `scale_by_peak_schedule`."""

    count: jax.Array  # int32: updates applied
    peak_lr: jax.Array  # float32: the schedule's peak learning rate
    last_lr: jax.Array  # float32: the learning rate of the last update


def scale_by_peak_schedule(schedule: WarmupCosine, peak: float) -> optax.GradientTransformation:
    """Scale updates by `-schedule(count, peak_lr)` with `peak_lr` in the state (`peak` at
    init): optax's `scale_by_learning_rate` with the peak as data."""

    def init(params):
        del params
        zero = jnp.zeros([], jnp.float32)
        return PeakLrState(jnp.zeros([], jnp.int32), jnp.asarray(peak, jnp.float32), zero)

    def update(updates, state, params=None):
        del params
        lr = schedule(state.count, state.peak_lr)
        updates = jax.tree_util.tree_map(lambda g: jnp.asarray(-lr, g.dtype) * g, updates)
        return updates, PeakLrState(optax.safe_increment(state.count), state.peak_lr, lr)

    return optax.GradientTransformation(init, update)


def with_peak(opt_state: Any, peak: jax.Array) -> Any:
    """`opt_state` (of an `adamw` optimizer; stacked or not) with its schedule's peak learning
    rate set to `peak` (a float, or one per replica of a stacked state)."""
    current = optax.tree_utils.tree_get(opt_state, "peak_lr")
    return optax.tree_utils.tree_set(
        opt_state, peak_lr=jnp.broadcast_to(jnp.asarray(peak, jnp.float32), current.shape)
    )


def applied_lr(opt_state: Any) -> jax.Array | None:
    """The learning rate of the last update of an `adamw` optimizer state (None for another
    optimizer's state)."""
    return optax.tree_utils.tree_get(opt_state, "last_lr")


def scale_by_tree(scales: Params) -> optax.GradientTransformation:
    """Multiply each update leaf by its constant in `scales` (a per-parameter lr)."""

    def update(updates, state, params=None):
        del params
        return jax.tree_util.tree_map(
            lambda u, s: u * jnp.asarray(s, u.dtype), updates, scales
        ), state

    return optax.GradientTransformation(lambda _: optax.EmptyState(), update)


def adamw(
    schedule: WarmupCosine,
    *,
    peak: float,
    weight_decay: float,
    b1: float = 0.9,
    b2: float = 0.999,
    clip_norm: float = 0.0,
    lr_scales: Params | None = None,
) -> optax.GradientTransformation:
    """AdamW on `schedule` from the peak learning rate `peak` (kept in the state: `with_peak`
    changes it), decay masked by `decay_mask`; `clip_norm > 0` clips the global gradient norm
    first; `lr_scales` (a pytree of floats like the params) scales each leaf's update
    afterwards, weight decay included (as a per-group lr does in PyTorch). The order of
    operations is optax.adamw's."""
    tx = optax.chain(
        optax.scale_by_adam(b1=b1, b2=b2),
        optax.add_decayed_weights(weight_decay, decay_mask),
        scale_by_peak_schedule(schedule, peak),
    )
    if clip_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(clip_norm), tx)
    if lr_scales is not None:
        tx = optax.chain(tx, scale_by_tree(lr_scales))
    return tx
