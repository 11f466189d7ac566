"""The public Python API given wrong or edge-case inputs, as a notebook user would: each case
was found by an API user trial (a deep JAX/Flax/NumPy traceback, or a silently wrong result)."""

import jax
import numpy as np
import pytest

import tacmae_jax as tm
from tacmae_jax.config import kept_count


@pytest.fixture(scope="module")
def tiny():
    """One tiny model (32x32x3, 16 patches of 8x8, 4 classes), its params and two images."""
    cfg = tm.load_config("tiny")
    model = tm.TacMAE.from_config(cfg.model, image_shape=(32, 32, 3), num_classes=4)
    params = model.init(jax.random.key(0))
    images = np.random.default_rng(0).random((2, 32, 32, 3)).astype(np.float32)
    return cfg, model, params, images


@pytest.mark.parametrize(
    "n,ratio,kept", [(10, 0.9, 1), (100, 0.8, 20), (100, 0.9, 10), (60, 0.55, 27), (16, 0.7, 4)]
)
def test_mask_ratio_keeps_the_exact_count(n, ratio, kept):
    """int(N * (1 - ratio)) floored the float error: 10 patches at 0.9 'kept no patch', 100 at
    0.8 kept 19 and masked 81."""
    m = tm.random_masking(jax.random.key(0), n, ratio)
    assert m.ids_keep.shape == (kept,) and int(m.mask.sum()) == n - kept
    assert kept_count(n, ratio) == kept
