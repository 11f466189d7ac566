"""The object-transfer study: layer-wise lr decay, simulated objects, the tiny study end to end,
and the `Classifier` inference API (round trip, same predictions as the batch evaluator)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tacmae_jax as tm
from tacmae_jax import cli, config, data
from tacmae_jax.errors import TacMAEError
from tacmae_jax.experiments import transfer
from tacmae_jax.sim import objects
from tacmae_jax.train import finetune

# --- layer-wise lr decay --------------------------------------------------------------------


def _vit_params(depth: int):
    leaf = jnp.ones((2, 2))
    enc = {"patch_embed": {"kernel": leaf, "bias": jnp.ones(2)}, "norm": {"ln": {"scale": leaf}}}
    for i in range(depth):
        enc[f"block{i}"] = {"attn": {"qkv": {"kernel": leaf}}, "mlp": {"fc1": {"bias": leaf}}}
    return {"encoder": enc, "head": {"fc1": {"kernel": leaf}, "fc2": {"kernel": leaf}}}


def test_layer_decay_matches_reference_param_groups():
    """facebookresearch/mae `param_groups_lrd`: num_layers = depth + 1, scale = d^(L - id)."""
    depth, d = 3, 0.75
    scales = finetune.layer_decay_scales(_vit_params(depth), depth, d)
    L = depth + 1
    assert scales["encoder"]["patch_embed"]["kernel"] == pytest.approx(d**L)
    for i in range(depth):
        assert scales["encoder"][f"block{i}"]["attn"]["qkv"]["kernel"] == pytest.approx(
            d ** (L - (i + 1))
        )
    assert scales["encoder"]["norm"]["ln"]["scale"] == 1.0
    assert scales["head"]["fc2"]["kernel"] == 1.0
    ones = finetune.layer_decay_scales(_vit_params(depth), depth, 1.0)
    assert set(jax.tree_util.tree_leaves(ones)) == {1.0}


def test_layer_decay_scales_the_adamw_update():
    params = _vit_params(2)
    grads = jax.tree_util.tree_map(lambda x: 0.3 * x, params)
    t = config.TransferConfig(steps=10, warmup_steps=0, lr=1e-2)
    scales = finetune.layer_decay_scales(params, 2, 0.5)
    plain, decayed = finetune.optimizer(t), finetune.optimizer(t, scales)
    u0, _ = plain.update(grads, plain.init(params), params)
    u1, _ = decayed.update(grads, decayed.init(params), params)
    for a, b, s in zip(*(jax.tree_util.tree_leaves(x) for x in (u0, u1, scales)), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a) * s, rtol=1e-6)
        assert np.all(np.asarray(a) != 0)


# --- simulated objects ----------------------------------------------------------------------


def test_object_surfaces_are_seeded_and_distinct():
    hw, px = (48, 64), 0.3
    maps = {}
    for name in config.OBJECTS:
        a = objects.object_surface(name, hw, px, np.random.default_rng(3))
        b = objects.object_surface(name, hw, px, np.random.default_rng(3))
        np.testing.assert_array_equal(a, b)
        assert a.shape == hw and np.isfinite(a).all() and a.std() > 0
        maps[name] = a - a.mean()
    names = list(maps)
    for i, x in enumerate(names):
        for y in names[i + 1 :]:
            assert not np.allclose(maps[x], maps[y], atol=1e-3), (x, y)
    with pytest.raises(tm.TacMAEError, match="unknown object 'teapot'"):
        objects.object_surface("teapot", hw, px, np.random.default_rng(0))


def test_reachable_patch_covers_the_asked_fraction():
    hw = (120, 160)
    win = (slice(0, 120), slice(20, 140))
    for frac in (0.08, 0.115, 0.15):
        patch = objects.reachable_patch(hw, win, 0.118, frac, (0.0, 0.0), np.random.default_rng(1))
        share = (patch == 0)[win].mean()
        assert share == pytest.approx(frac, rel=0.1)


def test_bad_transfer_config_is_one_line(tmp_path, configs_dir, capsys):
    code = cli.main(
        [
            "transfer",
            "--encoder",
            str(tmp_path),
            "--config",
            str(configs_dir / "tiny.py"),
            "--workdir",
            str(tmp_path / "out"),
            "--set",
            'transfer.objects=["baseball","teapot"]',
        ]
    )
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert "unknown object 'teapot'" in err and len(err.splitlines()) == 1
    assert (
        cli.main(
            ["transfer", "--encoder", str(tmp_path / "none"), "--workdir", str(tmp_path / "out")]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert "neither a pretraining run" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


# --- the tiny study end to end --------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_study(tiny_run, configs_dir, tmp_path_factory):
    """The tiny study from the session's pretraining run (conftest `tiny_run`)."""
    out = tmp_path_factory.mktemp("transfer") / "study"
    argv = [
        "transfer",
        "--encoder",
        str(tiny_run[0]),
        "--config",
        str(configs_dir / "tiny.py"),
        "--workdir",
        str(out),
        "--quiet",
        "--set",
        "transfer.steps=12",
        "--set",
        "transfer.seeds=1",
        "--set",
        'transfer.baselines=["yuan"]',
    ]
    assert cli.main(argv) == 0
    return out, argv


