"""The public Python API given wrong or edge-case inputs, as a notebook user would: each case
was found by an API user trial (a deep JAX/Flax/NumPy traceback, or a silently wrong result)."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

import tacmae_jax as tm
from tacmae_jax.config import kept_count
from tacmae_jax.errors import TacMAEError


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


def test_keys_and_mask_ratios_are_named_in_one_line(tiny):
    """A batch of keys where one was due, integer key data and a mask ratio of None or a
    string ended in JAX errors ('split accepts a single key', 'invalid PRNG key data', a
    float() TypeError); a string ratio was read as its number, False as 0, and a JAX scalar
    ratio failed reconstruct's jit ('Non-hashable static arguments')."""
    _, model, params, images = tiny
    key = jax.random.key(0)
    keys, raw_keys = jax.random.split(key, 2), jax.random.split(jax.random.PRNGKey(0), 2)
    cases = [
        (lambda: tm.random_masking(keys, 16, 0.5), "key: one jax.random key, got 2"),
        (lambda: tm.random_masking(raw_keys, 16, 0.5), "key: one jax.random key, got 2"),
        (lambda: tm.random_masking(np.array([0, 1]), 16, 0.5), "key: a jax.random key"),
        (lambda: tm.random_masking(key, 16, None), "mask ratio: a number in"),
        (lambda: tm.random_masking(key, 16, "0.5"), "mask ratio: a number in"),
        (lambda: tm.random_masking(key, 16, False), "mask ratio: a number in"),
        (lambda: tm.random_masking(key, 0, 0.5), "num_patches: at least 1, got 0"),
        (lambda: tm.batch_masking(np.zeros((3, 2), int), 16, 0.5), "one key per sample"),
        (lambda: tm.batch_masking([], 16, 0.5), "one key per sample"),
        (lambda: tm.reconstruct(model, params, images, keys, 0.5), "reconstruct: key: one"),
        (lambda: tm.reconstruct(model, params, images, np.array([0, 1]), 0.5), "reconstruct"),
        (lambda: tm.reconstruct(model, params, images, key, None), "mask ratio: a number"),
        (lambda: model.init(keys), "init: key: one jax.random key, got 2"),
        (lambda: model.init(np.array([0, 1])), "init: key: a jax.random key"),
    ]
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle):
            call()
    # what worked still works: old-style raw keys, NumPy and concrete JAX scalars as ratios
    assert tm.random_masking(jax.random.PRNGKey(0), 16, np.float32(0.5)).ids_keep.shape == (8,)
    assert tm.random_masking(key, 16, jax.numpy.float32(0.5)).ids_keep.shape == (8,)
    _, mask = tm.reconstruct(model, params, images, key, jax.numpy.float32(0.75))
    assert mask.shape == (2, 16) and int(mask.sum()) == 2 * 12
    masks = jax.jit(jax.vmap(lambda k: tm.random_masking(k, 16, 0.75)))(jax.random.split(key, 3))
    assert masks.ids_keep.shape == (3, 4)  # still traceable


