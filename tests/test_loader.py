"""The data-set view and the train loader: shapes, normalisation, determinism by step."""

import threading

import numpy as np
import pytest

from tacmae_jax import config as config_lib
from tacmae_jax import data
from tacmae_jax.data import writer
from tacmae_jax.errors import TacMAEError


@pytest.fixture(scope="module")
def ds(tiny_data_dir):
    return data.load_dataset(tiny_data_dir)


def test_views_and_arrays(ds):
    assert ds.num_classes == 4 and len(ds.class_names) == 4 and ds.image_shape == (32, 32, 3)
    sub = ds.select(role="adequate", split="train")
    assert 0 < len(sub) < len(ds)
    assert sub.labels.dtype == np.int32 and sub.labels.shape == (len(sub),)
    assert set(sub.placements) <= {"flat", "fold", "random"}
    raw, diff = sub.arrays("raw"), sub.arrays("diff")
    assert raw.shape == (len(sub), 32, 32, 3) and raw.dtype == np.float32
    assert 0.0 <= raw.min() and raw.max() <= 1.0 and 0.0 <= diff.min() and diff.max() <= 1.0
    f, r = sub.images()[0].astype(np.float32), sub.references()[0].astype(np.float32)
    np.testing.assert_allclose(diff[0], np.clip((f - r) / 255 + 0.5, 0, 1), atol=1e-6)
    np.testing.assert_allclose(raw[0], f / 255, atol=1e-6)
    empty = ds.select(role="partial", placement="nowhere")
    assert len(empty) == 0 and empty.arrays("raw").shape == (0, 32, 32, 3)
    with pytest.raises(TacMAEError):
        ds.select(split="holdout")


def test_true_masks_match_the_true_fractions(ds):
    sub = ds.select(role="partial")
    masks = sub.true_masks()
    assert masks.shape == (len(sub), 32, 32) and masks.dtype == bool
    true = sub.column("true_fraction")
    np.testing.assert_allclose(masks.mean(axis=(1, 2)), true, atol=0.08)
    assert ds.select(placement="nowhere").true_masks().shape == (0, 32, 32)


def test_loader_is_a_pure_function_of_seed_and_step(ds):
    sub = ds.select(role="adequate")
    loader = data.TrainLoader(sub, 8, seed=3, normalize="diff", augment=True, prefetch=2)
    full = dict(loader.iterate(0, 3 * loader.steps_per_epoch + 2))
    later = dict(loader.iterate(loader.steps_per_epoch + 1, 4))  # a resume mid-epoch
    for step, batch in later.items():
        np.testing.assert_array_equal(batch["image"], full[step]["image"])
        np.testing.assert_array_equal(batch["label"], full[step]["label"])
        np.testing.assert_array_equal(loader.batch(step)["image"], batch["image"])
    sync = data.TrainLoader(sub, 8, seed=3, normalize="diff", augment=True, prefetch=0)
    np.testing.assert_array_equal(next(sync.iterate(5, 1))[1]["image"], full[5]["image"])
    other = data.TrainLoader(sub, 8, seed=4, normalize="diff", augment=True, prefetch=0)
    assert not np.array_equal(other.batch(0)["image"], full[0]["image"])
    b = full[0]
    assert b["image"].shape == (8, 32, 32, 3) and b["image"].dtype == np.float32
    assert b["label"].shape == (8,) and b["label"].dtype == np.int32


def test_each_epoch_is_a_permutation_without_remainder(ds):
    sub = ds.select(role="partial")
    loader = data.TrainLoader(sub, 5, seed=0, prefetch=0)
    for epoch in range(2):
        idx = np.concatenate(
            [
                loader.indices(epoch * loader.steps_per_epoch + k)
                for k in range(loader.steps_per_epoch)
            ]
        )
        assert len(set(idx)) == len(idx) == loader.steps_per_epoch * 5
    first = loader.indices(0)
    assert not np.array_equal(first, loader.indices(loader.steps_per_epoch))  # reshuffled
    labels = loader.batch(0)["label"]
    np.testing.assert_array_equal(labels, sub.labels[first])


