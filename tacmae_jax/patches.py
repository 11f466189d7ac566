"""Pure functions on patches: patchify/unpatchify, per-sample random masking, 2-D sin-cos tables.

Shapes are written in names: `images_BxHxWxC`, `patches_BxNxD` with `D = P * P * C` and
patches in row-major order (left to right, then top to bottom), as the reference MAE.
"""

from __future__ import annotations

import operator
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tacmae_jax.config import kept_count
from tacmae_jax.errors import TacMAEError


def whole(value, what: str, least: int | None = 1) -> int:
    """`value` as an int: an int (NumPy's too) or a float of a whole value (H / P), at least
    `least`; anything else (7.5, "8", None, True, a tuple) is a one-line `TacMAEError`."""
    try:
        if isinstance(value, (bool, np.bool_, str, bytes)) or np.ndim(value) != 0:
            raise TypeError
        if isinstance(value, (float, np.floating)):
            if not float(value).is_integer():
                raise TypeError
            number = int(value)
        else:
            number = operator.index(value)
    except (TypeError, ValueError, OverflowError):
        raise TacMAEError(
            f"{what}: a whole number, got {type(value).__name__} {value!r}"[:200]
        ) from None
    if least is not None and number < least:
        raise TacMAEError(f"{what}: at least {least}, got {number}")
    return number


def grid_shape(image_hw: tuple[int, int], patch_size: int) -> tuple[int, int]:
    """(H // P, W // P), or a `TacMAEError` if H or W is not divisible by P."""
    h, w = image_hw
    patch_size = whole(patch_size, "patch size")
    if h % patch_size or w % patch_size:
        raise TacMAEError(f"image size {h}x{w} is not divisible by the patch size {patch_size}")
    return h // patch_size, w // patch_size


def patchify(images_BxHxWxC: jax.Array, patch_size: int) -> jax.Array:
    """[B, H, W, C] -> [B, N, P*P*C], N = (H/P) * (W/P); within a patch (row, col, channel)."""
    if not hasattr(images_BxHxWxC, "ndim"):  # a list of images
        images_BxHxWxC = jnp.asarray(images_BxHxWxC)
    if images_BxHxWxC.ndim != 4:
        raise TacMAEError(f"patchify expects [B, H, W, C] images, got shape {images_BxHxWxC.shape}")
    b, h, w, c = images_BxHxWxC.shape
    gh, gw = grid_shape((h, w), patch_size)
    p = h // gh
    x = images_BxHxWxC.reshape(b, gh, p, gw, p, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, gh * gw, p * p * c)


def unpatchify(
    patches_BxNxD: jax.Array, patch_size: int, image_shape: tuple[int, int, int]
) -> jax.Array:
    """Exact inverse of `patchify`: [B, N, P*P*C] -> [B, H, W, C] for `image_shape` (H, W, C)."""
    if not hasattr(patches_BxNxD, "ndim"):  # a list of patch arrays
        patches_BxNxD = jnp.asarray(patches_BxNxD)
    if np.ndim(image_shape) != 1 or len(image_shape) != 3 or patches_BxNxD.ndim != 3:
        raise TacMAEError(
            f"unpatchify takes patches [B, N, P*P*C] (got shape {patches_BxNxD.shape}) and an "
            f"image_shape (H, W, C) (got {np.shape(image_shape)} values)"
        )
    h, w, c = (whole(s, "image_shape (H, W, C)") for s in image_shape)
    gh, gw = grid_shape((h, w), patch_size)
    b, n, d = patches_BxNxD.shape
    p = h // gh
    if n != gh * gw or d != p * p * c:
        raise TacMAEError(
            f"patches of shape {patches_BxNxD.shape} do not tile an image of shape {image_shape} "
            f"with patch size {p}"
        )
    x = patches_BxNxD.reshape(b, gh, gw, p, p, c)
    x = x.transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h, w, c)


class Mask(NamedTuple):
    """One sample's mask. `ids_keep` [K] visible patch indices (in shuffled order),
    `mask` [N] 1.0 where masked, `ids_restore` [N] the inverse permutation."""

    ids_keep: jax.Array
    mask: jax.Array
    ids_restore: jax.Array


def checked_ratio(mask_ratio: float) -> float:
    """A mask ratio as a float, or a one-line `TacMAEError`: a Python (or concrete NumPy / JAX)
    number; not a bool, a string, None or a traced value (it sets a shape: the kept count)."""
    if isinstance(mask_ratio, jax.core.Tracer):
        raise TacMAEError(
            "mask ratio: a Python number (it sets how many patches stay visible, a static "
            "shape), got a traced array"
        )
    try:
        if isinstance(mask_ratio, (bool, np.bool_, str, bytes)) or np.ndim(mask_ratio) != 0:
            raise TypeError
        return float(mask_ratio)
    except (TypeError, ValueError):
        shape = f" of shape {np.shape(mask_ratio)}" if np.ndim(mask_ratio) else ""
        raise TacMAEError(
            f"mask ratio: a number in [0, 1), got {type(mask_ratio).__name__} {mask_ratio!r}"
            f"{shape}"[:200]
        ) from None


