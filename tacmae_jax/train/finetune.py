"""Whole-model fine-tuning of a classifier: a pretrained TacMAE encoder with a new head, or a
pretrained CNN baseline with a new classifier layer.

The optimizer is AdamW with a linear warmup and a cosine decay; for the ViT encoder the
reference MAE fine-tuning's layer-wise lr decay is an option: parameters of block `i` (of
`depth`) get `lr * decay ** (depth + 1 - (i + 1))`, the patch embedding `lr * decay **
(depth + 1)`, the final norm and the head the full `lr` (`param_groups_lrd` of
facebookresearch/mae, with its `num_layers = depth + 1`).
"""

from __future__ import annotations

import dataclasses
import functools
import re
from typing import Any

import jax
import jax.numpy as jnp
import optax

from tacmae_jax import losses
from tacmae_jax.config import TransferConfig
from tacmae_jax.models.cnn import Baseline
from tacmae_jax.models.tacmae import Params, TacMAE
from tacmae_jax.patches import random_masking
from tacmae_jax.train import jit as jit_lib
from tacmae_jax.train import optim
from tacmae_jax.train import state as state_lib
from tacmae_jax.train.state import TrainState
from tacmae_jax.train.step import update

_BLOCK = re.compile(r"block(\d+)$")


def layer_ids(params: Params, depth: int) -> Params:
    """Layer index of every leaf of `{"encoder", "head"}`: 0 for the patch embedding,
    `i + 1` for encoder block `i`, `depth + 1` for the final norm and the head."""

    def lid(path: tuple, leaf) -> int:
        names = [str(getattr(p, "key", p)) for p in path]
        if names[0] != "encoder":
            return depth + 1
        for n in names[1:]:
            m = _BLOCK.match(n)
            if m:
                return int(m.group(1)) + 1
            if n == "norm":
                return depth + 1
        return 0

    return jax.tree_util.tree_map_with_path(lid, params)


def layer_decay_scales(params: Params, depth: int, decay: float) -> Params:
    """Per-leaf lr multipliers `decay ** (depth + 1 - layer_id)` (all 1.0 when decay is 1)."""
    return jax.tree_util.tree_map(
        lambda i: float(decay ** (depth + 1 - i)), layer_ids(params, depth)
    )


scale_by_tree = optim.scale_by_tree  # the name older callers import


def optimizer(
    t: TransferConfig,
    scales: Params | None = None,
    lr: float | None = None,
    weight_decay: float | None = None,
) -> optax.GradientTransformation:
    """AdamW (0.9, 0.999; decay masked off biases, norms, tokens), warmup + cosine to 1%,
    with the per-parameter lr `scales` (layer-wise decay) when given.

    `lr` / `weight_decay` default to the transfer group's (the CNNs pass their own)."""
    peak = t.lr if lr is None else lr
    schedule = optim.WarmupCosine(t.steps, t.warmup_steps, floor_share=0.01)
    wd = t.weight_decay if weight_decay is None else weight_decay
    return optim.adamw(schedule, peak=peak, weight_decay=wd, lr_scales=scales)


@dataclasses.dataclass(frozen=True)
class ViTClassifier:
    """A TacMAE encoder + head for `num_classes` (stored as the `vit` variant: no decoder)."""

    model: TacMAE
    mask_ratio: float = 0.0  # random masking while training (never at prediction)

    @classmethod
    def from_encoder(cls, encoder: TacMAE, num_classes: int, mask_ratio: float = 0.0):
        cfg = dataclasses.replace(encoder.cfg, variant="vit", head_final_relu=False)
        return cls(TacMAE.from_config(cfg, encoder.image_shape, num_classes), mask_ratio)

    def init(self, key: jax.Array, encoder_params: Params) -> Params:
        """The pretrained encoder and a freshly initialised head."""
        head = self.model.init(key)["head"]
        return {"encoder": encoder_params, "head": head}

    def logits(
        self,
        params: Params,
        image: jax.Array,
        key: jax.Array | None = None,
        keep: jax.Array | None = None,
    ) -> jax.Array:
        """Logits of one image; `keep` [N] (prediction only) is its visible set."""
        if keep is not None:
            latents = self.model.encode(params["encoder"], image, keep=keep)
            return self.model.classify(params["head"], latents, keep)
        ids = None  # every patch visible
        if key is not None and self.mask_ratio > 0:
            ids = random_masking(key, self.model.num_patches, self.mask_ratio).ids_keep
        latents = self.model.encode(params["encoder"], image, ids)
        return self.model.classify(params["head"], latents)

    def lr_scales(self, params: Params, decay: float) -> Params:
        return layer_decay_scales(params, self.model.cfg.enc_depth, decay)


@dataclasses.dataclass(frozen=True)
class CNNClassifier:
    """A pretrained CNN baseline with a new final `cls` layer for `num_classes`."""

    model: Baseline

    @classmethod
    def from_baseline(cls, base: Baseline, num_classes: int):
        return cls(Baseline(base.name, base.cfg, base.image_shape, num_classes))

    def init(self, key: jax.Array, pretrained: Params) -> Params:
        # under the training compiler options: XLA's default -O2 takes 7-9 s on this CNN's
        # initialisers (LLVM -O1: 1.4-1.9 s, on a 2-core EPYC), for one new layer
        fresh = _cnn_init(self.model, key)
        return {**pretrained, "cls": fresh["cls"]}

    def logits(
        self,
        params: Params,
        image: jax.Array,
        key: jax.Array | None = None,
        keep: jax.Array | None = None,
    ) -> jax.Array:
        del key
        if keep is not None:
            raise ValueError("a CNN has no visible set: fill the untouched pixels instead")
        return self.model.apply(params, image)[0]

    def lr_scales(self, params: Params, decay: float) -> None:
        del params, decay
        return None


Classifier = ViTClassifier | CNNClassifier


_cnn_init = jit_lib.per_setting(lambda model, key: model.init(key), static_argnums=0)


def init_state(net: Classifier, tx: optax.GradientTransformation, params: Params) -> TrainState:
    return state_lib.init_state(params, tx)


def train_step(
    net: Classifier,
    tx: optax.GradientTransformation,
    state: TrainState,
    batch: dict,
    key: jax.Array,
) -> tuple[TrainState, dict]:
    """One step of cross-entropy on the batch, vmapped per example (one key each)."""

    def loss(params: Params, ex: dict, k: jax.Array):
        logits = net.logits(params, ex["image"], k)
        ce = losses.cross_entropy(logits, ex["label"])
        return ce, {"ce": ce, "acc": (jnp.argmax(logits) == ex["label"]).astype(jnp.float32)}

    return update(tx, state, loss, batch, key)


@functools.partial(jax.jit, static_argnums=0)
def predict_logits(
    net: Classifier, params: Any, images: jax.Array, keep: jax.Array | None = None
) -> jax.Array:
    """Jitted `images [B, H, W, C] -> logits [B, classes]` on all patches, or on the visible
    sets `keep [B, N]` (one program per net, batch shape and mode, whatever the params)."""
    if keep is None:
        return jax.vmap(lambda x: net.logits(params, x))(images)
    return jax.vmap(lambda x, k: net.logits(params, x, keep=k))(images, keep)


def predict_fn(net: Classifier, params: Any):
    """`(images[, keep]) -> logits` for `extract_batched`, sharing `predict_logits`' compiled
    program."""
    return functools.partial(predict_logits, net, params)