def test_whole_number_arguments(tiny):
    """A patch size of 8.0 or True, a string or a tuple, ended in TypeErrors from reshape or
    a comparison; sincos_pos_embed_2d(32, (2.5, 4)) returned 12 rows, a grid or width of 0 or
    less an empty table; from_config took num_classes=4.7 as 4, '4' as 4 and True as 1. Now
    a whole value (8, np.int64(8), 8.0 from H / P) is taken and anything else is one line."""
    cfg, model, _, images = tiny
    cases = [
        (lambda: tm.patchify(images, 7.5), "patch size: a whole number, got float 7.5"),
        (lambda: tm.patchify(images, "8"), "patch size: a whole number"),
        (lambda: tm.patchify(images, True), "patch size: a whole number"),
        (lambda: tm.patchify(images, None), "patch size: a whole number"),
        (lambda: tm.patchify(images, 0), "patch size: at least 1, got 0"),
        (lambda: tm.unpatchify(np.zeros((1, 16, 192)), 8, (32.5, 32, 3)), "image_shape"),
        (lambda: tm.sincos_pos_embed_2d(32, (2.5, 4)), r"grid_hw \(rows, columns\): a whole"),
        (lambda: tm.sincos_pos_embed_2d(32, (0, 4)), "at least 1, got 0"),
        (lambda: tm.sincos_pos_embed_2d(32, (-1, 4)), "at least 1, got -1"),
        (lambda: tm.sincos_pos_embed_2d(0, (4, 4)), "dim: at least 4, got 0"),
        (lambda: tm.sincos_pos_embed_2d("32", (4, 4)), "dim: a whole number"),
        (lambda: tm.TacMAE.from_config(cfg.model, (32, 32, 3), 4.7), "num_classes: a whole"),
        (lambda: tm.TacMAE.from_config(cfg.model, (32, 32, 3), "4"), "num_classes: a whole"),
        (lambda: tm.TacMAE.from_config(cfg.model, (32, 32, 3), True), "num_classes: a whole"),
        (lambda: tm.TacMAE.from_config(cfg.model, (32, 32, 3), None), "num_classes: a whole"),
        (lambda: tm.TacMAE.from_config(cfg.model, 32, 4), r"expected \(H, W, C\)"),
        (lambda: model.patchify(images[0, ..., 0]), r"patchify: images \[..., H, W, C\]"),
    ]
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle):
            call()
    p = tm.patchify(images, 8.0)
    np.testing.assert_array_equal(p, tm.patchify(images, np.int64(8)))
    np.testing.assert_array_equal(tm.unpatchify(p, 8.0, (32.0, 32.0, 3.0)), images)
    np.testing.assert_array_equal(model.patchify(list(images)), p)  # a list of images
    np.testing.assert_array_equal(
        tm.sincos_pos_embed_2d(32.0, (4.0, 4.0)), tm.sincos_pos_embed_2d(32, (4, 4))
    )
    assert tm.TacMAE.from_config(cfg.model, (32.0, 32.0, 3.0), 4.0) == model


def test_params_of_another_model_are_named(tiny):
    """Params of a model of another config ended in Flax's ScopeParamShapeError or
    ScopeParamNotFoundError, and a deeper encoder's params were taken by a shallower model,
    its extra blocks left unused without a word; a keep of another batch size ended in a
    JAX broadcasting error."""
    cfg, model, params, images = tiny
    other = {
        "wider": dataclasses.replace(cfg.model, enc_dim=64, enc_heads=4),
        "deeper": dataclasses.replace(cfg.model, enc_depth=3),
    }
    wider, deeper = (
        tm.TacMAE.from_config(c, (32, 32, 3), 4).init(jax.random.key(1)) for c in other.values()
    )
    grey = tm.TacMAE.from_config(cfg.model, (32, 32, 1), 4).init(jax.random.key(1))
    classes7 = tm.TacMAE.from_config(cfg.model, (32, 32, 3), 7).init(jax.random.key(1))
    shallow = tm.TacMAE.from_config(other["deeper"], (32, 32, 3), 4)
    cases = [
        (lambda: tm.encode_features(model, deeper["encoder"], images), r"\['block2'\].*not a"),
        (lambda: tm.encode_features(model, wider["encoder"], images), "has shape"),
        (lambda: tm.encode_features(model, grey["encoder"], images), r"\['patch_embed'\]"),
        (lambda: tm.encode_features(model, params["head"], images), "is missing"),
        (lambda: tm.encode_features(model, None, images), "not a tree of parameters"),
        (lambda: tm.encode_features(shallow, params["encoder"], images), "is missing"),
        (lambda: tm.predict_logits(model, classes7, images), r"params\['head'\]\['fc2'\]"),
        (lambda: tm.reconstruct(model, deeper, images, jax.random.key(0), 0.5), "block2"),
        (
            lambda: tm.predict_logits(model, params, images, keep=np.ones((3, 16), bool)),
            r"one visible set per image, \[2, 16\]",
        ),
    ]
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle):
            call()
    # an encoder's params do not depend on the image size: another size's still fit
    bigger = tm.TacMAE.from_config(cfg.model, (64, 64, 3), 4).init(jax.random.key(1))
    assert tm.encode_features(model, bigger["encoder"], images).shape == (2, 32)
    # one visible set for all images still broadcasts, and params work under a jit
    keep = np.zeros(16, bool)
    keep[:5] = True
    assert tm.predict_logits(model, params, images, keep=keep).shape == (2, 4)
    feats = jax.jit(lambda p, x: tm.encode_features(model, p, x))(params["encoder"], images)
    assert feats.shape == (2, 32)


