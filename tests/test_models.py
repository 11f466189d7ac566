"""Model invariants: the encoder sees visible patches only; the head pools visible latents."""

import dataclasses
import functools
import operator

import chex
import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tacmae_jax
from tacmae_jax import config
from tacmae_jax.evaluation import extract_visible
from tacmae_jax.models import tacmae as tacmae_mod
from tacmae_jax.models.tacmae import TacMAE, count_params
from tacmae_jax.patches import random_masking


@pytest.fixture(scope="module")
def model_and_params(tiny_cfg):
    model = TacMAE.from_config(tiny_cfg.model, (32, 32, 3), 4)
    return model, model.init(jax.random.key(0))


def _masked_pixels(model, mask_N):
    """[H, W, 1] array that is 1 on the pixels of masked patches."""
    ones = jnp.broadcast_to(mask_N[:, None], (model.num_patches, model.patch_dim))
    return model.unpatchify(ones[None])[0]


def test_shapes(model_and_params):
    model, params = model_and_params
    x = jnp.zeros((5, 32, 32, 3))
    m = random_masking(jax.random.key(1), model.num_patches, 0.75)
    ids = jnp.broadcast_to(m.ids_keep, (5, 4))
    lat = model.encode(params["encoder"], x, ids)
    assert lat.shape == (5, 4, 32)
    pred = model.decode(params["decoder"], lat, jnp.broadcast_to(m.ids_restore, (5, 16)))
    assert pred.shape == (5, 16, 8 * 8 * 3)
    assert model.classify(params["head"], lat).shape == (5, 4)
    assert tacmae_jax.encode_features(model, params["encoder"], x).shape == (5, 32)
    assert set(params) == {"encoder", "decoder", "head"}


def test_encoder_and_head_ignore_masked_patches(model_and_params):
    model, params = model_and_params
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.random((32, 32, 3), dtype=np.float32))
    m = random_masking(jax.random.key(2), model.num_patches, 0.7)
    hidden = _masked_pixels(model, m.mask)
    y = x + hidden * jnp.asarray(rng.standard_normal((32, 32, 3)), jnp.float32) * 5.0
    assert not np.allclose(x, y)
    lat_x = model.encode(params["encoder"], x, m.ids_keep)
    lat_y = model.encode(params["encoder"], y, m.ids_keep)
    np.testing.assert_array_equal(np.asarray(lat_x), np.asarray(lat_y))
    np.testing.assert_array_equal(
        np.asarray(model.classify(params["head"], lat_x)),
        np.asarray(model.classify(params["head"], lat_y)),
    )

    # gradients w.r.t. masked pixels are exactly zero, w.r.t. visible ones not
    def f(img):
        lat = model.encode(params["encoder"], img, m.ids_keep)
        return jnp.sum(model.classify(params["head"], lat)) + jnp.sum(lat**2)

    g = np.asarray(jax.grad(f)(x))
    assert np.all(g[np.asarray(hidden) == 1] == 0)
    assert np.any(g[np.asarray(hidden) == 0] != 0)


