"""GELU, softmax and LayerNorm of the ViT, behind the `model.ops` switch.

`fused` (the default): hand-written gradients that keep one residual each. Autodiff of the
plain formulas saves every intermediate for the backward pass (the erf GELU four arrays of
the MLP's hidden size, the softmax two of the attention's, a LayerNorm four of the model's
width); these save only what their gradient needs and recompute the rest, which is cheap
elementwise work. `stock`: `jax.nn.gelu`, `jax.nn.softmax` and the LayerNorm formula, all
differentiated by JAX. Both compute the same values (tests/test_ops.py); bench/RESULTS.md
has the speed and memory of each.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Iterator
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from tacmae_jax import hardware

SQRT_HALF = 1 / math.sqrt(2)
INV_SQRT_2PI = 1 / math.sqrt(2 * math.pi)


@jax.custom_vjp
def gelu(x: jax.Array) -> jax.Array:
    """Exact GELU `x * Phi(x)` with erf (`jax.nn.gelu` uses erfc, slower on CPUs)."""
    return x * (0.5 + 0.5 * jax.lax.erf(x * jnp.asarray(SQRT_HALF, x.dtype)))


def _gelu_fwd(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    return gelu(x), x


def _gelu_bwd(x: jax.Array, g: jax.Array) -> tuple[jax.Array]:
    cdf = 0.5 + 0.5 * jax.lax.erf(x * jnp.asarray(SQRT_HALF, x.dtype))
    pdf = jnp.exp(-0.5 * x * x) * jnp.asarray(INV_SQRT_2PI, x.dtype)
    return (g * (cdf + x * pdf),)


gelu.defvjp(_gelu_fwd, _gelu_bwd)


@jax.custom_vjp
def softmax(x: jax.Array) -> jax.Array:
    """Softmax over the last axis (saves only its output for the gradient)."""
    return jax.nn.softmax(x, axis=-1)


def _softmax_fwd(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    y = softmax(x)
    return y, y


def _softmax_bwd(y: jax.Array, g: jax.Array) -> tuple[jax.Array]:
    return (y * (g - jnp.sum(g * y, axis=-1, keepdims=True)),)


softmax.defvjp(_softmax_fwd, _softmax_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
    """LayerNorm over the last axis of a float32 `x` (centred variance): `xhat * scale + bias`."""
    return _layer_norm_fwd(x, scale, bias, eps)[0]


def _layer_norm_fwd(x, scale, bias, eps):
    centred = x - jnp.mean(x, axis=-1, keepdims=True)
    rstd = jax.lax.rsqrt(jnp.mean(centred * centred, axis=-1, keepdims=True) + eps)
    xhat = centred * rstd
    return xhat * scale + bias, (xhat, rstd, scale)


def _layer_norm_bwd(eps, res, g):
    xhat, rstd, scale = res
    lead = tuple(range(g.ndim - 1))
    d_scale, d_bias = jnp.sum(g * xhat, axis=lead), jnp.sum(g, axis=lead)
    gx = g * scale
    mean_gx = jnp.mean(gx, axis=-1, keepdims=True)
    mean_gx_xhat = jnp.mean(gx * xhat, axis=-1, keepdims=True)
    return rstd * (gx - mean_gx - xhat * mean_gx_xhat), d_scale, d_bias


layer_norm.defvjp(_layer_norm_fwd, _layer_norm_bwd)


def stock_gelu(x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=False)


def stock_softmax(x: jax.Array) -> jax.Array:
    return jax.nn.softmax(x, axis=-1)


def stock_layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float) -> jax.Array:
    return _layer_norm_fwd(x, scale, bias, eps)[0]


class Ops(NamedTuple):
    gelu: object
    softmax: object
    layer_norm: object


OPS = {
    "fused": Ops(gelu, softmax, layer_norm),
    "stock": Ops(stock_gelu, stock_softmax, stock_layer_norm),
}


def get(name: str) -> Ops:
    """The ops of the `model.ops` setting `name` (fused | stock)."""
    try:
        return OPS[name]
    except KeyError:
        raise ValueError(f"model.ops: '{name}' is not one of {', '.join(OPS)}") from None


# -- bfloat16 matmuls -----------------------------------------------------------------------
# XLA:CPU runs a dot on the CPU's bf16 matrix units (AMX, AVX512-BF16) only when both
# operands are bf16 and the result is f32 (`preferred_element_type`). Autodiff of such a dot
# gives transposed dots with an f32 cotangent, which fall back to the slow path; the VJPs
# below cast the cotangent to bf16 and write each gradient dot in the forward's form.
# XLA:CPU runs such a dot only inside a library fusion (YNNPACK); a dot left to its own
# kernel fails at run time ("Unsupported element type for DotThunk::Execute: BF16 x BF16 =
# F32"). Every dot does on a CPU without bf16 units; on one with AVX512-BF16 but no AMX
# (AMD Zen 5), XLA 0.10.2 left attention's batched key-gradient dot to its own kernel (and
# turned the 2-D weight gradients it did not fuse into f32 dots itself: `_weight_grad` below
# writes them so that it fuses them). So where
# `hardware.bf16_dots_run` says no (every dot on a CPU without bf16 units, a dot with batch
# axes on any CPU), the bf16-rounded operands go into an f32 dot: the same products and
# f32 sums, at float32 speed. Attention's batched dots are 4% of the step's FLOPs at mask
# 0.1 (bench/RESULTS.md, "Every dot of the step").


def _has_batch_axes(spec: str) -> bool:
    ins, out = spec.split("->")
    a, b = ins.split(",")
    return bool(set(a.lstrip(".")) & set(b.lstrip(".")) & set(out.lstrip(".")))


def _dot(spec: str, a: jax.Array, b: jax.Array, bf16: bool) -> jax.Array:
    if bf16:
        a, b = a.astype(jnp.bfloat16), b.astype(jnp.bfloat16)
        if not hardware.bf16_dots_run(batched=_has_batch_axes(spec)):
            a, b = a.astype(jnp.float32), b.astype(jnp.float32)
    return jnp.einsum(spec, a, b, preferred_element_type=jnp.float32)


# A weight gradient `x^T g` contracts the rows of x [M, K] and g [M, N]. As one 2-D dot with
# both operands contracted on their leading axis, XLA:CPU 0.10.2 on an AVX512-BF16 CPU (AMD
# Zen 5) took it out of its YNNPACK fusions and ran it as an f32 dot with converts around it;
# the same sum split into chunks of rows, `cmk,cmn->kn` (two contracted axes), runs on the bf16
# units. In the config-B train step (batch 32, bf16, Zen 5) that made the step 1.23x / 1.15x
# / 1.17x faster at mask 0.1 / 0.7 / 0.9 (bench/bf16_step.py; bench/RESULTS.md, "The bf16
# step on AVX512-BF16"); chunks of 32 or 128 rows were within 0.06 of 64. Not every M is a
# multiple of 64 (the encoder's 19 visible tokens x 32 = 608 at mask 0.7), so the chunk is
# the largest power of two from 8 to 64 that divides M (608: 32), else the 2-D dot (so with
# `train.microbatches=8`, 76 encoder rows a microbatch, the 2-D dot); chunks of 8 or 16 rows
# are not measured. CPU only: the evidence is XLA:CPU's. On AMX too: issue 16 measured the
# chunked form of `x^T g` alone on an AMX Xeon at 315-783 GFLOP/s against 106-155 for the
# 2-D dot (c = 32 ... 256); the whole step with chunks is not measured on AMX.
WEIGHT_GRAD_CHUNK = 64
_MIN_CHUNK = 8  # below this the plain 2-D dot


def _row_chunk(m: int) -> int:
    c = WEIGHT_GRAD_CHUNK
    while c >= _MIN_CHUNK and m % c:
        c //= 2
    return c if c >= _MIN_CHUNK else 0


def weight_grads_chunked(bf16: bool) -> bool:
    """Whether `_weight_grad` contracts chunks of rows by default: bf16 on a CPU with bf16
    matrix units (see above)."""
    return bf16 and hardware.backend() == "cpu" and hardware.bf16_matmul_units()


def _weight_grad(x: jax.Array, g: jax.Array, bf16: bool, chunk: int | None = None) -> jax.Array:
    """`x^T g` over every leading axis: x [..., K], g [..., N] -> f32 [K, N], as one 2-D dot,
    or as a contraction over chunks of `chunk` rows (by default `_row_chunk` rows where
    `weight_grads_chunked`)."""
    x, g = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])
    if chunk is None:
        chunk = _row_chunk(x.shape[0]) if weight_grads_chunked(bf16) else 0
    if not chunk:
        return _dot("mk,mn->kn", x, g, bf16)
    x, g = x.reshape(-1, chunk, x.shape[-1]), g.reshape(-1, chunk, g.shape[-1])
    return _dot("cmk,cmn->kn", x, g, bf16)


def _grad_specs(spec: str) -> tuple[str, str, str]:
    ins, out = spec.split("->")
    a, b = ins.split(",")
    return a, b, out


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 3))
def vjp_einsum(spec: str, a: jax.Array, b: jax.Array, bf16: bool = False) -> jax.Array:
    """`einsum(spec, a, b)` -> f32 whose gradients are einsums of the forward's form (no
    transposed copy of an operand; a weight gradient `...k,...n->kn` as one contraction over
    all rows, `_weight_grad`), and with `bf16`, bf16 operands and f32 accumulation in all
    three dots.

    Every index of `spec` must appear in two of its three terms (a contraction, a batch or
    an output index), so that each gradient is an einsum of the same kind."""
    return _dot(spec, a, b, bf16)


def _vjp_einsum_fwd(spec, a, b, bf16):
    return vjp_einsum(spec, a, b, bf16), (a, b)


def _vjp_einsum_bwd(spec, bf16, res, g):
    a, b = res
    sa, sb, so = _grad_specs(spec)
    da = _dot(f"{so},{sb}->{sa}", g, b, bf16)
    if sb == "kn" and sa[-1:] == "k" and so[-1:] == "n" and sa[:-1] == so[:-1]:
        db = _weight_grad(a, g, bf16)  # a weight gradient: one contraction over every row
    else:
        db = _dot(f"{sa},{so}->{sb}", a, g, bf16)
    return da.astype(a.dtype), db.astype(b.dtype)


vjp_einsum.defvjp(_vjp_einsum_fwd, _vjp_einsum_bwd)


def bf16_einsum(spec: str, a: jax.Array, b: jax.Array) -> jax.Array:
    """`vjp_einsum` on bf16 operands with f32 accumulation, forward and backward."""
    return vjp_einsum(spec, a, b, True)


_PER_EXAMPLE = {"depth": 0}  # > 0 while a per-example loss is traced under a batch vmap


@contextlib.contextmanager
def per_example_vmap() -> Iterator[None]:
    """Mark the tracing of a loss that `jax.vmap` maps over examples with shared params
    (`train.step.update` does): inside it, `matmul` batches its weight gradient."""
    _PER_EXAMPLE["depth"] += 1
    try:
        yield
    finally:
        _PER_EXAMPLE["depth"] -= 1


def _einsum_matmul(x: jax.Array, w: jax.Array, bf16: bool) -> jax.Array:
    lead = "".join(chr(ord("a") + i) for i in range(x.ndim - 1))
    return vjp_einsum(f"{lead}k,kn->{lead}n", x, w, bf16)


def _shared_weight_matmul(bf16: bool):
    """`_einsum_matmul` whose vmap over examples with one weight folds the example axis into
    x's leading axes (so the weight gradient stays one dot)."""

    @custom_vmap
    def mm(x: jax.Array, w: jax.Array) -> jax.Array:
        return _einsum_matmul(x, w, bf16)

    @mm.def_vmap
    def _rule(axis_size: int, in_batched: list, x: jax.Array, w: jax.Array):
        x_batched, w_batched = in_batched
        if not x_batched:
            x = jnp.broadcast_to(x, (axis_size, *x.shape))
        if not w_batched:
            return _einsum_matmul(x, w, bf16), True
        return jax.vmap(lambda u, v: _einsum_matmul(u, v, bf16))(x, w), True  # per replica

    return mm


_SHARED = {True: _shared_weight_matmul(True), False: _shared_weight_matmul(False)}


def matmul(x: jax.Array, w: jax.Array, bf16: bool = False) -> jax.Array:
    """`x [..., K] @ w [K, N]` -> f32 [..., N] (the Dense layers' dot) through `vjp_einsum`.

    Its weight gradient contracts every leading axis of `x` at once (`...k,...n->kn`).
    Inside `per_example_vmap()` the example axis of `jax.vmap` becomes one more such axis
    (a `custom_vmap` rule), so the weight gradient stays one dot over the batch's tokens
    instead of one small dot per example and a sum. (`custom_vmap` has no reverse mode of
    its own outside a vmap, hence the explicit marker.)"""
    if _PER_EXAMPLE["depth"]:
        return _SHARED[bf16](x, w)
    return _einsum_matmul(x, w, bf16)

