"""ViT building blocks: the pre-norm transformer block, the encoder over visible patches and
the decoder with mask tokens. Shapes: `[..., tokens, dim]`; any leading axes (none under
`jax.vmap` of a per-example loss, a batch axis elsewhere).

Precision: parameters are float32; `dtype` is the compute dtype. With bfloat16, every dot
takes bf16 operands and accumulates in f32 (`ops.matmul`, `ops.bf16_einsum`), and the
activations between the dots are bf16 where the backend computes in bf16 and f32 on a CPU
(`activation_dtype`). LayerNorm statistics and the softmax run in float32 whatever `dtype` is.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from tacmae_jax import hardware
from tacmae_jax.models import ops as ops_lib
from tacmae_jax.patches import sincos_pos_embed_2d

Dtype = jnp.dtype

xavier = nn.initializers.xavier_uniform()
MASK_TOKEN_INIT = nn.initializers.normal(0.02)
LN_EPS = 1e-6


def activation_dtype(dtype: Dtype) -> Dtype:
    """The dtype of the activations between dots under compute dtype `dtype`: `dtype`, except
    bfloat16 on a CPU, where it is float32. XLA:CPU has no bf16 arithmetic and computes each
    bf16 elementwise op in f32 with a rounding to bf16 after it. In the config-B train step
    (Zen 5) bf16 activations left the bf16 step at 0.97-1.02x of f32; in f32 they made it
    1.07-1.11x faster than that (bench/bf16_step.py; bench/RESULTS.md, "The bf16 step on
    AVX512-BF16"). The dots still take bf16 operands: each casts its own."""
    if jnp.dtype(dtype) == jnp.bfloat16 and not hardware.bf16_elementwise():
        return jnp.dtype(jnp.float32)
    return jnp.dtype(dtype)


class EinsumDense(nn.Module):
    """`nn.Dense`'s parameters (same names, order and init) through `ops.matmul`: gradients
    in the forward's form; with `bf16`, bf16 operands and f32 accumulation in every dot
    (and a result in `activation_dtype(bfloat16)`)."""

    features: int
    bf16: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", xavier, (x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        y = ops_lib.matmul(x, kernel, self.bf16) + bias
        return y.astype(activation_dtype(jnp.bfloat16) if self.bf16 else jnp.float32)


def dense(
    features: int, dtype: Dtype, name: str | None = None, ops: str = "fused"
) -> nn.Module:
    """A Dense layer with the reference MAE init: xavier-uniform weights, zero bias.

    `EinsumDense` in bfloat16, and in float32 under `model.ops = "fused"`; `nn.Dense` (JAX's
    own gradient) under "stock"."""
    if jnp.dtype(dtype) == jnp.bfloat16:
        return EinsumDense(features, True, name=name)
    if ops == "fused":
        return EinsumDense(features, False, name=name)
    return nn.Dense(features, dtype=dtype, kernel_init=xavier, name=name)


class _Affine(nn.Module):
    """The scale and bias of a LayerNorm, under the names `nn.LayerNorm` gives them."""

    ops: str = "fused"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        bias = self.param("bias", nn.initializers.zeros, (x.shape[-1],))
        return ops_lib.get(self.ops).layer_norm(x, scale, bias, LN_EPS)


class LayerNorm(nn.Module):
    """LayerNorm (eps 1e-6) computed in float32, returned in `activation_dtype(dtype)`."""

    dtype: Dtype = jnp.float32
    ops: str = "fused"  # `model.ops`: see models/ops.py

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = activation_dtype(self.dtype)
        return _Affine(self.ops, name="ln")(x.astype(jnp.float32)).astype(act)


class Attention(nn.Module):
    """Multi-head self-attention with one fused qkv projection; `keep [..., N]` (optional)
    hides the tokens where it is False as keys, so the others attend only among themselves."""

    dim: int
    heads: int
    dtype: Dtype = jnp.float32
    ops: str = "fused"

    @nn.compact
    def __call__(self, x: jax.Array, keep: jax.Array | None = None) -> jax.Array:
        act = activation_dtype(self.dtype)
        head_dim = self.dim // self.heads
        qkv = dense(3 * self.dim, self.dtype, "qkv", self.ops)(x)
        # split (its gradient is one concatenate), not index (three pads and a sum)
        split = jnp.split(qkv, 3, axis=-1)
        q, k, v = (t.reshape(*x.shape[:-1], self.heads, head_dim) for t in split)
        q = q * jnp.asarray(head_dim**-0.5, act)
        bf16 = jnp.dtype(self.dtype) == jnp.bfloat16
        if bf16:
            logits = ops_lib.bf16_einsum("...qhd,...khd->...hqk", q, k)
        else:
            logits = jnp.einsum("...qhd,...khd->...hqk", q, k, preferred_element_type=jnp.float32)
        if keep is not None:  # a hidden key gets weight exactly 0 (exp underflows)
            hidden = jnp.finfo(jnp.float32).min
            logits = jnp.where(keep[..., None, None, :], logits, hidden)
        weights = ops_lib.get(self.ops).softmax(logits).astype(act)
        if bf16:
            out = ops_lib.bf16_einsum("...hqk,...khd->...qhd", weights, v).astype(act)
        else:
            out = jnp.einsum("...hqk,...khd->...qhd", weights, v)
        out = out.reshape(*x.shape[:-1], self.dim)
        return dense(self.dim, self.dtype, "proj", self.ops)(out)


class Mlp(nn.Module):
    """Dense -> GELU (exact erf, as timm) -> Dense."""

    dim: int
    hidden: int
    dtype: Dtype = jnp.float32
    ops: str = "fused"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = dense(self.hidden, self.dtype, "fc1", self.ops)(x)
        h = ops_lib.get(self.ops).gelu(h)
        return dense(self.dim, self.dtype, "fc2", self.ops)(h)


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(ln(x)), then x + mlp(ln(x))."""

    dim: int
    heads: int
    mlp_ratio: float = 4.0
    dtype: Dtype = jnp.float32
    ops: str = "fused"

    @nn.compact
    def __call__(self, x: jax.Array, keep: jax.Array | None = None) -> jax.Array:
        x = x + Attention(self.dim, self.heads, self.dtype, self.ops, name="attn")(
            LayerNorm(self.dtype, self.ops, name="norm1")(x), keep
        )
        hidden = int(self.dim * self.mlp_ratio)
        return x + Mlp(self.dim, hidden, self.dtype, self.ops, name="mlp")(
            LayerNorm(self.dtype, self.ops, name="norm2")(x)
        )


def gather_tokens(x_NxD: jax.Array, ids_K: jax.Array) -> jax.Array:
    """x[..., ids, :] along the token axis: [..., N, D], [..., K] -> [..., K, D]."""
    return jnp.take_along_axis(x_NxD, ids_K[..., None], axis=-2)


def masked_mean(latents_KxD: jax.Array, keep_K: jax.Array | None = None) -> jax.Array:
    """float32 mean over the token axis, of the kept tokens only when `keep` is given:
    [..., K, D], [..., K] -> [..., D]."""
    x = latents_KxD.astype(jnp.float32)
    if keep_K is None:
        return jnp.mean(x, axis=-2)
    w = keep_K.astype(jnp.float32)[..., None]
    return jnp.sum(jnp.where(w > 0, x, 0.0), axis=-2) / jnp.maximum(jnp.sum(w, axis=-2), 1.0)


class Encoder(nn.Module):
    """ViT encoder that sees the visible patches only.

    `__call__(patches [..., N, P*P*C], ids_keep [..., K] or None) -> latents [..., K, dim]`.
    With `ids_keep=None` every patch is visible (downstream use, the ViT variant).
    `keep [..., N]` bool is the other way to give a visible set, one that may differ in size
    per sample under one shape: all N tokens are computed, hidden ones are zeroed on input and
    masked out of attention, so a visible token's latent is the one of running on the visible
    patches alone (`ids_keep`); the hidden tokens' latents are meaningless (pool with `keep`).
    """

    grid_hw: tuple[int, int]
    dim: int
    depth: int
    heads: int
    mlp_ratio: float = 4.0
    dtype: Dtype = jnp.float32
    ops: str = "fused"

    def _block(self, i: int) -> Block:
        return Block(self.dim, self.heads, self.mlp_ratio, self.dtype, self.ops, name=f"block{i}")

    @nn.compact
    def __call__(
        self,
        patches: jax.Array,
        ids_keep: jax.Array | None = None,
        keep: jax.Array | None = None,
    ) -> jax.Array:
        act = activation_dtype(self.dtype)
        pos = jnp.asarray(sincos_pos_embed_2d(self.dim, self.grid_hw), act)
        pos = jnp.broadcast_to(pos, (*patches.shape[:-1], self.dim))
        if ids_keep is not None:  # mask the inputs first: embed only the visible patches
            patches, pos = gather_tokens(patches, ids_keep), gather_tokens(pos, ids_keep)
        if keep is not None:  # hidden pixels never enter (not even as 0 x inf in attention)
            patches = jnp.where(keep[..., None], patches, 0)
        x = dense(self.dim, self.dtype, "patch_embed", self.ops)(patches.astype(act)) + pos
        for i in range(self.depth):
            x = self._block(i)(x, keep)
        return LayerNorm(self.dtype, self.ops, name="norm")(x)


class Decoder(nn.Module):
    """MAE decoder: project latents, append mask tokens, unshuffle, add fixed positions,
    transformer blocks, predict every patch's pixels.

    `__call__(latents [..., K, enc_dim], ids_restore [..., N]) -> pred [..., N, patch_dim]`
    (float32). Latents are in the encoder's (shuffled) order; `ids_restore` undoes it.
    """

    grid_hw: tuple[int, int]
    dim: int
    depth: int
    heads: int
    patch_dim: int
    mlp_ratio: float = 4.0
    dtype: Dtype = jnp.float32
    ops: str = "fused"

    def _block(self, i: int) -> Block:
        return Block(self.dim, self.heads, self.mlp_ratio, self.dtype, self.ops, name=f"block{i}")

    @nn.compact
    def __call__(self, latents: jax.Array, ids_restore: jax.Array) -> jax.Array:
        act = activation_dtype(self.dtype)
        x = dense(self.dim, self.dtype, "embed", self.ops)(latents)
        n = ids_restore.shape[-1]
        mask_token = self.param("mask_token", MASK_TOKEN_INIT, (self.dim,))
        fill = jnp.broadcast_to(mask_token.astype(act), (*x.shape[:-2], n - x.shape[-2], self.dim))
        x = gather_tokens(jnp.concatenate([x, fill], axis=-2), ids_restore)
        x = x + jnp.asarray(sincos_pos_embed_2d(self.dim, self.grid_hw), act)
        for i in range(self.depth):
            x = self._block(i)(x)
        x = LayerNorm(self.dtype, self.ops, name="norm")(x)
        return dense(self.patch_dim, self.dtype, "pred", self.ops)(x).astype(jnp.float32)


class Head(nn.Module):
    """The TacMAE head: mean pool over the visible latents, Dense -> ReLU -> Dense (-> ReLU).

    `__call__(latents [..., K, dim], keep [..., K] or None) -> logits [..., num_classes]`
    (float32); with `keep` the pool is over the kept latents only. The paper says each fully
    connected layer is followed by a ReLU; `final_relu=False` drops the last one.
    """

    hidden: int
    num_classes: int
    final_relu: bool = True
    dtype: Dtype = jnp.float32
    ops: str = "fused"

    @nn.compact
    def __call__(self, latents: jax.Array, keep: jax.Array | None = None) -> jax.Array:
        act = activation_dtype(self.dtype)
        pooled = masked_mean(latents, keep).astype(act)
        h = nn.relu(dense(self.hidden, self.dtype, "fc1", self.ops)(pooled))
        logits = dense(self.num_classes, self.dtype, "fc2", self.ops)(h).astype(jnp.float32)
        return nn.relu(logits) if self.final_relu else logits
