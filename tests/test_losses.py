"""Loss values against plain NumPy on fixed inputs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tacmae_jax import losses


def np_masked_mse(pred, target, mask, norm_pix):
    if norm_pix:
        mean = target.mean(-1, keepdims=True)
        var = target.var(-1, ddof=1, keepdims=True)
        target = (target - mean) / np.sqrt(var + 1e-6)
    per_patch = ((pred - target) ** 2).mean(-1)
    return (per_patch * mask).sum() / mask.sum()


@pytest.mark.parametrize("norm_pix", [False, True])
def test_masked_mse_matches_numpy(norm_pix):
    rng = np.random.default_rng(0)
    pred = rng.standard_normal((16, 12)).astype(np.float32)
    target = rng.random((16, 12)).astype(np.float32)
    mask = (rng.random(16) < 0.7).astype(np.float32)
    got = float(
        losses.masked_mse(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask), norm_pix)
    )
    np.testing.assert_allclose(got, np_masked_mse(pred, target, mask, norm_pix), rtol=1e-5)


def test_golden_value():
    # hand-computed: patch 0 masked, error 1 everywhere -> 1; patch 1 visible (ignored)
    pred = jnp.array([[1.0, 1.0], [9.0, 9.0]])
    target = jnp.zeros((2, 2))
    assert float(losses.masked_mse(pred, target, jnp.array([1.0, 0.0]))) == 1.0
    # norm_pix on target [0, 2]: mean 1, unbiased var 2 -> [-1, 1] / sqrt(2 + 1e-6)
    t = jnp.array([[0.0, 2.0]])
    np.testing.assert_allclose(
        losses.normalize_targets(t), [[-1 / np.sqrt(2 + 1e-6), 1 / np.sqrt(2 + 1e-6)]], rtol=1e-6
    )


def test_reconstruction_ignores_visible_patches():
    rng = np.random.default_rng(1)
    pred = jnp.asarray(rng.standard_normal((10, 6)), jnp.float32)
    target = jnp.asarray(rng.random((10, 6)), jnp.float32)
    mask = jnp.asarray([1, 0, 1, 0, 0, 1, 1, 0, 1, 0], jnp.float32)
    visible = (1 - mask)[:, None]
    changed = pred + visible * 100.0
    a = losses.masked_mse(pred, target, mask)
    b = losses.masked_mse(changed, target, mask)
    assert float(a) == pytest.approx(float(b), rel=1e-6)
    g = jax.grad(lambda p: losses.masked_mse(p, target, mask))(pred)
    assert np.all(np.asarray(g)[np.asarray(mask) == 0] == 0)


def test_unnormalize_inverts_normalize():
    t = jnp.asarray(np.random.default_rng(2).random((5, 8)), jnp.float32)
    back = losses.unnormalize_pred(losses.normalize_targets(t), t)
    np.testing.assert_allclose(np.asarray(back), np.asarray(t), atol=1e-5)


def test_cross_entropy_and_total_match_numpy():
    logits = np.array([[2.0, 0.5, -1.0], [0.0, 0.0, 3.0]], np.float32)
    labels = np.array([0, 1])
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    expected = -logp[np.arange(2), labels]
    np.testing.assert_allclose(
        losses.cross_entropy(jnp.asarray(logits), jnp.asarray(labels)), expected, rtol=1e-6
    )
    assert float(losses.total_loss(jnp.float32(0.3), jnp.float32(2.0), 1.0, 0.01)) == pytest.approx(
        0.32
    )
