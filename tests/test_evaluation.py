"""The linear probe, the CNN baselines and vmapped seed replicas (no data files needed)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from arrays import ArrayLoader, pretrain_fns, toy_images

from tacmae_jax import config
from tacmae_jax.evaluation import (
    accuracy,
    confusion_matrix,
    extract_batched,
    extract_visible,
    fit_linear_probe,
    reconstruct_images,
)
from tacmae_jax.models.cnn import Baseline
from tacmae_jax.models.tacmae import TacMAE, reconstruct
from tacmae_jax.train import loop, replicas, supervised


def _blobs(n, k=5, f=12, seed=0, spread=1.0):
    rng = np.random.default_rng(seed)
    centers = np.random.default_rng(99).normal(size=(k, f)) * 3
    y = rng.integers(0, k, n)
    return (centers[y] + spread * rng.normal(size=(n, f))).astype(np.float32), y


def test_probe_learns_separable_features_and_normalises_like_numpy():
    tx, ty = _blobs(400)
    vx, vy = _blobs(100, seed=1)
    sx, sy = _blobs(200, seed=2)
    tx = tx * 50 + 7  # badly scaled features: the non-affine normalisation must fix this
    probe = fit_linear_probe(tx, ty, vx * 50 + 7, vy, 5, epochs=30, lr=0.1)
    np.testing.assert_allclose(probe.mean, tx.mean(0), rtol=1e-5)
    np.testing.assert_allclose(probe.var, tx.var(0), rtol=1e-4)
    assert accuracy(probe.predict(sx * 50 + 7), sy) > 0.9
    assert 1 <= probe.best_epoch <= 30


def test_probe_selects_on_validation():
    tx, ty = _blobs(300, spread=4.0)
    vx, vy = _blobs(200, seed=5, spread=4.0)
    probe = fit_linear_probe(tx, ty, vx, vy, 5, epochs=20, lr=0.5)
    # the kept weights give exactly the recorded (best) validation accuracy
    assert accuracy(probe.predict(vx), vy) == pytest.approx(probe.val_accuracy, abs=1e-6)


def test_confusion_and_batched_extraction():
    cm = confusion_matrix(np.array([0, 1, 1, 2]), np.array([0, 1, 2, 2]), 3)
    np.testing.assert_array_equal(cm, [[1, 0, 0], [0, 1, 0], [0, 1, 1]])
    calls = []

    @jax.jit
    def f(x):
        calls.append(x.shape)
        return x.sum(axis=(1, 2))

    x = np.arange(7 * 2 * 2, dtype=np.float32).reshape(7, 2, 2)
    np.testing.assert_allclose(extract_batched(f, x, 3), x.sum(axis=(1, 2)))
    np.testing.assert_allclose(extract_batched(f, x[:2], 3), x[:2].sum(axis=(1, 2)))
    assert calls == [(3, 2, 2)]  # one shape, one trace, padding included


def test_extract_visible_computes_the_visible_tokens_only_and_keeps_the_order():
    """Rows sorted by visible count, K rounded up to a quarter of N, at most four shapes,
    results back in input order and equal to a NumPy sum over each row's visible set; tuple
    results with a None entry pass through, as `extract_batched`'s do."""
    rng = np.random.default_rng(4)
    n, num = 23, 12
    x = rng.normal(size=(n, num)).astype(np.float32)
    keep = rng.random((n, num)) < rng.choice([0.1, 0.3, 0.9], n)[:, None]
    keep[0] = False  # an empty set gives the empty sum
    shapes = []

    @jax.jit
    def f(x, ids, valid):
        shapes.append(ids.shape)
        return jnp.sum(jnp.take_along_axis(x, ids, axis=1) * valid, axis=1), None

    got, none = extract_visible(f, x, keep, 5)
    assert none is None
    np.testing.assert_allclose(got, np.where(keep, x, 0).sum(1), rtol=1e-6, atol=1e-6)
    ks = {k for _, k in shapes}
    assert all(b == 5 for b, _ in shapes) and ks <= {3, 6, 9, 12} and len(ks) > 1
    counts = np.sort(keep.sum(1))  # each batch's K covers its largest set, and no more
    need = {min(12, max(3, -(-int(counts[i : i + 5].max()) // 3) * 3)) for i in range(0, n, 5)}
    assert ks == need
    both = extract_batched(lambda a: (a.sum(1), None), x, 7)
    assert both[1] is None and both[0].shape == (n,)


def test_reconstruct_images_pastes_visible_patches_and_unnormalises(tiny_cfg):
    model = TacMAE.from_config(tiny_cfg.model, (32, 32, 3), 4)  # norm_pix_loss on
    params = model.init(jax.random.key(0))
    images = np.random.default_rng(0).random((3, 32, 32, 3), dtype=np.float32)
    key = jax.random.key(1)
    masked, recon, mask = reconstruct_images(model, params, images, key, 0.75, fill=0.25)
    assert masked.shape == recon.shape == images.shape and mask.shape == (3, 16)
    assert (mask.sum(1) == 12).all()
    p_img = np.asarray(model.patchify(images))
    p_masked, p_recon = np.asarray(model.patchify(masked)), np.asarray(model.patchify(recon))
    vis, hid = mask == 0, mask == 1
    np.testing.assert_allclose(p_masked[vis], p_img[vis])
    np.testing.assert_allclose(p_recon[vis], p_img[vis])
    assert (p_masked[hid] == 0.25).all()
    pred = np.asarray(reconstruct(model, params, images, key, 0.75)[0])  # the same masks
    mean = p_img.mean(-1, keepdims=True)
    std = np.sqrt(p_img.var(-1, ddof=1, keepdims=True) + 1e-6)
    np.testing.assert_allclose(p_recon[hid], (pred * std + mean)[hid], rtol=1e-4, atol=1e-5)
    # run in a batch of 8 (the program of a larger batch, reused): each image keeps its mask
    # and its reconstruction, whatever else the params hold
    padded = reconstruct_images(
        model, {**params, "head": {}}, images, key, 0.75, fill=0.25, batch_size=8
    )
    np.testing.assert_array_equal(padded[2], mask)
    np.testing.assert_array_equal(padded[0], masked)
    np.testing.assert_allclose(padded[1], recon, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", ["yuan", pytest.param("cao", marks=pytest.mark.slow)])
def test_baselines_shapes_and_training(name, tiny_cfg):
    model = Baseline(name, tiny_cfg.baseline, (32, 32, 3), 4)
    params = model.init(jax.random.key(0))
    logits, feats = model.apply(params, np.zeros((3, 32, 32, 3), np.float32))
    assert logits.shape == (3, 4) and feats.shape == (3, tiny_cfg.baseline.hidden)
    tx = supervised.baseline_optimizer(config.replace(tiny_cfg, baseline={"lr": 3e-3}).baseline, 40)
    x, y = toy_images(32, seed=0)
    batch = {"image": x, "label": y}
    step = jax.jit(lambda s, b: supervised.train_step(model, tx, s, b, None))
    state = supervised.init_state(model, tx, jax.random.key(0))
    first = None
    for _ in range(25):
        state, m = step(state, batch)
        first = first if first is not None else float(m["loss"])
    assert float(m["loss"]) < first


def test_vmapped_replicas_match_sequential_and_fit(tiny_cfg, tmp_path):
    cfg = config.replace(tiny_cfg, train={"steps": 6})
    init, step = pretrain_fns(cfg)

    x, y = toy_images(64, seed=6)
    loaders = [ArrayLoader(x, y, 16, seed=s) for s in (0, 1)]
    both, hist, _ = replicas.run_replicas(init, step, [0, 1], loaders, 6, progress=False)
    one, _, _ = replicas.run_replicas(init, step, [1], loaders[1:], 6, progress=False)
    for n in (0, 2):  # steps dispatched without waiting, or two in flight: the same run
        other, other_hist, _ = replicas.run_replicas(
            init, step, [0, 1], loaders, 6, progress=False, in_flight=n
        )
        assert other_hist == hist
        for a, b in zip(jax.tree_util.tree_leaves(both), jax.tree_util.tree_leaves(other)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(
        jax.tree_util.tree_leaves(replicas.unstack(both.params, 1)),
        jax.tree_util.tree_leaves(replicas.unstack(one.params, 0)),
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    assert len(hist) == 2 and hist[0][-1]["step"] == 6
    assert hist[0][-1]["loss"] != hist[1][-1]["loss"]
    # replica 0 is the run `tacmae pretrain` would make with train.seed=0
    fitted = loop.fit(
        cfg,
        tmp_path / "w",
        ArrayLoader(x, y, 16, seed=0),
        image_shape=(32, 32, 3),
        num_classes=4,
        progress=False,
    )
    for a, b in zip(
        jax.tree_util.tree_leaves(replicas.unstack(both.params, 0)),
        jax.tree_util.tree_leaves(fitted.state.params),
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_one_program_per_model_and_optimizer_whatever_the_rate(tiny_cfg):
    """The groups of a job (its rates, its seeds) get the same init and step functions, and
    `run_replicas` traces a function it was given once; the rate stays data: the same program
    at another peak trains as a fresh one would."""
    from tacmae_jax.experiments import groups, tuning

    cfg = config.replace(tiny_cfg, train={"steps": 4})
    model = TacMAE.from_config(cfg.model, (32, 32, 3), 4)
    init, step = groups.tacmae_functions(model, cfg)
    assert groups.tacmae_functions(model, tuning.scaled(cfg, "variant", 2.5)) == (init, step)
    assert groups.tacmae_functions(model, config.replace(cfg, opt={"warmup_steps": 1}))[1] != step
    cnn = Baseline("yuan", cfg.baseline, (32, 32, 3), 4)
    fast = Baseline("yuan", tuning.scaled(cfg, "baseline", 3.0).baseline, (32, 32, 3), 4)
    assert groups.baseline_functions(cnn, 4) == groups.baseline_functions(fast, 4)
    assert groups.baseline_functions(cnn, 5) != groups.baseline_functions(cnn, 4)

    traced = []

    def counted(state, batch, key):
        traced.append(1)
        return step(state, batch, key)

    x, y = toy_images(32, seed=6)
    runs = [
        replicas.run_replicas(
            init, counted, [0], [ArrayLoader(x, y, 16, seed=0)], 4, progress=False, peaks=[p]
        )[0]
        for p in (1e-3, 5e-3)
    ]
    assert len(traced) == 1
    fresh_init, fresh_step = pretrain_fns(cfg)  # new functions: traced and compiled anew
    fresh = replicas.run_replicas(
        fresh_init, fresh_step, [0], [ArrayLoader(x, y, 16, seed=0)], 4, progress=False,
        peaks=[5e-3],
    )[0]
    leaves = [jax.tree_util.tree_leaves(s.params) for s in (*runs, fresh)]
    assert any(not np.array_equal(a, b) for a, b in zip(leaves[0], leaves[1]))
    for a, b in zip(leaves[1], leaves[2]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _toy_evdata(n=96, seed=0, hw=(32, 32), contact=False):
    """Toy splits; with `contact`, an adequate-test split and per-frame contact masks (a
    random rectangle) with a constant 0.5 background, as `diff` input has."""
    from tacmae_jax.evaluation.protocol import IN_DISTRIBUTION, SPLITS, EvalData

    names = (*SPLITS, IN_DISTRIBUTION) if contact else SPLITS
    splits, masks, backs = {}, {}, {}
    rng = np.random.default_rng(seed + 100)
    for i, name in enumerate(names):
        x, y = toy_images(n, hw=hw, seed=seed + i)
        splits[name] = (x, y)
        m = np.zeros((n, *hw), bool)
        for j in range(n):
            h0, w0 = rng.integers(8, hw[0] + 1), rng.integers(8, hw[1] + 1)
            y0, x0 = rng.integers(0, hw[0] - h0 + 1), rng.integers(0, hw[1] - w0 + 1)
            m[j, y0 : y0 + h0, x0 : x0 + w0] = True
        masks[name], backs[name] = m, np.full_like(x, 0.5)
    if not contact:
        return EvalData(splits, 4, ["a", "b", "c", "d"], (*hw, 3))
    return EvalData(splits, 4, ["a", "b", "c", "d"], (*hw, 3), masks, backs)


def test_patch_coverage_and_visible_set_golden():
    from tacmae_jax.evaluation import inputs

    m = np.zeros((2, 16, 16), bool)  # patch 8: a 2 x 2 grid of patches
    m[0, :8, :4] = True  # patch 0 half covered: visible (>= 50%)
    m[0, 8:, 8:11] = True  # patch 3 at 3/8: not visible
    m[1, 0, 15] = True  # one pixel of patch 1 only: the fallback keeps it
    golden = np.array(
        [
            [m[i, r * 8 : r * 8 + 8, c * 8 : c * 8 + 8].mean() for r in (0, 1) for c in (0, 1)]
            for i in (0, 1)
        ]
    )
    np.testing.assert_allclose(inputs.patch_coverage(m, 8), golden)
    keep = inputs.visible_patches(m, 8)
    np.testing.assert_array_equal(keep, [[1, 0, 0, 0], [0, 1, 0, 0]])
    np.testing.assert_array_equal(inputs.visible_patches(m, 8, threshold=0.3)[0], [1, 0, 0, 1])
    # patchify order: patch (r, c) is token r * grid_w + c
    p = np.asarray(
        TacMAE.from_config(config.ModelConfig(patch_size=8), (16, 16, 1), 2).patchify(
            m[..., None].astype(np.float32)
        )
    )
    np.testing.assert_allclose(p.mean(-1), golden, atol=1e-6)


def test_contact_mode_inputs_hide_the_untouched_pixels():
    from tacmae_jax.evaluation import inputs

    rng = np.random.default_rng(0)
    x = rng.random((3, 16, 16, 3), dtype=np.float32)
    bg = rng.random((3, 16, 16, 3), dtype=np.float32)  # a raw reference frame
    m = rng.random((3, 16, 16)) < 0.4
    filled, keep = inputs.model_inputs("contact", x, m, bg)  # a CNN
    assert keep is None
    np.testing.assert_array_equal(filled[m], x[m])
    np.testing.assert_array_equal(filled[~m], bg[~m])
    y = np.where(m[..., None], x, rng.random(x.shape, dtype=np.float32))  # other untouched px
    np.testing.assert_array_equal(inputs.model_inputs("contact", y, m, bg)[0], filled)
    same, keep = inputs.model_inputs("contact", x, m, bg, patch_size=8)  # a ViT
    assert same is x and keep.shape == (3, 4) and keep.any(1).all()
    assert inputs.model_inputs("all", x, m, bg, 8) == (x, None)
    with pytest.raises(ValueError, match="not one of"):
        inputs.model_inputs("touched", x, m, bg)
    diff_bg = inputs.background(np.full((1, 4, 4, 3), 77, np.uint8), "diff")
    np.testing.assert_array_equal(diff_bg, 0.5)
    raw_bg = inputs.background(np.full((1, 4, 4, 3), 51, np.uint8), "raw")
    np.testing.assert_allclose(raw_bg, 0.2)


def test_contact_masks_in_worker_processes_equal_one_process(tiny_data_dir, monkeypatch):
    """Detection in spawned workers gives the masks of the one-process loop, in order, per
    frame or per press (the press's floor: `event_masks`)."""
    from tacmae_jax import data
    from tacmae_jax.evaluation import inputs

    sub = data.load_dataset(tiny_data_dir).select(role="partial")
    frames, refs = sub.images()[:24], sub.references()[:24]
    one = inputs.contact_masks(frames, refs)
    assert one.shape == frames.shape[:3] and one.any()
    events = sub.event_ids[:24]
    pressed = inputs.contact_masks(frames, refs, events=events)  # each press on its own floor
    from tacmae_jax.data.contact import event_masks

    first = [i for i, e in enumerate(events) if e == events[0]]
    np.testing.assert_array_equal(pressed[first], event_masks(frames[first], refs[first[0]]))
    monkeypatch.setattr(inputs, "PARALLEL_MIN", 8)  # the tiny set is below the real cut-off
    np.testing.assert_array_equal(inputs.contact_masks(frames, refs, workers=2), one)
    both = inputs.contact_masks(frames, refs, workers=2, events=events)
    np.testing.assert_array_equal(both, pressed)
    # a sensor's floor, given: every frame against it, in one process or several
    from tacmae_jax.data.contact import event_floor

    floor = event_floor(frames[first], refs[first[0]])
    given = inputs.contact_masks(frames, refs, floor=floor)
    np.testing.assert_array_equal(given[first], pressed[first])
    np.testing.assert_array_equal(inputs.contact_masks(frames, refs, workers=2, floor=floor), given)
    assert inputs.contact_masks(frames, refs, floor=4 * floor).sum() < given.sum()
    with pytest.raises(ValueError, match="positive"):
        inputs.contact_masks(frames, refs, floor=0.0)
    with pytest.raises(ValueError, match="one reference"):
        inputs.contact_masks(frames, refs[:3])


def test_protocol_well_above_chance_on_easy_data(tiny_cfg, tmp_path):
    from tacmae_jax.evaluation import protocol

    # a strong head signal: this checks the evaluator, not the 0.01 weighting of the method
    cfg = config.replace(
        tiny_cfg,
        train={"steps": 100},
        opt={"base_lr": 0.01},
        model={"lambda_ce": 1.0, "head_final_relu": False, "mask_ratio": 0.5},
    )
    x, y = toy_images(256, seed=11)
    run = loop.fit(
        cfg,
        tmp_path / "run",
        ArrayLoader(x, y, 16),
        image_shape=(32, 32, 3),
        num_classes=4,
        progress=False,
    )
    res = protocol.evaluate_export(run.workdir, _toy_evdata(contact=True), cfg.eval)
    assert res["probe"] > 0.6, res  # chance is 0.25
    assert res["zero_shot"] > 0.4, res
    assert res["zero_shot_by"] == "head"
    assert sum(map(sum, res["zero_shot_confusion"])) == 96
    assert res["input"] == "all" and set(res["modes"]) == {"all", "contact"}
    for mode, m in res["modes"].items():
        assert len(m["zero_shot_correct"]) == len(m["probe_correct"]) == 96
        assert m["zero_shot"] == pytest.approx(np.mean(m["zero_shot_correct"]))
        assert m["adequate"] == pytest.approx(np.mean(m["adequate_correct"]))
        assert m["adequate"] > 0.4, (mode, m["adequate"])  # in distribution
    assert res["zero_shot"] == res["modes"]["all"]["zero_shot"]
    assert 0 < res["modes"]["contact"]["visible_share"] < 1
    assert res["modes"]["contact"]["zero_shot_correct"] != res["modes"]["all"]["zero_shot_correct"]


def test_protocol_refuses_mismatched_data(tiny_cfg, tiny_run):
    from tacmae_jax.evaluation import protocol

    run = tiny_run[0]  # the session's tiny pretraining run (conftest), 32x32x3 images
    with pytest.raises(ValueError, match=r"trained on images of shape \(32, 32, 3\)"):
        protocol.evaluate_export(run, _toy_evdata(n=8, hw=(16, 16)), tiny_cfg.eval)


def test_eval_masks_measure_each_press_on_its_own_floor(tiny_data_dir, monkeypatch):
    """Adequate frames (> 50% contact) have no untouched field to measure a noise floor on:
    the protocol's masks use the press's floor over all its stored frames, so they cover
    more of an adequate frame than of a partial one (per frame, the floor of a full contact
    is overestimated and its mask shrinks below the partial frames')."""
    from tacmae_jax import data
    from tacmae_jax.evaluation import protocol

    monkeypatch.setattr(data.Dataset, "has_contact_masks", False)  # detect them
    ds = data.load_dataset(tiny_data_dir)
    ev = protocol.load_eval_data(ds, "diff")
    for split in ("train", "test"):
        adequate, partial = ev.masks[f"adequate/{split}"], ev.masks[f"partial/{split}"]
        assert adequate.mean() > 0.5 > partial.mean() > 0.05, split
        true = ds.select(role="adequate", split=split).true_masks()
        iou = (adequate & true).sum() / (adequate | true).sum()
        assert iou > 0.7, (split, iou)


def test_eval_uses_the_masks_stored_with_the_data_set(tiny_data_dir, tmp_path, monkeypatch):
    """A synthesized data set keeps the detection that chose its frames, made at the render
    size (`contact/`): the protocol reads those masks instead of detecting again on the small
    stored frames, whatever detector settings it is given (the stored masks define the data
    set's contact, a calibration's included); a data set written before the masks were kept
    (no `contact_mask` column) loads and is detected as before, with the given settings."""
    import dataclasses
    import shutil

    from tacmae_jax import data
    from tacmae_jax.config import ContactConfig
    from tacmae_jax.errors import TacMAEError
    from tacmae_jax.evaluation import inputs, protocol

    ds = data.load_dataset(tiny_data_dir)
    assert ds.has_contact_masks
    stored = ds.contact_masks()
    # the stored masks are the manifest's fractions, to the resize's rounding
    assert np.abs(stored.mean(axis=(1, 2)) - ds.contact_fractions).mean() < 0.03
    true = ds.true_masks()
    assert (stored & true).sum() / (stored | true).sum() > 0.8
    calls = []
    real = inputs.contact_masks
    monkeypatch.setattr(inputs, "contact_masks", lambda *a, **k: calls.append(1) or real(*a, **k))
    ev = protocol.load_eval_data(ds, "diff")
    assert not calls
    for name in ev.masks:
        role, split = name.split("/")
        np.testing.assert_array_equal(ev.masks[name], ds.select(role, split).contact_masks())
    other = dataclasses.replace(ContactConfig(), threshold=ContactConfig().threshold + 1)
    ev = protocol.load_eval_data(ds, "diff", contact=other, names=("partial/test",))
    assert not calls
    want = ds.select("partial", "test").contact_masks()
    np.testing.assert_array_equal(ev.masks["partial/test"], want)
    # an older data set: the manifest without the column, no contact/ folder
    old = tmp_path / "old"
    shutil.copytree(tiny_data_dir, old)
    shutil.rmtree(old / "contact")
    lines = (old / "manifest.csv").read_text().splitlines()
    col = lines[0].split(",").index("contact_mask")
    (old / "manifest.csv").write_text(
        "".join(",".join(c for i, c in enumerate(x.split(",")) if i != col) + "\n" for x in lines)
    )
    older = data.load_dataset(old)
    assert not older.has_contact_masks
    with pytest.raises(TacMAEError, match="stores no detected contact masks"):
        older.contact_masks()
    calls.clear()
    sub = older.select("partial", "test")
    np.testing.assert_array_equal(
        inputs.dataset_masks(sub), real(sub.images(), sub.references(), events=sub.event_ids)
    )
    assert calls == [1]
    fewer = inputs.dataset_masks(sub, other)  # an older data set: the given settings
    np.testing.assert_array_equal(
        fewer, real(sub.images(), sub.references(), other, events=sub.event_ids)
    )
    # a manifest that names a mask file that is not there does not load
    (old / "manifest.csv").write_text((tiny_data_dir / "manifest.csv").read_text())
    with pytest.raises(TacMAEError, match="names missing file"):
        data.load_dataset(old)


def test_eval_masks_bench_scores_both_ways_against_the_truth(tiny_data_dir, bench_script, tmp_path):
    from tacmae_jax import data

    out = tmp_path / "masks.json"
    args = ["--data", str(tiny_data_dir), "--split", "all", "--workers", "1", "--out", str(out)]
    assert bench_script("eval_masks").main(args) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [(r["role"], r["masks"]) for r in rows] == [
        (role, way) for role in data.ROLES for way in ("stored", "detected again")
    ]
    ds = data.load_dataset(tiny_data_dir)
    k = ds.column("role") == "partial"
    m, t = ds.contact_masks()[k], ds.true_masks()[k]
    ious = [(a & b).sum() / (a | b).sum() for a, b in zip(m, t, strict=True)]
    row = rows[2]
    assert row["frames"] == k.sum() and abs(row["iou"] - np.mean(ious)) < 1e-9
    assert abs(row["detected"] - m.mean()) < 1e-9 and 0.0 < rows[3]["iou"] <= 1.0


def test_contact_masks_in_workers_stop_them_on_an_error(tiny_data_dir, monkeypatch):
    """A chunk that fails in its worker (here: a constant reference) ends the detection with
    that error and leaves no worker process behind (and no hang on the way out)."""
    import multiprocessing

    from tacmae_jax import data
    from tacmae_jax.errors import TacMAEError
    from tacmae_jax.evaluation import inputs

    sub = data.load_dataset(tiny_data_dir).select(role="partial")
    refs = sub.references()[:24].copy()
    refs[-1] = 128  # the last chunk's reference: one value
    monkeypatch.setattr(inputs, "PARALLEL_MIN", 8)
    with pytest.raises(TacMAEError, match="constant"):
        inputs.contact_masks(sub.images()[:24], refs, workers=2)
    assert multiprocessing.active_children() == []