def test_transfer_study_writes_the_table(tiny_study):
    out, _ = tiny_study
    res = json.loads((out / "results.json").read_text())
    assert set(res["models"]) == {"tacmae", "yuan"}
    n_obj, n_att = len(res["objects"]), res["attempts_per_object"]
    for m in res["models"].values():
        seeds = np.array(m["per_object_seeds"])
        assert seeds.shape == (1, n_obj) and seeds.min() >= 0 and seeds.max() <= n_att
        assert m["success_rate_mean"] == pytest.approx(100 * seeds.sum(1).mean() / (n_obj * n_att))
    # attempts reach about the configured share of the field (tiny renders: loose)
    assert 0.05 < res["contact_true_mean"] < 0.2
    text = (out / "report.md").read_text()
    for obj in res["objects"]:
        assert f"| {obj} |" in text
    assert "average success rate" in text and "/3" in text
    assert "- `contact`: " in text and "does not hold" not in text
    assert res["ordering"]["verdict"] in ("holds", "reversed", "unresolved")
    for m in res["models"].values():
        assert set(m["by_mode"]) == {"all", "contact"}
    # the CNN was pretrained on the fabrics first, then fine-tuned
    assert (out / "pretrained" / "yuan" / "seed0" / "baseline.json").is_file()
    att = data.load_dataset(out / "objects" / "attempts")
    assert len(att) == n_obj * n_att and set(att.column("split")) == {"test"}