@pytest.fixture(scope="module")
def clf_dir(tiny, tmp_path_factory):
    _, model, params, _ = tiny
    out = tmp_path_factory.mktemp("clf") / "c"
    return tm.save_classifier(
        out, model, params, class_names=list("abcd"), normalize="diff", fit="crop"
    )


def test_save_classifier_checks_what_it_writes(tiny, clf_dir, tmp_path):
    """save_classifier wrote params of another model (a 7-class head for 4 names, a deeper
    encoder) that then failed in Flax at the first predict or at load; class names 'abcd'
    (a string) were saved as four one-letter names, ints and a name given twice as given; a
    file as the folder was a NotADirectoryError. Classifier.load(None) was a TypeError, and
    a folder whose params/ are another model's (saved before) loaded and failed in Flax."""
    cfg, model, params, _ = tiny
    seven = tm.TacMAE.from_config(cfg.model, (32, 32, 3), 7).init(jax.random.key(1))
    deeper = dataclasses.replace(cfg.model, enc_depth=3)
    deep = tm.TacMAE.from_config(deeper, (32, 32, 3), 4).init(jax.random.key(1))
    (tmp_path / "file").write_text("x")

    def save(out="x", p=params, names=("a", "b", "c", "d")):
        return tm.save_classifier(
            tmp_path / out, model, p, class_names=names, normalize="diff", fit="crop"
        )

    cases = [
        (lambda: save(p=seven), r"params\['head'\]\['fc2'\]\['bias'\] has shape \(7,\)"),
        (lambda: save(p=deep), r"params\['encoder'\]\['block2'\].*not a parameter"),
        (lambda: save(names="abcd"), "class_names: a list of names, got str"),
        (lambda: save(names=[0, 1, 2, 3]), "class_names: 0 is not a name"),
        (lambda: save(names=["a", "b", "a", "c"]), "'a' is named twice"),
        (lambda: save("file"), "a file; save_classifier writes a folder"),
        (lambda: tm.Classifier.load(None), "Classifier.load: a folder's path, got NoneType"),
        (lambda: tm.Classifier.load(clf_dir / "classifier.json"), "a file; give the folder"),
    ]
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle):
            call()
    assert not (tmp_path / "x").exists()  # nothing written by a refused call
    # a folder written before the check: classifier.json says 7 classes, params/ holds 4
    old = tmp_path / "old"
    shutil.copytree(clf_dir, old)
    meta = json.loads((old / "classifier.json").read_text())
    meta.update(num_classes=7, class_names=list("abcdefg"))
    (old / "classifier.json").write_text(json.dumps(meta))
    with pytest.raises(TacMAEError, match=r"params: params\['head'\].*not the model"):
        tm.Classifier.load(old)
    assert tm.Classifier.load(str(clf_dir)).class_names == list("abcd")