def test_augmentation_only_when_asked(ds):
    sub = ds.select(role="adequate")
    plain = data.TrainLoader(sub, 8, seed=1, augment=False, prefetch=0).batch(2)
    aug = data.TrainLoader(sub, 8, seed=1, augment=True, prefetch=0).batch(2)
    np.testing.assert_array_equal(plain["label"], aug["label"])
    np.testing.assert_array_equal(
        plain["image"], sub.arrays("raw")[data.TrainLoader(sub, 8, seed=1, prefetch=0).indices(2)]
    )
    assert not np.array_equal(plain["image"], aug["image"])
    assert 0.0 <= aug["image"].min() and aug["image"].max() <= 1.0


def test_named_augmentations(ds):
    """flip only mirrors (no pixel is resampled), crop only resamples (never a mirror), both
    is what True meant, and an unknown name is a one-line error."""
    sub = ds.select(role="adequate")
    plain = data.TrainLoader(sub, 8, seed=1, prefetch=0).batch(2)["image"]
    flip = data.TrainLoader(sub, 8, seed=1, augment=("flip",), prefetch=0).batch(2)["image"]
    crop = data.TrainLoader(sub, 8, seed=1, augment=("crop",), prefetch=0).batch(2)["image"]
    both = data.TrainLoader(sub, 8, seed=1, augment=True, prefetch=0).batch(2)["image"]
    named = data.TrainLoader(sub, 8, seed=1, augment=("crop", "flip"), prefetch=0).batch(2)
    np.testing.assert_array_equal(named["image"], both)
    mirrored = 0
    for p, f, c in zip(plain, flip, crop):
        views = [p, p[:, ::-1], p[::-1], p[::-1, ::-1]]
        match = [k for k, v in enumerate(views) if np.array_equal(f, v)]
        assert match, "flip changed pixels beyond a mirror image"
        mirrored += match[0] > 0
        assert not any(np.array_equal(c, v) for v in views[1:]) or np.array_equal(c, p)
        assert np.isclose(c.mean(), p.mean(), atol=0.05)
    assert 0 < mirrored < 8  # some images of the batch mirrored, not all
    assert not np.array_equal(crop, plain)
    none = data.TrainLoader(sub, 8, seed=1, augment=(), prefetch=0).batch(2)["image"]
    np.testing.assert_array_equal(none, plain)
    with pytest.raises(TacMAEError, match="augment: 'rotate' is not one of flip, crop"):
        data.TrainLoader(sub, 8, seed=1, augment=("rotate",))


def test_config_augment_names_and_old_records():
    assert config_lib.load_config("default").data.augment == ()
    cfg = config_lib.load_config("tiny", ["data.augment=['flip','crop']"])
    assert cfg.data.augment == ("flip", "crop")
    with pytest.raises(TacMAEError, match="data.augment: 'true' is not one of flip, crop"):
        config_lib.load_config("tiny", ["data.augment=true"])
    record = config_lib.load_config("tiny").to_dict()
    for old, meant in ((True, ("flip", "crop")), (False, ())):  # a record from bool days
        record["data"]["augment"] = old
        assert config_lib.from_record(record).data.augment == meant


def test_loader_errors_and_early_stop(ds):
    sub = ds.select(role="adequate", split="test")
    with pytest.raises(TacMAEError, match="fewer than the batch size"):
        data.TrainLoader(sub, len(sub) + 1, seed=0)
    with pytest.raises(TacMAEError, match="normalize"):
        data.TrainLoader(sub, 1, seed=0, normalize="zscore")
    before = threading.active_count()
    it = data.TrainLoader(ds, 4, seed=0, prefetch=3).iterate()
    next(it)
    it.close()  # the prefetch thread stops with the generator
    assert threading.active_count() == before