def test_keep_mask_matches_running_on_the_visible_patches_alone(model_and_params):
    """A per-sample visible set of any size under one shape (`keep`) gives the pooled
    features and logits of a plain gather of exactly those patches, sample by sample, and
    none of the hidden patches' pixels reach them."""
    model, params = model_and_params
    rng = np.random.default_rng(3)
    x = rng.random((4, 32, 32, 3), dtype=np.float32)
    keep = np.zeros((4, model.num_patches), bool)
    for i, k in enumerate((3, 3, 9, 16)):  # sizes differ within the batch
        keep[i, rng.choice(model.num_patches, k, replace=False)] = True
    feats = np.asarray(tacmae_jax.encode_features(model, params["encoder"], x, keep))
    logits = np.asarray(tacmae_jax.predict_logits(model, params, x, keep))

    @jax.jit
    def gathered(images, ids):  # the plain path: exactly the visible patches, [B, K] ids
        lat = model.encode(params["encoder"], images, ids)
        return jnp.mean(lat, axis=-2), model.classify(params["head"], lat)

    for rows in ([0, 1], [2]):  # one call per visible-set size
        ids = np.stack([np.flatnonzero(keep[i]) for i in rows])
        want_f, want_l = gathered(x[rows], ids)
        np.testing.assert_allclose(feats[rows], np.asarray(want_f), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(logits[rows], np.asarray(want_l), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(  # every patch kept: the all-patch features
        feats[3],
        np.asarray(tacmae_jax.encode_features(model, params["encoder"], x))[3],
        rtol=1e-5,
        atol=1e-6,
    )
    hidden = np.asarray(model.unpatchify(jnp.asarray(~keep[..., None] * np.ones(model.patch_dim))))
    y = np.where(hidden > 0, 1e3 * rng.standard_normal(x.shape), x).astype(np.float32)
    np.testing.assert_array_equal(
        feats, np.asarray(tacmae_jax.encode_features(model, params["encoder"], y, keep))
    )
    np.testing.assert_array_equal(
        logits, np.asarray(tacmae_jax.predict_logits(model, params, y, keep))
    )


def test_embed_on_visible_tokens_matches_the_keep_mask_path(model_and_params):
    """`embed` (one pass: pooled features and the head's logits) on each image's visible
    tokens, batched by `extract_visible` with padding tokens, gives what `encode_features` /
    `predict_logits` give with the full-length `keep` mask, row by row; on all patches, the
    same; the variants and mask ratios of one encoder share its compiled program."""
    model, params = model_and_params
    rng = np.random.default_rng(5)
    x = rng.random((9, 32, 32, 3), dtype=np.float32)
    keep = rng.random((9, model.num_patches)) < rng.choice([0.2, 0.5, 1.0], 9)[:, None]
    want_f = np.asarray(tacmae_jax.encode_features(model, params["encoder"], x, keep))
    want_l = np.asarray(tacmae_jax.predict_logits(model, params, x, keep))
    fn = functools.partial(tacmae_mod.embed, model, params)
    feats, logits = extract_visible(fn, x, keep, 4)
    np.testing.assert_allclose(feats, want_f, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(logits, want_l, rtol=1e-5, atol=1e-5)
    f_all, l_all = fn(x)
    np.testing.assert_allclose(
        f_all, tacmae_jax.encode_features(model, params["encoder"], x), rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(
        l_all, tacmae_jax.predict_logits(model, params, x), rtol=1e-6, atol=1e-6
    )

    def variant(**kw):
        return dataclasses.replace(model, cfg=dataclasses.replace(model.cfg, **kw))

    no_head = tacmae_mod.embed(variant(variant="mae"), {"encoder": params["encoder"]}, x)
    assert no_head[1] is None
    np.testing.assert_allclose(no_head[0], f_all, rtol=1e-6, atol=1e-6)
    twins = {
        tacmae_mod.encoding_twin(variant(**kw))
        for kw in ({}, {"variant": "vit"}, {"variant": "mae", "mask_ratio": 0.9})
    }
    assert len(twins) == 1
    assert tacmae_mod.encoding_twin(variant(head_hidden=7)) not in twins


def test_decoder_unshuffles_to_patch_order(model_and_params):
    """A latent moved to another shuffle slot comes back at the same patch position."""
    model, params = model_and_params
    n = model.num_patches
    lat = jax.random.normal(jax.random.key(0), (n, 32))
    ids = jnp.arange(n)
    perm = jax.random.permutation(jax.random.key(1), n)
    out_plain = model.decode(params["decoder"], lat, ids)
    # the latent for patch i sits in slot argsort(perm)[i]... i.e. shuffled order perm
    out_perm = model.decode(params["decoder"], lat[perm], jnp.argsort(perm))
    np.testing.assert_allclose(np.asarray(out_plain), np.asarray(out_perm), atol=1e-5)


def test_blocks_are_initialised_independently(model_and_params):
    _, params = model_and_params
    enc = params["encoder"]
    a = enc["block0"]["attn"]["qkv"]["kernel"]
    b = enc["block1"]["attn"]["qkv"]["kernel"]
    assert not np.allclose(a, b)
    # xavier-uniform bound sqrt(6 / (fan_in + fan_out)), zero biases, N(0, .02) mask token
    bound = np.sqrt(6 / (32 + 96))
    assert np.abs(a).max() <= bound and np.abs(a).max() > 0.8 * bound
    assert np.all(enc["block0"]["attn"]["qkv"]["bias"] == 0)
    assert 0.005 < float(jnp.std(params["decoder"]["mask_token"])) < 0.05


def test_init_draws_flax_init_values(tiny_cfg):
    """`TacMAE.init` reproduces flax's `Module.init` bit for bit: on the host for a concrete
    key (typed or raw), traced under jit with and without `rows`, and under vmap."""
    for variant in ("tacmae", "vit"):
        cfg = config.replace(tiny_cfg, model={"variant": variant})
        model = TacMAE.from_config(cfg.model, (32, 32, 3), 4)
        key = jax.random.key(3)
        ref = jax.jit(tacmae_mod.flax_init, static_argnums=0)(model, key)
        host = model.init(key)
        assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(host))
        chex.assert_trees_all_equal(host, ref)
        chex.assert_trees_all_equal(model.init(jax.random.key_data(key)), ref)  # a raw key
        chex.assert_trees_all_equal(jax.jit(model.init)(key), ref)
        rows = tacmae_mod.init_rows(model)
        chex.assert_trees_all_equal(jax.jit(model.init)(key, rows), ref)
    for impl in ("rbg", "unsafe_rbg"):  # no prefix property: flax's own init draws them
        other = jax.random.key(3, impl=impl)
        ref = jax.jit(tacmae_mod.flax_init, static_argnums=0)(model, other)
        chex.assert_trees_all_equal(model.init(other), ref)
        chex.assert_trees_all_equal(jax.jit(model.init)(other), ref)
    stacked = jax.vmap(model.init)(jax.random.split(jax.random.key(5), 2))
    for i, k in enumerate(jax.random.split(jax.random.key(5), 2)):
        chex.assert_trees_all_equal(jax.tree.map(operator.itemgetter(i), stacked), model.init(k))


def test_host_key_derivation_is_jax_threefry():
    """The NumPy threefry that derives the parameters' keys on the host gives jax's own
    split and fold_in (jax computes the reference)."""
    for seed in (0, 1, 12345, 2**31 + 7):
        key = jax.random.key(seed)
        data = np.asarray(jax.random.key_data(key))
        split = np.stack(tacmae_mod._threefry2x32(*data, np.zeros(3), np.arange(3)), -1)
        np.testing.assert_array_equal(split, jax.random.key_data(jax.random.split(key, 3)))
        hashes = np.array([0, 1, 987654321, 2**32 - 1], np.uint32)
        folded = np.stack(tacmae_mod._threefry2x32(*data, np.zeros(4), hashes), -1)
        for h, f in zip(hashes, folded):
            np.testing.assert_array_equal(f, jax.random.key_data(jax.random.fold_in(key, h)))


def test_variants_have_their_parts(tiny_cfg):
    for variant, parts in [("mae", {"encoder", "decoder"}), ("vit", {"encoder", "head"})]:
        cfg = config.replace(tiny_cfg, model={"variant": variant})
        model = TacMAE.from_config(cfg.model, (32, 32, 3), 4)
        params = model.init(jax.random.key(0))
        assert set(params) == parts
        assert count_params(params) > 0


def test_head_final_relu_switch(tiny_cfg):
    cfg = config.replace(tiny_cfg, model={"head_final_relu": False})
    model = TacMAE.from_config(cfg.model, (32, 32, 3), 4)
    params = model.init(jax.random.key(0))
    lat = jax.random.normal(jax.random.key(1), (64, 16, 32))
    logits = model.classify(params["head"], lat)
    assert float(logits.min()) < 0  # no ReLU after the logits
    relu_cfg = config.replace(tiny_cfg, model={"head_final_relu": True})
    relu_model = TacMAE.from_config(relu_cfg.model, (32, 32, 3), 4)
    assert float(relu_model.classify(params["head"], lat).min()) >= 0


def test_wrong_image_shape_is_a_clear_error(model_and_params):
    model, params = model_and_params
    with pytest.raises(ValueError, match=r"do not match the model's image shape \(32, 32, 3\)"):
        model.encode(params["encoder"], jnp.zeros((2, 32, 32, 1)))


def test_public_functions_name_a_wrong_argument(model_and_params, tiny_cfg, tmp_path):
    """Found by a user trial: camera frames (uint8) gave meaningless features without a word,
    and a wrong params tree, a single frame or a whole Config ended in flax / JAX errors."""
    tm = tacmae_jax
    model, params = model_and_params
    x = np.random.default_rng(0).random((3, 32, 32, 3), np.float32)
    assert tm.encode_features(model, params["encoder"], list(x)).shape == (3, 32)  # a list
    cases = [
        (lambda: tm.encode_features(model, params["encoder"], (x * 255).astype(np.uint8)),
         "images of dtype uint8; the model takes float images in"),
        (lambda: tm.encode_features(model, params, x), "takes the encoder's params"),
        (lambda: tm.predict_logits(model, params["encoder"], x), "params has no 'encoder'"),
        (lambda: tm.reconstruct(model, {"encoder": params["encoder"]}, x, jax.random.key(0), 0.7),
         "params has no 'decoder'"),
        (lambda: tm.reconstruct(model, params, x[0], jax.random.key(0), 0.7),
         r"images of shape \(32, 32, 3\); expected \[B, H, W, C\]"),
        (lambda: TacMAE.from_config(tiny_cfg, (32, 32, 3), 4), r"\(pass cfg.model\)"),
        (lambda: TacMAE.from_config(tiny_cfg.model, (32, 32), 4), "expected \\(H, W, C\\)"),
        (lambda: TacMAE.from_config(tiny_cfg.model, (32, 32, 3), 0), "num_classes must be"),
        (lambda: tm.load_config(None), "a config file's path or a shipped name"),
        (lambda: tm.save_classifier(tmp_path / "c", model, params, class_names=["a"],
                                    normalize="diff", fit="crop"), "1 class names for a head of 4"),
        (lambda: tm.save_classifier(tmp_path / "c", model, params, class_names=list("abcd"),
                                    normalize="zscore", fit="crop"), "normalize 'zscore'"),
    ]  # fmt: skip
    for call, needle in cases:
        with pytest.raises(tm.TacMAEError, match=needle) as e:
            call()
        assert "\n" not in str(e.value)
    assert not (tmp_path / "c").exists()  # refused before anything was written
    assert tm.load_config("tiny", "train.steps=5").train.steps == 5  # one string
    assert tm.load_config("tiny", {"train.steps": 6, "model.variant": "mae"}).model.variant == "mae"
    assert tm.load_config("tiny", {"train.steps": np.int64(7)}).train.steps == 7  # NumPy values
    with pytest.raises(tm.TacMAEError, match="override data.normalize: None is no value"):
        tm.load_config("tiny", {"data.normalize": None})
    frozen = flax.core.FrozenDict(params)  # any Mapping of the parts
    assert tm.predict_logits(model, frozen, x).shape == (3, 4)
    # the object users hold, with the tree model.init returns: the encoder and head are kept
    out = tm.save_classifier(tmp_path / "c", model, params, class_names=list("abcd"),
                             normalize="diff", fit="crop")  # fmt: skip
    clf = tm.Classifier.load(out)
    frame = (x[0] * 255).astype(np.uint8)
    assert clf.predict(frame, frame).name in "abcd"
    with pytest.raises(tm.TacMAEError, match=r"without its channel axis; .* takes \[H, W, 3\]"):
        clf.predict(frame[..., 0], frame[..., 0])  # read as a batch of 32 rows before
    with pytest.raises(tm.TacMAEError, match=r"shape \(0, 32, 32, 3\): expected"):
        clf.predict(frame[None][:0], frame)
    with pytest.raises(tm.TacMAEError, match="init takes a jax.random key"):
        model.init(0)
    (tmp_path / "exp" / "runs").mkdir(parents=True)
    with pytest.raises(tm.TacMAEError, match="an experiment folder; load one of its runs"):
        tm.Classifier.load(tmp_path / "exp")
    (tmp_path / "half" / "checkpoints").mkdir(parents=True)
    with pytest.raises(tm.TacMAEError, match="a run that has not finished"):
        tm.Classifier.load(tmp_path / "half")




def test_keep_and_key_are_checked(model_and_params):
    """Found by an API user trial: a visible set `keep` of the wrong width ended in a JAX
    broadcasting error, soft float weights gave features unlike any visible set's without a
    word, and an int key to `reconstruct` a JAX PRNG TypeError."""
    tm = tacmae_jax
    model, params = model_and_params
    x = np.random.default_rng(0).random((2, 32, 32, 3), np.float32)
    keep = np.zeros((2, 16), bool)
    keep[:, :4] = True
    cases = [
        (lambda: tm.encode_features(model, params["encoder"], x, keep[:, :8]),
         r"encode_features: keep of shape \(2, 8\) \(bool\); expected bool \[B, 16\]"),
        (lambda: tm.encode_features(model, params["encoder"], x, keep * 0.5),
         r"keep of shape \(2, 16\) \(float64\)"),
        (lambda: tm.predict_logits(model, params, x, keep[:, :8]), "predict_logits: keep of"),
        (lambda: tm.reconstruct(model, params, x, 0, 0.5), "reconstruct: key: a jax.random key"),
    ]  # fmt: skip
    for call, needle in cases:
        with pytest.raises(tm.TacMAEError, match=needle) as e:
            call()
        assert "\n" not in str(e.value)
    assert tm.encode_features(model, params["encoder"], x, list(keep)).shape == (2, 32)
    assert tm.predict_logits(model, params, x, jnp.asarray(keep)).shape == (2, 4)

def test_classifier_names_a_wrong_argument(model_and_params, tmp_path):
    """Found by an API user trial: a reference of another size than a batch's frames ended in
    a NumPy broadcasting error, batch_size=0 in a `range()` error; uint8 images gave
    `Classifier.logits` meaningless logits, a soft float mask read as contact wherever it was
    not 0, `floor=True` as a floor of 1 and `noise_floor` measured on the first of several
    references, each without a word."""
    tm = tacmae_jax
    model, params = model_and_params
    out = tm.save_classifier(tmp_path / "c", model, params, class_names=list("abcd"),
                             normalize="diff", fit="crop")  # fmt: skip
    clf = tm.Classifier.load(out)
    rng = np.random.default_rng(0)
    ref = rng.integers(100, 140, (48, 64, 3)).astype(np.uint8)
    frame = ref.copy()
    frame[10:30, 20:40] = 220
    two, refs = np.stack([frame, frame]), np.stack([ref, ref[::-1]])
    cases = [
        (lambda: clf.predict(two, ref[:40]), r"reference of shape \(40, 64, 3\) does not match"),
        (lambda: clf.noise_floor(frame, ref[:40]), r"reference of shape \(40, 64, 3\)"),
        (lambda: clf.noise_floor(two, refs), "noise_floor: the frames share one reference"),
        (lambda: tm.Classifier.load(out, batch_size=0), "batch_size: 0 frames"),
        (lambda: tm.Classifier.load(out, batch_size=8.0), "batch_size: expected a whole number"),
        (lambda: clf.logits(np.zeros((2, 32, 32, 3), np.uint8)),
         "Classifier.logits: images of dtype uint8; it takes preprocessed float"),
        (lambda: clf.predict(frame, ref, input="contact", masks=np.full((48, 64), 0.3)),
         "masks: float64 values other than 0 and 1"),
        (lambda: clf.predict(frame, ref, input="contact", floor=True), "floor: True is not"),
        (lambda: clf.predict(two, ref, input="contact", floor=np.array([0.01, 0.02])),
         r"floor: array\(\[0.01, 0.02\]\) is not"),
    ]  # fmt: skip
    for call, needle in cases:
        with pytest.raises(tm.TacMAEError, match=needle) as e:
            call()
        assert "\n" not in str(e.value)
    # what stays accepted: one reference for a batch, 0/1 float masks, a NumPy floor
    assert len(clf.predict(two, ref).name) == 2
    whole = clf.predict(frame, ref, input="contact", masks=np.ones((48, 64), bool))
    ones = clf.predict(frame, ref, input="contact", masks=np.ones((48, 64)))
    np.testing.assert_array_equal(whole.probs, ones.probs)
    assert clf.predict(frame, ref, input="contact", floor=np.float32(0.01)).name in "abcd"
    assert clf.noise_floor(two, np.stack([ref, ref])) > 0
    assert tm.Classifier.load(out, batch_size=np.int64(4)).batch_size == 4

def test_bfloat16_forward_close_to_float32(tiny_cfg):
    f32 = TacMAE.from_config(tiny_cfg.model, (32, 32, 3), 4)
    bf16 = TacMAE.from_config(
        config.replace(tiny_cfg, model={"compute_dtype": "bfloat16"}).model, (32, 32, 3), 4
    )
    params = f32.init(jax.random.key(0))
    x = jax.random.uniform(jax.random.key(1), (4, 32, 32, 3))
    a = tacmae_jax.encode_features(f32, params["encoder"], x)
    b = tacmae_jax.encode_features(bf16, params["encoder"], x)
    assert b.dtype == jnp.float32
    rel = float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a))
    assert rel < 0.03, rel