def test_classifier_batches_are_checked(clf_dir):
    """Classifier.preprocess / model_inputs of one frame [H, W, 3] read its rows as frames
    ('frame of shape (64, 3)'), of an empty batch ended in NumPy's 'need at least one array
    to stack'; Classifier.logits of one image said 'images of shape (32, 3)', of no image
    'extract_batched got no images', and took a keep of the wrong width to a JAX
    broadcasting error and int flags without a word (tm.predict_logits refuses them)."""
    clf = tm.Classifier.load(clf_dir)
    rng = np.random.default_rng(0)
    ref = rng.integers(100, 140, (48, 64, 3)).astype(np.uint8)
    frame = ref.copy()
    frame[10:30, 20:40] = 220
    x = clf.preprocess(np.stack([frame, frame]), ref)
    cases = [
        (lambda: clf.preprocess(frame, ref), r"frames of shape \(48, 64, 3\): expected a batch"),
        (lambda: clf.preprocess(np.zeros((0, 48, 64, 3), np.uint8), ref), "of at least one frame"),
        (lambda: clf.model_inputs(frame, ref), r"one frame: frame\[None\]"),
        (lambda: clf.logits(x[0]), r"images of shape \(32, 32, 3\); expected a batch"),
        (lambda: clf.logits(x[:0]), r"images of shape \(0, 32, 32, 3\)"),
        (lambda: clf.logits(np.zeros((2, 48, 64, 3), np.float32)), r"\[B, 32, 32, 3\]"),
        (lambda: clf.logits(x, np.ones((2, 15), bool)), r"keep of shape \(2, 15\)"),
        (lambda: clf.logits(x, np.ones((2, 16), int)), r"\(int64\); expected bool \[2, 16\]"),
        (lambda: clf.logits(x, np.ones((3, 16), bool)), r"expected bool \[2, 16\]"),
    ]
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle):
            call()
    # a single frame through predict, a batch through the rest, as before
    assert clf.predict(frame, ref).name in "abcd"
    images, keep = clf.model_inputs(frame[None], ref, input="contact")
    assert images.shape == (1, 32, 32, 3) and keep.shape == (1, 16)
    np.testing.assert_allclose(clf.logits(images, keep), clf.logits(images, list(keep)))
    assert clf.logits(x).shape == (2, 4)


def test_contact_detector_settings_and_floor_are_checked(tiny):
    """contact_mask (and contact_fraction, event_masks, ...) took a floor of 0, -1 or NaN to a
    mask without a word (0: divide-by-zero warnings), a string floor to a ufunc TypeError,
    and a whole Config, a DataConfig or a dict as cfg to an AttributeError ('work_width');
    Classifier.predict already refused such a floor."""
    from tacmae_jax.data import contact

    cfg = tiny[0]
    rng = np.random.default_rng(0)
    ref = rng.integers(100, 156, (48, 64, 3)).astype(np.uint8)
    frame = ref.copy()
    frame[10:30, 20:40] = 250
    cases = [
        (lambda: contact.contact_mask(frame, ref, floor=0.0), "floor: a positive noise floor"),
        (lambda: contact.contact_mask(frame, ref, floor=-1.0), "got -1.0"),
        (lambda: contact.contact_mask(frame, ref, floor=float("nan")), "got nan"),
        (lambda: contact.contact_mask(frame, ref, floor="0.01"), "got '0.01'"),
        (lambda: contact.contact_fraction(frame, ref, floor=True), "got True"),
        (lambda: contact.event_masks([frame], ref, floor=0.0), "floor: a positive"),
        (lambda: contact.contact_mask(frame, ref, cfg), r"got Config \(pass cfg.data.contact\)"),
        (lambda: contact.contact_mask(frame, ref, cfg.data), r"\(pass data.contact\)"),
        (lambda: contact.contact_mask(frame, ref, {"threshold": 3.0}), "a ContactConfig"),
        (lambda: contact.event_floor([frame], ref, cfg), "a ContactConfig"),
    ]
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle):
            call()
    given = contact.event_floor([ref], ref, cfg.data.contact)
    assert contact.contact_mask(frame, ref, cfg.data.contact, np.float32(given)).any()
    np.testing.assert_array_equal(
        contact.contact_mask(frame, ref, None, given), contact.contact_mask(frame, ref, floor=given)
    )