def test_transfer_resumes_without_retraining(tiny_study, capsys, tmp_path):
    import shutil

    out, argv = tiny_study
    before = {p: p.stat().st_mtime_ns for p in (out / "models").glob("*/result.json")}
    assert cli.main(argv) == 0
    after = {p: p.stat().st_mtime_ns for p in (out / "models").glob("*/result.json")}
    assert before == after and len(before) == 2
    capsys.readouterr()
    assert cli.main([*argv, "--set", "transfer.steps=13"]) == 2  # another config: refused
    assert "holds a different config" in capsys.readouterr().err
    # The same encoder moved: continued, nothing redone. Another encoder of the same config:
    # refused (it kept the first encoder's models and reported them under the second's name).
    enc = argv.index("--encoder") + 1
    moved = tmp_path / "moved"
    shutil.copytree(argv[enc], moved)
    assert cli.main([*argv[:enc], str(moved), *argv[enc + 1 :]]) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "models").glob("*/result.json")} == before
    record = json.loads((moved / "data.json").read_text())  # as if trained on other data
    (moved / "data.json").write_text(json.dumps({**record, "fingerprint": "0" * 64}))
    capsys.readouterr()
    assert cli.main([*argv[:enc], str(moved), *argv[enc + 1 :]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds a transfer study fine-tuned from" in err, err
    assert {p: p.stat().st_mtime_ns for p in (out / "models").glob("*/result.json")} == before
    assert json.loads((out / "sources.json").read_text())["encoder_run"] == str(moved)
    # an encoder of another config: named as another encoder, not as "a different config"
    # (the study's config is the encoder's with --config's transfer group)
    other_cfg = tmp_path / "other_cfg"
    shutil.copytree(argv[enc], other_cfg)
    rec = json.loads((other_cfg / "config.json").read_text())
    rec["opt"]["base_lr"] *= 3
    (other_cfg / "config.json").write_text(json.dumps(rec))
    assert cli.main([*argv[:enc], str(other_cfg), *argv[enc + 1 :]]) == 2
    assert "holds a transfer study fine-tuned from" in capsys.readouterr().err
    # a study from before the record: checked against the encoders its models name
    (out / "sources.json").unlink()
    assert cli.main([*argv[:enc], str(moved), *argv[enc + 1 :]]) == 2
    assert "holds a transfer study fine-tuned from" in capsys.readouterr().err
    assert not (out / "sources.json").exists()
    assert cli.main(argv) == 0 and (out / "sources.json").is_file()
    assert {p: p.stat().st_mtime_ns for p in (out / "models").glob("*/result.json")} == before


def test_damaged_encoder_or_cnn_records_are_one_line(tiny_study, tiny_run, tmp_path):
    """`transfer --encoder` on a run whose export `model.json` is damaged, or whose CNN's
    `baseline.json` is (a flipped bit, a power loss): one line naming the file (found by a user
    trial: JSONDecodeError tracebacks, exit 1)."""
    import shutil

    out, _ = tiny_study
    run = shutil.copytree(tiny_run[0], tmp_path / "run")
    (run / "export" / "model.json").write_text("{")
    with pytest.raises(TacMAEError, match="exported model is damaged: .*model.json"):
        transfer.find_sources(run)
    cnn = shutil.copytree(out / "pretrained" / "yuan" / "seed0", tmp_path / "cnn")
    (cnn / "baseline.json").write_bytes(bytes(len((cnn / "baseline.json").read_bytes())))
    with pytest.raises(TacMAEError, match=r"baseline\.json: unreadable"):
        transfer._restore_cnn(cnn)


def test_classifier_round_trip_matches_the_evaluator(tiny_study, tiny_cfg):
    out, _ = tiny_study
    res = {
        m: json.loads((out / "models" / m / "result.json").read_text()) for m in ("tacmae", "yuan")
    }
    att = data.load_dataset(out / "objects" / "attempts")
    frames, refs = att.images(), att.references()
    for r in res.values():
        seed = r["seeds"][-1]
        clf = tm.Classifier.load(seed["run_dir"])
        pred = clf.predict(frames, refs)  # the batch path (padded fixed-size batches)
        np.testing.assert_array_equal(pred.label, seed["predictions"])
        assert pred.probs.shape == (len(att), 6)
        np.testing.assert_allclose(pred.probs.sum(-1), 1.0, rtol=1e-5)
        one = clf.predict(frames[4], refs[4])  # the single-frame path
        assert one.label == seed["predictions"][4] and one.name == clf.class_names[one.label]
        np.testing.assert_allclose(one.probs, pred.probs[4], rtol=1e-4, atol=1e-6)
        # the touched region only: the evaluator's `contact` mode, frame for frame
        assert seed["modes"]["all"]["predictions"] == seed["predictions"]
        # (the evaluator reads the masks the data set stores: its detection at render size)
        from tacmae_jax.evaluation import inputs

        stored = att.contact_masks()
        part = clf.predict(frames, refs, input="contact", masks=stored)
        np.testing.assert_array_equal(part.label, seed["modes"]["contact"]["predictions"])
        one = clf.predict(frames[4], refs[4], input="contact", masks=stored[4])
        np.testing.assert_allclose(one.probs, part.probs[4], rtol=1e-4, atol=1e-6)
        # detected here: on the model-size frames, as an old data set's evaluation did
        here = inputs.contact_masks(frames, refs, tiny_cfg.data.contact)
        detected = clf.predict(frames, refs, input="contact", contact=tiny_cfg.data.contact)
        np.testing.assert_array_equal(
            detected.label, clf.predict(frames, refs, input="contact", masks=here).label
        )


def test_classifier_contact_floor_of_a_press(tiny_study, tiny_data_dir):
    """A frame in full contact has no untouched field to measure the noise floor on: alone it
    shrinks its contact; with its press's floor (`floor="press"` or `noise_floor`) it gets
    the masks data preparation measured."""
    from tacmae_jax.data.contact import event_masks
    from tacmae_jax.evaluation import inputs

    out, _ = tiny_study
    clf = tm.Classifier.load(out / "models" / "tacmae" / "seed0")
    ds = data.load_dataset(tiny_data_dir)
    ids = ds.event_ids
    ev = ids[int(np.flatnonzero(ds.column("role") == "adequate")[0])]
    rows = [i for i, e in enumerate(ids) if e == ev]
    frames, ref = ds.images()[rows], ds.references()[rows[0]]
    full = int(np.argmax(event_masks(frames, ref).mean(axis=(1, 2))))
    patch = clf.net.model.cfg.patch_size
    want = inputs.visible_patches(event_masks(frames, ref), patch)
    _, keep = clf.model_inputs(frames, np.broadcast_to(ref, frames.shape), "contact", None, "press")
    np.testing.assert_array_equal(keep, want)
    floor = clf.noise_floor(frames, ref)
    _, keep_f = clf.model_inputs(frames, np.broadcast_to(ref, frames.shape), "contact", None, floor)
    np.testing.assert_array_equal(keep_f, want)
    _, own = clf.model_inputs(frames[full : full + 1], ref[None], "contact")
    assert own[0].sum() < want[full].sum()  # its own floor: too high, contact too small
    a = clf.predict(frames[full], ref, input="contact", floor=floor)
    b = clf.predict(frames, ref, input="contact", floor="press")
    assert a.label == b.label[full]
    for bad, msg in ((0.0, "positive"), ("sensor", "not 'press'")):
        with pytest.raises(tm.TacMAEError, match=msg):
            clf.predict(frames[full], ref, input="contact", floor=bad)
    # a 16-bit camera's frame is refused with the conversion prepare uses; converted, it is
    # the frame it came from
    from tacmae_jax.data import ingest

    wide = [x.astype(np.uint16) << 4 for x in (ref, frames[full])]
    with pytest.raises(tm.TacMAEError, match=r"frame: uint16 pixels; .*to_8bit"):
        clf.predict(wide[1], ref)
    (ref8, frame8), depth = ingest.to_8bit(wide, "press")
    assert depth == 12 and clf.predict(frame8, ref8).label == clf.predict(frames[full], ref).label


def test_classifier_preprocesses_raw_sensor_frames(tiny_study, tiny_run):
    """A raw render-size frame gives what the data-set writer would have stored and fed."""
    from tacmae_jax.data.writer import field_window, to_stored
    from tacmae_jax.sim import synth

    out, _ = tiny_study
    cfg = config.from_json((out / "config.json").read_text())
    r = synth.Renderer(cfg.data.synth)
    win = field_window(r.hw, cfg.data.image_size, cfg.data.fit)
    ev = next(objects.finetune_events(cfg, r, win))
    frame, ref = ev.frames[-1], ev.reference  # uint8 at the render size (48 x 64)
    clf = tm.Classifier.load(out / "models" / "tacmae" / "seed0")
    stored = (
        to_stored(frame[win], cfg.data.image_size, 3),
        to_stored(ref[win], cfg.data.image_size, 3),
    )
    a, b = clf.predict(frame, ref), clf.predict(*stored)
    assert a.label == b.label
    np.testing.assert_allclose(a.probs, b.probs, rtol=1e-5, atol=1e-7)
    with pytest.raises(tm.TacMAEError, match="expected uint8"):
        clf.predict(frame.astype(np.float32), ref)
    with pytest.raises(tm.TacMAEError, match="does not match"):
        clf.predict(frame, ref[:-2])
    # a pretraining run with a head classifies its own (fabric) classes zero-shot
    run = tiny_run[0]
    zs = tm.Classifier.load(run)
    ds = data.load_dataset(json.loads((run / "export" / "model.json").read_text())["data_dir"])
    test = ds.select(role="partial", split="test")
    from tacmae_jax.train.checkpoint import load_export

    model, params, meta = load_export(run, parts=("encoder", "head"))
    want = np.argmax(
        np.asarray(tm.predict_logits(model, params, test.arrays(meta["normalize"]))), -1
    )
    np.testing.assert_array_equal(zs.predict(test.images(), test.references()).label, want)


def test_classifier_prepares_frames_as_its_data_set_was_prepared(tiny_study, tiny_run, tmp_path):
    """A run on a data set prepared with `data.fit=stretch` or a calibration (`prepare
    --contact`) under a config that said otherwise cropped robot frames where training had
    stretched them, and detected their contact with the defaults (found by a user trial):
    the data set's `preprocessing` now goes with the model and the Classifier uses it."""
    import dataclasses
    import shutil

    from tacmae_jax import fs
    from tacmae_jax.config import ContactConfig

    run = tiny_run[0]
    meta = json.loads((run / "export" / "model.json").read_text())
    ds = data.load_dataset(meta["data_dir"])
    assert {k: meta[k] for k in ("fit", "contact")} == ds.preprocessing
    out, _ = tiny_study
    kept = json.loads((out / "models" / "tacmae" / "seed0" / "classifier.json").read_text())
    objects_ds = data.load_dataset(out / "objects" / "finetune")
    assert {k: kept[k] for k in ("fit", "contact")} == objects_ds.preprocessing
    base = json.loads((out / "pretrained" / "yuan" / "seed0" / "baseline.json").read_text())
    assert {k: base[k] for k in ("fit", "contact")} == ds.preprocessing
    # the data set's settings win over the run's config record
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    calibrated = {**meta["contact"], "threshold": 2.4}
    (copy / "export" / "model.json").write_text(
        json.dumps({**meta, "fit": "stretch", "contact": calibrated})
    )
    fs.write_manifest(copy / "export")
    assert config.from_json((copy / "config.json").read_text()).data.fit == "crop"
    clf = tm.Classifier.load(copy)
    assert clf.fit == "stretch" and clf.contact.threshold == 2.4
    frames, refs = ds.images()[:4], ds.references()[:4]
    _, keep = clf.model_inputs(frames, refs, "contact")
    _, want = clf.model_inputs(frames, refs, "contact", contact=clf.contact)
    np.testing.assert_array_equal(keep, want)
    with pytest.raises(tm.TacMAEError) as e:  # the frame's fault, not the floor's
        clf.predict(np.zeros_like(frames[0]), refs[0], input="contact")
    assert str(e.value).startswith("frame is constant (all black)"), e.value
    assert tm.Classifier.load(run).contact == ContactConfig(**{
        k: tuple(v) if isinstance(v, list) else v for k, v in meta["contact"].items()
    })  # fmt: skip
    # save_classifier checks what it is given
    net, params = clf.net, clf.params
    bad = dataclasses.replace(ContactConfig(), threshold=float("nan"))
    with pytest.raises(tm.TacMAEError, match="save_classifier: contact: data.contact.threshold"):
        tm.save_classifier(tmp_path / "c", net, params, class_names=clf.class_names,
                           normalize="diff", fit="crop", contact=bad)  # fmt: skip
    assert not (tmp_path / "c").exists()
    with pytest.raises(tm.TacMAEError, match="contact: data.contact.threshold must be a finite"):
        clf.predict(frames[0], refs[0], input="contact", contact=bad)
    (copy / "export" / "model.json").write_text(
        json.dumps({**meta, "contact": {**meta["contact"], "threshold": float("nan")}})
    )
    fs.write_manifest(copy / "export")
    with pytest.raises(tm.TacMAEError, match="contact settings are malformed"):
        tm.Classifier.load(copy)


def test_latency_benchmark_runs_at_a_tiny_size(tiny_study, tmp_path, capsys, bench_script):
    out, _ = tiny_study
    bench = bench_script("latency")
    res_file = tmp_path / "lat.json"
    model = str(out / "models" / "tacmae" / "seed0")
    argv = ["--model", model, "--frames", "3", "--warmup", "1", "--render-hw", "48", "64"]
    assert bench.main([*argv, "--out", str(res_file)]) == 0
    row = json.loads(res_file.read_text())["rows"][0]
    assert row["kind"] == "vit" and row["predict_raw_frame"]["median_ms"] > 0
    assert "model only ms" in capsys.readouterr().out


def test_classifier_detects_contact_at_the_resolution_it_is_given(tiny_study, monkeypatch):
    """A robot's frame at the sensor's size: the field is cropped and the contact detected on
    it at that size, then resized to the model's as the data-set writer stores masks."""
    from tacmae_jax.data.contact import resize_mask
    from tacmae_jax.evaluation import inputs

    out, _ = tiny_study
    clf = tm.Classifier.load(out / "models" / "tacmae" / "seed0")
    h, w = clf.image_shape[:2]
    yy, xx = np.mgrid[: 4 * h, : 6 * w]  # wider than the model's field: cropped to 4h x 4w
    rng = np.random.default_rng(0)
    ref = np.clip(120 + rng.normal(0, 2, (4 * h, 6 * w, 3)), 0, 255).astype(np.uint8)
    frame = np.clip(ref + rng.normal(0, 2, ref.shape), 0, 255).astype(np.uint8)
    disk = (yy - 2 * h) ** 2 + (xx - 3.4 * w) ** 2 <= (1.2 * h) ** 2
    frame[disk] = np.clip(rng.normal((200, 90, 60), 20, (disk.sum(), 3)), 0, 255)
    seen = []
    real = inputs.contact_masks
    monkeypatch.setattr(
        inputs, "contact_masks", lambda f, *a, **k: seen.append(f.shape) or real(f, *a, **k)
    )
    _, keep = clf.model_inputs(frame[None], ref[None], "contact")
    assert seen == [(1, 4 * h, 4 * w, 3)]
    field = disk[:, w : 5 * w]
    want = inputs.visible_patches(resize_mask(field, (h, w))[None], clf.net.model.cfg.patch_size)
    assert (keep == want).mean() > 0.9 and keep.sum() > 0
    _, given = clf.model_inputs(frame[None], ref[None], "contact", masks=disk[None])
    np.testing.assert_array_equal(given, want)
    _, cropped = clf.model_inputs(frame[None], ref[None], "contact", masks=field[None])
    np.testing.assert_array_equal(cropped, want)
    with pytest.raises(tm.TacMAEError, match="one \\[H, W\\] per frame"):
        clf.model_inputs(frame[None], ref[None], "contact", masks=disk[None, None])
    with pytest.raises(tm.TacMAEError, match="the model's"):
        clf.model_inputs(frame[None], ref[None], "contact", masks=disk[None, :-3])
    with pytest.raises(tm.TacMAEError, match="expected an RGB frame"):
        clf.noise_floor(frame[None, ..., :2], ref[..., :2])

