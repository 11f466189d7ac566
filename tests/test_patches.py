"""patchify/unpatchify, per-sample masking and sin-cos tables against plain NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tacmae_jax
from tacmae_jax.errors import TacMAEError
from tacmae_jax.patches import (
    batch_masking,
    num_kept,
    patchify,
    random_masking,
    sincos_pos_embed_2d,
    unpatchify,
)


def np_patchify(x, p):
    """Reference: explicit loops, row-major patches, (row, col, channel) inside a patch."""
    b, h, w, c = x.shape
    out = []
    for i in range(h // p):
        for j in range(w // p):
            out.append(x[:, i * p : (i + 1) * p, j * p : (j + 1) * p, :].reshape(b, -1))
    return np.stack(out, axis=1)


@pytest.mark.parametrize("shape,p", [((2, 16, 24, 1), 8), ((3, 12, 8, 6), 4), ((1, 32, 32, 3), 16)])
def test_patchify_matches_numpy_and_round_trips(shape, p):
    x = np.random.default_rng(0).random(shape, dtype=np.float32)
    patches = tacmae_jax.patchify(jnp.asarray(x), p)
    n = (shape[1] // p) * (shape[2] // p)
    assert patches.shape == (shape[0], n, p * p * shape[3])
    np.testing.assert_array_equal(np.asarray(patches), np_patchify(x, p))
    back = tacmae_jax.unpatchify(patches, p, shape[1:])
    np.testing.assert_array_equal(np.asarray(back), x)


def test_patchify_rejects_bad_shapes():
    with pytest.raises(ValueError, match="not divisible"):
        tacmae_jax.patchify(jnp.zeros((1, 30, 32, 3)), 8)
    with pytest.raises(ValueError, match=r"\[B, H, W, C\]"):
        tacmae_jax.patchify(jnp.zeros((30, 32, 3)), 8)
    with pytest.raises(ValueError, match="do not tile"):
        tacmae_jax.unpatchify(jnp.zeros((1, 16, 192)), 8, (32, 32, 1))


def reference_mae_pos_embed(embed_dim, grid_size):
    """facebookresearch/mae util/pos_embed.py, transcribed (np.float -> np.float64)."""

    def from_grid_1d(d, pos):
        omega = np.arange(d // 2, dtype=np.float64)
        omega /= d / 2.0
        omega = 1.0 / 10000**omega
        out = np.einsum("m,d->md", pos.reshape(-1), omega)
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    grid_h = np.arange(grid_size, dtype=np.float32)
    grid_w = np.arange(grid_size, dtype=np.float32)
    grid = np.meshgrid(grid_w, grid_h)  # here w goes first
    grid = np.stack(grid, axis=0).reshape([2, 1, grid_size, grid_size])
    emb_h = from_grid_1d(embed_dim // 2, grid[0])
    emb_w = from_grid_1d(embed_dim // 2, grid[1])
    return np.concatenate([emb_h, emb_w], axis=1)


@pytest.mark.parametrize("dim,g", [(16, 4), (192, 8), (768, 14)])
def test_sincos_matches_reference_mae(dim, g):
    ours = tacmae_jax.sincos_pos_embed_2d(dim, (g, g))
    np.testing.assert_allclose(ours, reference_mae_pos_embed(dim, g), rtol=1e-6, atol=1e-6)


def test_sincos_non_square_grid():
    emb = tacmae_jax.sincos_pos_embed_2d(32, (3, 5))
    assert emb.shape == (15, 32)
    # token (row r, col c) sits at r * 5 + c; x half depends on the column only
    np.testing.assert_allclose(emb[1, :16], emb[6, :16])  # (0,1) and (1,1): same column
    np.testing.assert_allclose(emb[5, 16:], emb[9, 16:])  # (1,0) and (1,4): same row
    assert not np.allclose(emb[0], emb[1])
    with pytest.raises(ValueError, match="divisible by 4"):
        tacmae_jax.sincos_pos_embed_2d(30, (2, 2))


@pytest.mark.parametrize("n", [16, 49, 196])
@pytest.mark.parametrize("ratio", [0.1, 0.7, 0.75, 0.9])
def test_masking_counts(n, ratio):
    m = tacmae_jax.random_masking(jax.random.key(3), n, ratio)
    keep = int(n * (1 - ratio))
    assert m.ids_keep.shape == (keep,)
    assert m.mask.shape == (n,) and m.ids_restore.shape == (n,)
    assert int(m.mask.sum()) == n - keep
    # the kept ids are exactly the unmasked positions
    np.testing.assert_array_equal(np.sort(np.asarray(m.ids_keep)), np.flatnonzero(m.mask == 0))


def test_masks_differ_per_sample_and_restore_inverts():
    keys = jax.random.split(jax.random.key(0), 8)
    m = batch_masking(keys, 49, 0.75)
    assert m.mask.shape == (8, 49)
    masks = np.asarray(m.mask)
    assert len({tuple(r) for r in masks}) == 8
    # ids_restore inverts the shuffle: gathering shuffled tokens by ids_restore gives order
    x = np.arange(49)
    for i in range(8):
        ids_shuffle = np.argsort(np.asarray(m.ids_restore[i]))
        np.testing.assert_array_equal(ids_shuffle[: len(m.ids_keep[i])], m.ids_keep[i])
        np.testing.assert_array_equal(x[ids_shuffle][np.asarray(m.ids_restore[i])], x)


def test_masking_deterministic_for_key():
    a = tacmae_jax.random_masking(jax.random.key(5), 64, 0.7)
    b = tacmae_jax.random_masking(jax.random.key(5), 64, 0.7)
    np.testing.assert_array_equal(a.ids_keep, b.ids_keep)


@pytest.mark.parametrize("ratio", [1.0, -0.1, 1.5, 0.99])
def test_bad_mask_ratio(ratio):
    with pytest.raises(ValueError):
        tacmae_jax.random_masking(jax.random.key(0), 16, ratio)
    assert num_kept(16, 0.0) == 16


def test_building_blocks_name_a_wrong_argument():
    """Found by a user trial: each of these ended in a JAX or NumPy error."""
    key = jax.random.key(0)
    cases = [
        (lambda: batch_masking(key, 16, 0.5), r"one key per sample, \[B\]"),
        (lambda: random_masking(0, 16, 0.5), "key: a jax.random key"),
        (lambda: random_masking(key, 16.0, 0.5), "num_patches: an int, got float"),
        (lambda: sincos_pos_embed_2d(32, 4), r"grid_hw: the patch grid \(rows, columns\)"),
        (lambda: unpatchify(np.zeros((16, 192)), 8, (32, 32, 3)), r"patches \[B, N, P\*P\*C\]"),
        (lambda: unpatchify(np.zeros((1, 16, 192)), 8, (32, 32)), r"image_shape \(H, W, C\)"),
    ]
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle):
            call()
    images = list(np.zeros((2, 32, 32, 3), np.float32))
    assert patchify(images, 8).shape == (2, 16, 192)  # a list of images
    raw = jax.random.split(jax.random.PRNGKey(0), 3)  # raw uint32 keys [B, 2] still work
    assert batch_masking(raw, 16, 0.5).mask.shape == (3, 16)
    assert batch_masking(list(jax.random.split(key, 2)), 16, 0.5).mask.shape == (2, 16)
    assert random_masking(key, jnp.int32(16), 0.5).mask.shape == (16,)  # a concrete scalar
    with pytest.raises(TacMAEError) as e:
        sincos_pos_embed_2d(32, np.zeros((3, 3)))
    assert "\n" not in str(e.value)