def num_kept(num_patches: int, mask_ratio: float) -> int:
    """K = floor(N * (1 - ratio)) (the reference floors the kept count; `config.kept_count`
    forgives the product's float error); errors if K < 1."""
    mask_ratio = checked_ratio(mask_ratio)
    if not 0.0 <= mask_ratio < 1.0:
        raise TacMAEError(f"mask ratio {mask_ratio} is outside [0, 1)")
    if num_patches < 1:
        raise TacMAEError(f"num_patches: at least 1, got {num_patches}")
    keep = kept_count(num_patches, mask_ratio)
    if keep < 1:
        raise TacMAEError(f"mask ratio {mask_ratio} keeps no patch out of {num_patches}")
    return keep


def check_key(key, what: str, several: str) -> None:
    """One jax.random key, typed (`jax.random.key`, shape ()) or raw (`jax.random.PRNGKey`,
    uint32 [k]), or a one-line `TacMAEError` starting with `what`; `several` says what to do
    with a batch of keys. Static shapes and dtypes only: it works on traced keys."""
    if not hasattr(key, "dtype"):
        raise TacMAEError(f"{what}: a jax.random key (jax.random.key(0)), got {type(key).__name__}")
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if typed and key.ndim == 0 or not typed and key.dtype == np.uint32 and key.ndim == 1:
        return
    if typed and key.ndim == 1 or not typed and key.dtype == np.uint32 and key.ndim == 2:
        raise TacMAEError(f"{what}: one jax.random key, got {key.shape[0]} of them; {several}")
    raise TacMAEError(
        f"{what}: a jax.random key (jax.random.key(0)), got {key.dtype} of shape {tuple(key.shape)}"
    )


def random_masking(key: jax.Array, num_patches: int, mask_ratio: float) -> Mask:
    """One sample's random mask from a `jax.random` permutation (vmap over keys for a batch).

    `num_patches` and `mask_ratio` are static Python numbers; a ratio outside [0, 1) or one
    that keeps no patch raises `TacMAEError` (a `ValueError`).
    """
    try:
        if isinstance(num_patches, (bool, float)) or np.ndim(num_patches) != 0:
            raise TypeError
        num_patches = operator.index(num_patches)
    except TypeError:
        raise TacMAEError(
            f"num_patches: an int, got {type(num_patches).__name__} {np.shape(num_patches)}"
        ) from None
    check_key(key, "key", "batch_masking(keys, ...) takes one per sample")
    keep = num_kept(num_patches, mask_ratio)
    noise = jax.random.bits(key, (num_patches,), jnp.uint32)  # as the reference: argsort(noise)
    ids_shuffle = jnp.argsort(noise)
    ids_restore = jnp.argsort(ids_shuffle)
    mask = (ids_restore >= keep).astype(jnp.float32)
    return Mask(ids_keep=ids_shuffle[:keep], mask=mask, ids_restore=ids_restore)


def batch_masking(keys_B: jax.Array, num_patches: int, mask_ratio: float) -> Mask:
    """`random_masking` vmapped over one key per sample: fields gain a leading batch axis."""
    if isinstance(keys_B, (list, tuple)) and len(keys_B):  # a list of keys
        keys_B = jnp.stack(keys_B)
    typed = hasattr(keys_B, "dtype") and jax.dtypes.issubdtype(keys_B.dtype, jax.dtypes.prng_key)
    raw = hasattr(keys_B, "dtype") and keys_B.dtype == np.uint32
    if not (typed and keys_B.ndim == 1 or raw and keys_B.ndim == 2):
        dtype = f"{keys_B.dtype} " if hasattr(keys_B, "dtype") else ""
        raise TacMAEError(
            "batch_masking takes one key per sample, [B] (jax.random.split(key, B)); got "
            f"{dtype}{type(keys_B).__name__} of shape {getattr(keys_B, 'shape', None)}"
        )
    return jax.vmap(lambda k: random_masking(k, num_patches, mask_ratio))(keys_B)


def full_mask(num_patches: int) -> Mask:
    """The no-masking case (all patches visible, in order), for evaluation and the ViT variant."""
    ids = jnp.arange(num_patches)
    return Mask(ids_keep=ids, mask=jnp.zeros((num_patches,), jnp.float32), ids_restore=ids)


def _sincos_1d(dim: int, pos: np.ndarray) -> np.ndarray:
    """[M] positions -> [M, dim]: sin on the first half, cos on the second (reference MAE)."""
    omega = np.arange(dim // 2, dtype=np.float64) / (dim / 2.0)
    omega = 1.0 / 10000**omega
    out = np.einsum("m,d->md", pos.reshape(-1).astype(np.float64), omega)
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def sincos_pos_embed_2d(dim: int, grid_hw: tuple[int, int]) -> np.ndarray:
    """Fixed 2-D sin-cos position table [gh * gw, dim] (float32), row-major like `patchify`.

    The first half of the channels encodes the column (x), the second half the row (y),
    which reproduces the reference MAE's `get_2d_sincos_pos_embed` on square grids.
    """
    dim = whole(dim, "dim", least=4)
    if dim % 4:
        raise TacMAEError(f"sin-cos position embeddings need a width divisible by 4, got {dim}")
    if np.ndim(grid_hw) != 1 or len(grid_hw) != 2:
        raise TacMAEError(
            f"grid_hw: the patch grid (rows, columns), got {type(grid_hw).__name__} of shape "
            f"{np.shape(grid_hw)}"
        )
    gh, gw = (whole(n, "grid_hw (rows, columns)") for n in grid_hw)
    rows, cols = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
    emb = np.concatenate([_sincos_1d(dim // 2, cols), _sincos_1d(dim // 2, rows)], axis=1)
    return emb.astype(np.float32)