def test_loader_and_load_dataset_name_a_wrong_argument(ds, tiny_data_dir):
    """Found by an API user trial: batch_size 0 said the subset had fewer images than 0, a
    float or string batch size and a seed of None or -1 ended in NumPy errors, augment='flip'
    was read as the names 'f', 'l', ... and a data set's dataset.json given for its folder
    was 'no such data-set folder'; a negative step, an unknown column and a bad normalize of
    an empty view (which returned zeros) came later."""
    sub = ds.select(role="adequate")
    cases = [
        (lambda: data.TrainLoader(sub, 0), "batch_size: 0 images; it must be at least 1"),
        (lambda: data.TrainLoader(sub, 8.0), "batch_size: expected a whole number, got 8.0"),
        (lambda: data.TrainLoader(sub, "8"), "batch_size: expected a whole number, got '8'"),
        (lambda: data.TrainLoader(sub, 8, seed=None), "seed: expected a whole number, got None"),
        (lambda: data.TrainLoader(sub, 8, seed=-1), "seed: -1 is negative"),
        (lambda: data.TrainLoader(sub, 8, augment=1), "augment: 1 is not a list of names"),
        (lambda: data.load_dataset(tiny_data_dir / "dataset.json"),
         "dataset.json: a file; give the data-set folder that holds dataset.json"),
    ]  # fmt: skip
    for call, needle in cases:
        with pytest.raises(TacMAEError, match=needle) as e:
            call()
        assert "\n" not in str(e.value)
    one = data.TrainLoader(sub, 8, seed=np.int64(1), augment="flip", prefetch=0)
    assert one.augment == ("flip",)
    named = data.TrainLoader(sub, 8, seed=1, augment=("flip",), prefetch=0)
    np.testing.assert_array_equal(one.batch(2)["image"], named.batch(2)["image"])
    with pytest.raises(TacMAEError, match="has 0 images, fewer than the batch size"):
        data.TrainLoader(ds.select(placement="nowhere"), 0)  # an empty subset says so
    with pytest.raises(TacMAEError, match="step: expected a whole number >= 0, got -1"):
        one.batch(-1)  # a NumPy 'expected non-negative integer' before
    with pytest.raises(TacMAEError, match="column: 'lable' is not one of path, reference"):
        ds.column("lable")  # a KeyError before
    with pytest.raises(TacMAEError, match="normalize: 'Diff' is not one of"):
        ds.select(placement="nowhere").arrays("Diff")  # zeros before, where a full view fails

def test_grayscale_data_set(tmp_path, tiny_cfg):
    cfg = config_lib.replace(tiny_cfg, data={"channels": 1})
    rng = np.random.default_rng(0)
    ref = rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)
    with writer.DatasetWriter(tmp_path / "g", cfg, source="prepare", class_names=["x"]) as w:
        w.add_event("e", 0, "", ref, [ref, ref], [0.7, 0.9])
        w.commit()
    g = data.load_dataset(tmp_path / "g")
    assert g.image_shape == (32, 32, 1) and g.arrays("diff").shape == (2, 32, 32, 1)
    assert data.TrainLoader(g, 2, seed=0).batch(0)["image"].shape == (2, 32, 32, 1)


def test_a_flipped_bit_in_an_image_is_one_line(tiny_data_dir, tmp_path, capfd):
    """A frame whole in length but with a flipped bit: named by the chunk whose CRC fails,
    before OpenCV decodes it (found by a user trial: libpng's `IDAT: incorrect data check`
    printed above the one line)."""
    import shutil

    root = shutil.copytree(tiny_data_dir, tmp_path / "d")
    ds = data.load_dataset(root)
    frame = root / ds.column("path")[0]
    raw = bytearray(frame.read_bytes())
    raw[len(raw) // 2] ^= 0x40
    frame.write_bytes(bytes(raw))
    capfd.readouterr()
    with pytest.raises(TacMAEError, match=r"damaged \(its 'IDAT' chunk fails its CRC check\)"):
        ds.arrays()
    assert "libpng" not in capfd.readouterr().err
