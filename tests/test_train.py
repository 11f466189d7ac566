"""The vmapped train step, optimizer, schedule and the pretraining loop on in-memory data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from arrays import ArrayLoader, toy_images

from tacmae_jax import config
from tacmae_jax.models.tacmae import TacMAE
from tacmae_jax.train import loop
from tacmae_jax.train import state as state_lib
from tacmae_jax.train import step as step_lib


def _setup(cfg, num_classes=4):
    model = TacMAE.from_config(cfg.model, (32, 32, 3), num_classes)
    tx = state_lib.make_optimizer(cfg.opt, cfg.train)
    return model, tx


@pytest.fixture(scope="module")
def batch():
    x, y = toy_images(16, seed=1)
    return {"image": jnp.asarray(x), "label": jnp.asarray(y)}


def test_batch_loss_is_mean_of_per_example_losses(tiny_cfg, batch):
    model, _ = _setup(tiny_cfg)
    params = model.init(jax.random.key(0))
    keys = step_lib.example_keys(jax.random.key(1), jnp.int32(3), 16)
    loss, aux = jax.jit(step_lib.batch_loss, static_argnums=0)(model, params, batch, keys)
    one = jax.jit(step_lib.example_loss, static_argnums=0)  # each example on its own, no vmap
    singles = [one(model, params, batch["image"][i], batch["label"][i], keys[i]) for i in range(16)]
    np.testing.assert_allclose(float(loss), np.mean([float(s[0]) for s in singles]), rtol=1e-5)
    np.testing.assert_allclose(
        float(aux["rec"]), np.mean([float(s[1]["rec"]) for s in singles]), rtol=1e-5
    )


def test_train_step_lowers_loss_without_retracing(tiny_cfg, batch, monkeypatch):
    cfg = config.replace(tiny_cfg, opt={"warmup_steps": 0, "base_lr": 0.02}, train={"steps": 200})
    model, tx = _setup(cfg)
    traces = []
    original = step_lib.train_step

    def counting(*args, **kwargs):
        traces.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(step_lib, "train_step", counting)
    step = step_lib.make_train_step(model, tx)
    state = state_lib.create_state(model, tx, jax.random.key(0))
    key = jax.random.key(7)
    losses = []
    for _ in range(12):
        state, m = step(state, batch, key)
        losses.append(float(m["loss"]))
    assert len(traces) == 1
    assert int(state.step) == 12
    assert np.mean(losses[-3:]) < 0.8 * np.mean(losses[:3]), losses


@pytest.mark.parametrize("variant", ["mae", "vit"])
def test_variants_train(tiny_cfg, batch, variant):
    cfg = config.replace(
        tiny_cfg, model={"variant": variant}, opt={"warmup_steps": 0, "base_lr": 0.02}
    )
    model, tx = _setup(cfg)
    step = step_lib.make_train_step(model, tx)
    state = state_lib.create_state(model, tx, jax.random.key(0))
    state, first = step(state, batch, jax.random.key(0))
    for _ in range(8):
        state, m = step(state, batch, jax.random.key(0))
    assert float(m["loss"]) < float(first["loss"])
    if variant == "mae":
        assert float(m["ce"]) == 0.0 and float(m["loss"]) == pytest.approx(float(m["rec"]))
    else:
        assert float(m["rec"]) == 0.0 and float(m["loss"]) == pytest.approx(float(m["ce"]))


def test_microbatches_take_the_same_step(tiny_cfg, batch):
    # The batch cut into 4 parts whose gradients are summed one after another: the same
    # losses and parameters as the whole batch at once, up to float rounding, over 3 steps
    # (the masks are the same: every example keeps the key of its place in the batch).
    cfg = config.replace(tiny_cfg, opt={"warmup_steps": 0})  # encoder, decoder and head
    model, tx = _setup(cfg)
    m = 4

    def run(m):
        step = step_lib.make_train_step(model, tx, m)
        s = state_lib.create_state(model, tx, jax.random.key(0))
        losses = []
        for _ in range(3):
            s, metrics = step(s, batch, jax.random.key(5))
            losses.append({k: float(v) for k, v in metrics.items()})
        return jax.tree_util.tree_leaves(s.params), losses

    whole, whole_losses = run(1)
    parts, part_losses = run(m)
    for a, b in zip(whole_losses, part_losses, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            assert b[k] == pytest.approx(a[k], rel=1e-4, abs=1e-6), k
    for x, y in zip(whole, parts, strict=True):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-5)
    state = state_lib.create_state(model, tx, jax.random.key(0))
    lowered = {
        n: step_lib.make_train_step(model, tx, n).lower(state, batch, jax.random.key(5))
        for n in (1, m)
    }  # the parts run in a loop; the whole batch has none
    loops = {n: low.as_text().count("stablehlo.while") for n, low in lowered.items()}
    assert loops[m] > loops[1], loops
    with pytest.raises(ValueError, match="does not split a batch of 16"):
        step_lib.make_train_step(model, tx, 3)(state, batch, jax.random.key(5))


def test_microbatches_must_split_the_batch(tiny_cfg):
    cd = config.default_configdict()
    cd.train.batch_size, cd.train.microbatches = 32, 3
    with pytest.raises(config.TacMAEError, match="train.microbatches: 3 does not split"):
        config.from_configdict(cd)
    cd.train.microbatches = 0
    with pytest.raises(config.TacMAEError, match="train.microbatches: 0"):
        config.from_configdict(cd)
    cd.train.microbatches = 4
    assert config.from_configdict(cd).train.microbatches == 4


def test_schedule_warmup_cosine_and_scaling():
    opt = config.OptConfig(base_lr=1e-3, min_lr=1e-5, warmup_steps=10)
    train = config.TrainConfig(batch_size=512, steps=110)
    sched = state_lib.lr_schedule(opt, train)
    peak = 1e-3 * 512 / 256
    assert float(sched(0)) == 0.0
    assert float(sched(5)) == pytest.approx(peak / 2, rel=1e-5)
    assert float(sched(10)) == pytest.approx(peak, rel=1e-5)
    # halfway through the cosine part: (peak + floor) / 2
    assert float(sched(60)) == pytest.approx((peak + 1e-5) / 2, rel=1e-4)
    assert float(sched(110)) == pytest.approx(1e-5, rel=1e-4)


def test_weight_decay_mask(tiny_cfg):
    model, _ = _setup(tiny_cfg)
    params = model.init(jax.random.key(0))
    mask = state_lib.decay_mask(params)
    assert mask["encoder"]["block0"]["attn"]["qkv"]["kernel"] is True
    assert mask["encoder"]["block0"]["attn"]["qkv"]["bias"] is False
    assert mask["encoder"]["block0"]["norm1"]["ln"]["scale"] is False
    assert mask["decoder"]["mask_token"] is False
    assert mask["head"]["fc1"]["kernel"] is True


def test_same_seed_same_params_different_seed_differs(tiny_cfg, batch):
    model, tx = _setup(tiny_cfg)
    step = step_lib.make_train_step(model, tx)

    def run(seed):
        s = state_lib.create_state(model, tx, jax.random.key(seed))
        for _ in range(3):
            s, _ = step(s, batch, jax.random.key(seed))
        return jax.tree_util.tree_leaves(s.params)

    a, b, c = run(0), run(0), run(1)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(a, c))


def test_fit_resume_in_process_is_bit_identical(tiny_cfg, tmp_path):
    cfg = config.replace(tiny_cfg, train={"steps": 12, "ckpt_every": 4})
    x, y = toy_images(64, seed=2)
    kwargs = dict(image_shape=(32, 32, 3), num_classes=4, progress=False)
    full = loop.fit(cfg, tmp_path / "full", ArrayLoader(x, y, 16), **kwargs)

    class Crash(Exception):
        pass

    class CrashingLoader(ArrayLoader):
        def batch(self, step):
            if step == 9:
                raise Crash
            return super().batch(step)

    part = tmp_path / "part"
    with pytest.raises(Crash):
        loop.fit(cfg, part, CrashingLoader(x, y, 16), **kwargs)
    assert not (part / "export").exists()
    resumed = loop.fit(cfg, part, ArrayLoader(x, y, 16), **kwargs)
    assert resumed.resumed_from == 8
    for a, b in zip(
        jax.tree_util.tree_leaves(full.state.params),
        jax.tree_util.tree_leaves(resumed.state.params),
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    steps = [r["step"] for r in loop.read_metrics(part)]
    assert steps == sorted(set(steps)) and steps[-1] == 12
    assert (part / "loss.png").stat().st_size > 1000
    assert (part / "export" / "model.json").is_file()


def test_fit_is_the_same_whether_it_waits_for_each_step_or_not(tiny_cfg, tmp_path):
    x, y = toy_images(64, seed=3)
    kwargs = dict(image_shape=(32, 32, 3), num_classes=4, progress=False)
    params = []
    for n in (1, 0, 2):  # 2: the pushed metrics must outlive the next step's donation
        cfg = config.replace(tiny_cfg, train={"steps": 6, "in_flight": n})
        run = loop.fit(cfg, tmp_path / f"in_flight_{n}", ArrayLoader(x, y, 16), **kwargs)
        params.append(jax.tree_util.tree_leaves(run.state.params))
    for a, b, c in zip(*params):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


def test_non_finite_loss_stops_without_checkpoint(tiny_cfg, tmp_path):
    cfg = config.replace(tiny_cfg, train={"steps": 6, "ckpt_every": 2})
    x, y = toy_images(32, seed=3)
    x[:] = np.nan
    with pytest.raises(ValueError, match="at step 1"):
        loop.fit(
            cfg,
            tmp_path / "nan",
            ArrayLoader(x, y, 16),
            image_shape=(32, 32, 3),
            num_classes=4,
            progress=False,
        )
    ckpts = tmp_path / "nan" / "checkpoints"
    assert not ckpts.exists() or not any(p.name.isdigit() for p in ckpts.iterdir())
    assert not (tmp_path / "nan" / "export").exists()


def test_in_flight_waits_for_every_step_but_the_last_limit_minus_one(monkeypatch):
    from tacmae_jax.train import dispatch

    waited = []
    monkeypatch.setattr(dispatch.jax, "block_until_ready", waited.append)
    one = dispatch.InFlight(1)  # the default: each step done before the next is dispatched
    one.push("m0")
    assert waited == ["m0"]
    one.push("m1")
    assert waited == ["m0", "m1"]
    waited.clear()
    two = dispatch.InFlight(2)
    for m in ("m0", "m1", "m2"):
        two.push(m)
    assert waited == ["m0", "m1"]  # m2 may still run while the next step is dispatched
    waited.clear()
    free = dispatch.InFlight(0)
    for m in ("m0", "m1"):
        free.push(m)
    assert waited == []
    with pytest.raises(ValueError, match="limit must be >= 0"):
        dispatch.InFlight(-1)
