"""The reconstruction loss split by contact (evaluation.reconstruction.loss_by_contact)."""

import jax
import numpy as np

from tacmae_jax.evaluation.reconstruction import loss_by_contact
from tacmae_jax.models.tacmae import TacMAE, reconstruct


def _patches(images, p):  # [n, H, W, C] -> [n, N, p*p*C] in row-major patch order, NumPy only
    n, h, w, c = images.shape
    x = images.reshape(n, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(n, (h // p) * (w // p), p * p * c)


def test_loss_by_contact_matches_numpy_and_splits_the_hidden_patches(tiny_cfg):
    model = TacMAE.from_config(tiny_cfg.model, (32, 32, 3), 4)  # norm_pix_loss on, 16 patches
    params = model.init(jax.random.key(0))
    rng = np.random.default_rng(3)
    images = rng.random((5, 32, 32, 3), dtype=np.float32)
    touched = rng.random((5, 16)) < 0.4
    got = loss_by_contact(model, params, images, touched, 0.75, batch_size=4, seed=7)
    # the same masks: batch i uses fold_in(key(seed), i), batches of 4 (the last one padded)
    preds, masks = [], []
    for i, start in enumerate((0, 4)):
        chunk = images[start : start + 4]
        chunk = np.concatenate([chunk, np.repeat(chunk[-1:], 4 - len(chunk), axis=0)])
        pr, m = reconstruct(model, params, chunk, jax.random.fold_in(jax.random.key(7), i), 0.75)
        preds.append(np.asarray(pr)[: len(images[start : start + 4])])
        masks.append(np.asarray(m)[: len(images[start : start + 4])])
    pred, hidden = np.concatenate(preds), np.concatenate(masks) > 0.5
    t = _patches(images.astype(np.float64), 8)
    t = (t - t.mean(-1, keepdims=True)) / np.sqrt(t.var(-1, ddof=1, keepdims=True) + 1e-6)
    err = ((pred - t) ** 2).mean(-1)
    assert hidden.sum(1).tolist() == [12] * 5
    np.testing.assert_allclose(got["rec"], err[hidden].mean(), rtol=1e-5)
    np.testing.assert_allclose(got["rec_touched"], err[hidden & touched].mean(), rtol=1e-5)
    np.testing.assert_allclose(got["rec_untouched"], err[hidden & ~touched].mean(), rtol=1e-5)
    share = (hidden & ~touched).sum() / hidden.sum()
    np.testing.assert_allclose(got["untouched_share"], share)
    assert 0 < share < 1 and got["frames"] == 5
    none = loss_by_contact(model, params, images, np.zeros((5, 16), bool), 0.75, batch_size=4)
    assert np.isnan(none["rec_touched"]) and none["untouched_share"] == 1.0


def test_rec_floor_compares_the_same_presses_with_and_without_noise(
    tmp_path, configs_dir, bench_script
):
    # bench/rec_floor.py: the noise-free twin of a data set holds the same presses (taxim's
    # noise is drawn last), so the targets of a touched patch differ by the noise alone: far
    # less than an untouched patch's, whose clean target is nearly flat, and far below the
    # 2.0 two unrelated standardised patches would differ by.
    from tacmae_jax import config as config_lib

    cfg = config_lib.load_config(str(configs_dir / "tiny.py"))
    row = bench_script("rec_floor").measure(cfg, tmp_path, workers=1)
    assert row["frames"] > 0 and row["patches_touched"] > 0 and row["patches_untouched"] > 0
    assert 0.0 < row["floor_touched"] < row["floor_untouched"] < 1.0
    assert row["floor_touched"] < 0.2
