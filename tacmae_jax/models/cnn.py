"""The two CNN baselines of the paper's Table II, for single tactile frames.

Both map images [..., H, W, C] in [0, 1] to (logits [..., classes], features [..., F]); the
features (the layer before the classifier) are what the linear probe trains on.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from tacmae_jax.config import BaselineConfig, at_defaults
from tacmae_jax.errors import TacMAEError

conv_init = nn.initializers.kaiming_normal()
xavier = nn.initializers.xavier_uniform()


class ConvBlock(nn.Module):
    """`convs` 3x3 conv + ReLU layers, then 2x2 max pooling (VGG style)."""

    features: int
    convs: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i in range(self.convs):
            x = nn.relu(nn.Conv(self.features, (3, 3), kernel_init=conv_init, name=f"conv{i}")(x))
        return nn.max_pool(x, (2, 2), strides=(2, 2))


class YuanCNN(nn.Module):
    """Yuan et al. 2018 ("Active clothing material perception using tactile sensing and deep
    learning"), changed to single-label classification as the paper did.

    Their tactile branch is a VGG-style convolutional network on single GelSight frames. Here:
    `widths` VGG blocks (a 3x3 conv + ReLU and a 2x2 max pool each; one conv per block keeps
    CPU training affordable), global average pooling, a
    `hidden`-wide Dense + ReLU (the features), a Dense classifier. No pretrained weights
    (none can be downloaded here); trained from scratch on adequate-contact frames.
    """

    num_classes: int
    widths: tuple[int, ...] = (32, 64, 128)
    hidden: int = 128

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        for i, w in enumerate(self.widths):
            x = ConvBlock(w, name=f"block{i}")(x)
        x = jnp.mean(x, axis=(-3, -2))
        feats = nn.relu(nn.Dense(self.hidden, kernel_init=xavier, name="fc")(x))
        return nn.Dense(self.num_classes, kernel_init=xavier, name="cls")(feats), feats


class SpatialAttentionPool(nn.Module):
    """Additive spatial attention (Cao et al. 2020): a score per location from
    `v^T tanh(W f + b)`, softmax over the H*W locations, attention-weighted sum of features."""

    dim: int

    @nn.compact
    def __call__(self, fmap: jax.Array) -> tuple[jax.Array, jax.Array]:
        *lead, h, w, c = fmap.shape
        f = fmap.reshape(*lead, h * w, c)
        score = nn.Dense(1, use_bias=False, kernel_init=xavier, name="v")(
            jnp.tanh(nn.Dense(self.dim, kernel_init=xavier, name="w")(f))
        )[..., 0]
        attn = jax.nn.softmax(score, axis=-1)
        return jnp.einsum("...n,...nc->...c", attn, f), attn.reshape(*lead, h, w)


class CaoCNN(nn.Module):
    """Cao et al. 2020 ("Spatio-temporal attention model for tactile texture recognition")
    with the temporal attention removed, since the input is a single frame (as the paper did).

    A convolutional feature extractor (`widths` VGG blocks), the spatial attention module
    (`SpatialAttentionPool`) pooling the final feature map into one vector, a `hidden`-wide
    Dense + ReLU (the features), a Dense classifier.
    """

    num_classes: int
    widths: tuple[int, ...] = (32, 64, 128)
    hidden: int = 128
    attn_dim: int = 64

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        for i, w in enumerate(self.widths):
            x = ConvBlock(w, name=f"block{i}")(x)
        pooled, _ = SpatialAttentionPool(self.attn_dim, name="spatial_attn")(x)
        feats = nn.relu(nn.Dense(self.hidden, kernel_init=xavier, name="fc")(pooled))
        return nn.Dense(self.num_classes, kernel_init=xavier, name="cls")(feats), feats


BASELINES = {"yuan": YuanCNN, "cao": CaoCNN}


@dataclasses.dataclass(frozen=True)
class Baseline:
    """A baseline CNN with the same small interface as `TacMAE` uses in evaluation."""

    name: str
    cfg: BaselineConfig
    image_shape: tuple[int, int, int]
    num_classes: int

    @functools.cached_property
    def module(self) -> nn.Module:
        if self.name not in BASELINES:
            raise TacMAEError(f"unknown baseline '{self.name}' (one of {sorted(BASELINES)})")
        return BASELINES[self.name](self.num_classes, tuple(self.cfg.widths), self.cfg.hidden)

    def init(self, key: jax.Array) -> dict:
        return _init(self, key)

    def apply(self, params: dict, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Images [..., H, W, C] -> (logits [..., classes], features [..., hidden])."""
        lead = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        flat = (flat - self.cfg.pixel_mean) / self.cfg.pixel_std  # as the ViT encoder's input
        logits, feats = self.module.apply({"params": params}, flat)
        return logits.reshape(*lead, -1), feats.reshape(*lead, -1)


_TRAINING_ONLY = ("lr", "weight_decay", "steps")  # fields of BaselineConfig apply never reads


def embed(model: Baseline, params: dict, images: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Jitted (features [B, hidden], logits [B, classes]) of one pass, compiled once per
    architecture whatever the training settings (learning rate, steps) of the run."""
    twin = dataclasses.replace(model, cfg=at_defaults(model.cfg, _TRAINING_ONLY))
    return _embed(twin, params, images)


@functools.partial(jax.jit, static_argnums=0)
def _embed(model: Baseline, params: dict, images: jax.Array) -> tuple[jax.Array, jax.Array]:
    logits, feats = model.apply(params, images)
    return feats, logits


@functools.partial(jax.jit, static_argnums=0)
def _init(model: Baseline, key: jax.Array) -> dict:
    return model.module.init(key, jnp.zeros((1, *model.image_shape), jnp.float32))["params"]
