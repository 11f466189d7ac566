"""The one training core (optimizer factory, update, jit helper) and the hot-path switches,
each switch's stock path tested equal to the fast one."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tacmae_jax import config
from tacmae_jax.models import ops
from tacmae_jax.models.tacmae import TacMAE, flax_init
from tacmae_jax.train import jit as jit_lib
from tacmae_jax.train import optim
from tacmae_jax.train import state as state_lib
from tacmae_jax.train import step as step_lib
from tests.arrays import toy_images

SHAPE = (16, 16, 3)
CONSTANT = optim.WarmupCosine(steps=1, warmup_steps=0)  # no warmup, and its end is the peak


def _cfg(tiny_cfg, **model):
    small = {"patch_size": 4, "enc_depth": 1, "norm_pix_loss": True}  # 16 patches, one block
    return config.replace(tiny_cfg, model={**small, **model})


def _batch(n=4):
    images, labels = toy_images(n, hw=SHAPE[:2], num_classes=4)
    return {"image": jnp.asarray(images), "label": jnp.asarray(labels)}


def _loss_and_grads(cfg, params, batch):
    model = TacMAE.from_config(cfg.model, SHAPE, 4)
    keys = step_lib.example_keys(jax.random.key(3), jnp.int32(0), batch["image"].shape[0])
    f = lambda p: step_lib.batch_loss(model, p, batch, keys)[0]
    return jax.jit(jax.value_and_grad(f))(params)


def test_update_is_adamw_on_the_batch_mean_of_the_per_example_loss():
    """`update` against a hand-written step: mean of per-example losses, grad, AdamW."""
    w0 = {"w": jnp.array([[1.0, -2.0], [0.5, 3.0]]), "b": jnp.array([0.1, -0.1])}
    x = jnp.array([[1.0, 2.0], [-1.0, 0.5], [0.0, 1.0]])
    y = jnp.array([0.5, -1.0, 2.0])
    tx = optim.adamw(CONSTANT, peak=0.1, weight_decay=0.5)

    def per_example(p, ex, k):
        del k
        err = jnp.sum(ex["image"] @ p["w"]) + jnp.sum(p["b"]) - ex["label"]
        return err**2, {"err": err}

    state = state_lib.init_state(w0, tx)
    new, metrics = step_lib.update(
        tx, state, per_example, {"image": x, "label": y}, jax.random.key(0)
    )
    # by hand, in NumPy: d/dp mean((sum(x @ w) + sum(b) - y)^2); Adam's first step moves
    # every coordinate by lr * sign(g) (m/sqrt(v) = g/|g|); decoupled decay on w only
    w, b = np.asarray(w0["w"]), np.asarray(w0["b"])
    err = (np.asarray(x) @ w).sum(1) + b.sum() - np.asarray(y)
    gw = np.mean([2 * e * np.outer(xi, np.ones(2)) for e, xi in zip(err, np.asarray(x))], 0)
    gb = np.full(2, np.mean(2 * err))
    np.testing.assert_allclose(metrics["loss"], np.mean(err**2), rtol=1e-6)
    np.testing.assert_allclose(metrics["err"], np.mean(err), rtol=1e-6)
    np.testing.assert_allclose(
        metrics["grad_norm"], np.sqrt((gw**2).sum() + (gb**2).sum()), rtol=1e-6
    )
    np.testing.assert_allclose(new.params["w"], w - 0.1 * (np.sign(gw) + 0.5 * w), atol=1e-5)
    np.testing.assert_allclose(new.params["b"], b - 0.1 * np.sign(gb), atol=1e-5)
    assert int(new.step) == 1


def test_lr_scales_scale_the_whole_update():
    p = {"a": jnp.ones((2, 2)), "c": jnp.ones((2, 2))}
    g = {"a": jnp.full((2, 2), 0.3), "c": jnp.full((2, 2), 0.3)}
    plain = optim.adamw(CONSTANT, peak=0.1, weight_decay=0.1)
    scaled = optim.adamw(CONSTANT, peak=0.1, weight_decay=0.1, lr_scales={"a": 1.0, "c": 0.25})
    u1, _ = plain.update(g, plain.init(p), p)
    u2, _ = scaled.update(g, scaled.init(p), p)
    np.testing.assert_allclose(u2["a"], u1["a"])
    np.testing.assert_allclose(u2["c"], 0.25 * np.asarray(u1["c"]), rtol=1e-6)


def test_warmup_cosine_of_the_peak_matches_optax_schedule():
    """The schedule with its peak as data equals optax's warmup_cosine_decay_schedule (float32
    rounding), at a Python peak and a traced one, with an absolute or a relative floor."""
    counts = np.arange(0, 26)
    for warm, floor, share in ((5, 1e-3, 1.0), (5, np.inf, 0.01), (0, 0.5, 1.0)):
        s = optim.WarmupCosine(20, warm, floor=floor, floor_share=share)
        traced = jax.jit(jax.vmap(s, in_axes=(None, 0)))(counts, jnp.array([2.0, 4.0]))
        for peak, got_traced in zip((2.0, 4.0), traced):
            end = min(floor, share * peak)
            ref = optax.warmup_cosine_decay_schedule(0.0, peak, warm, 20, end)
            want = np.array([float(ref(c)) for c in counts])
            np.testing.assert_allclose(np.asarray(s(counts, peak)), want, rtol=2e-6, atol=1e-7)
            np.testing.assert_allclose(np.asarray(got_traced), want, rtol=2e-6, atol=1e-7)


def test_adamw_follows_optax_adamw_and_keeps_its_rate():
    """`optim.adamw` is optax.adamw (same transforms, same order) with the peak in its state:
    5 steps of both agree to float32 rounding, the state holds the rate of the last update,
    and `with_peak` changes the rate without a new program."""
    p = {"w": jnp.array([[1.0, -2.0], [0.5, 3.0]]), "b": jnp.array([0.1, -0.1])}
    sched = optim.WarmupCosine(8, 2, floor=1e-3)
    ours = optim.adamw(sched, peak=0.1, weight_decay=0.05, b2=0.95)
    ref = optax.adamw(
        optax.warmup_cosine_decay_schedule(0.0, 0.1, 2, 8, 1e-3),
        b2=0.95,
        weight_decay=0.05,
        mask=optim.decay_mask,
    )
    grad = lambda q: jax.grad(lambda q: jnp.sum(jnp.sin(q["w"]) ** 2) + jnp.sum(q["b"] ** 3))(q)
    a, sa, b, sb = p, ours.init(p), p, ref.init(p)
    for i in range(5):
        ua, sa = ours.update(grad(a), sa, a)
        ub, sb = ref.update(grad(b), sb, b)
        a, b = optax.apply_updates(a, ua), optax.apply_updates(b, ub)
        assert float(optim.applied_lr(sa)) == pytest.approx(float(sched(i, 0.1)), rel=1e-6)
        chex.assert_trees_all_close(a, b, rtol=1e-5, atol=1e-7)
    assert optim.applied_lr(ref.init(p)) is None  # another optimizer's state has no rate

    @jax.jit
    def one(state, q):
        u, state = ours.update(grad(q), state, q)
        return optax.apply_updates(q, u), state

    fresh = optim.adamw(sched, peak=0.3, weight_decay=0.05, b2=0.95)
    q1, s1 = one(optim.with_peak(ours.init(p), 0.3), p)
    q2, s2 = one(fresh.init(p), p)  # the same program (traced once), bit for bit
    assert one._cache_size() == 1
    chex.assert_trees_all_equal((q1, s1), (q2, s2))
    # a stacked state: each replica at its own peak
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), ours.init(p))
    stacked = optim.with_peak(stacked, jnp.array([0.1, 0.3]))
    qs, ss = jax.vmap(one)(stacked, jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), p))
    np.testing.assert_allclose(np.asarray(optim.applied_lr(ss)), [sched(0, 0.1), sched(0, 0.3)])
    chex.assert_trees_all_close(jax.tree_util.tree_map(lambda x: x[1], qs), q2, rtol=1e-6)


def test_warmup_cosine_reaches_peak_and_end():
    s = optim.WarmupCosine(steps=20, warmup_steps=5, floor=0.1).at(1.0)
    assert float(s(0)) == 0.0 and abs(float(s(5)) - 1.0) < 1e-6
    assert abs(float(s(20)) - 0.1) < 1e-6
    short = optim.WarmupCosine(steps=3, warmup_steps=10, floor=0.0).at(1.0)  # warmup clipped
    assert abs(float(short(2)) - 1.0) < 1e-6


def test_stock_ops_equal_fused_ops_in_values_and_gradients(tiny_cfg):
    fused, stock = _cfg(tiny_cfg, ops="fused"), _cfg(tiny_cfg, ops="stock")
    params = TacMAE.from_config(fused.model, SHAPE, 4).init(jax.random.key(0))
    batch = _batch()
    (l1, g1), (l2, g2) = (
        _loss_and_grads(fused, params, batch),
        _loss_and_grads(stock, params, batch),
    )
    np.testing.assert_allclose(l1, l2, rtol=1e-5)
    chex.assert_trees_all_close(g1, g2, atol=2e-5, rtol=1e-4)


def test_stock_ops_are_jax_nn():
    x = 3.0 * jax.random.normal(jax.random.key(0), (5, 7))
    np.testing.assert_array_equal(ops.get("stock").gelu(x), jax.nn.gelu(x, approximate=False))
    np.testing.assert_array_equal(ops.get("stock").softmax(x), jax.nn.softmax(x, axis=-1))
    with pytest.raises(ValueError, match="model.ops"):
        ops.get("fast")


def test_fast_init_draws_flax_init_values(tiny_cfg):
    for variant in ("tacmae",):  # every part: encoder, decoder, head
        fast = _cfg(tiny_cfg, variant=variant, param_init="fast")
        slow = _cfg(tiny_cfg, variant=variant, param_init="flax")
        a = TacMAE.from_config(fast.model, SHAPE, 4).init(jax.random.key(7))
        b = TacMAE.from_config(slow.model, SHAPE, 4).init(jax.random.key(7))
        chex.assert_trees_all_close(a, b, atol=1e-7)
        ref = jax.jit(flax_init, static_argnums=0)(
            TacMAE.from_config(slow.model, SHAPE, 4), jax.random.key(7)
        )
        chex.assert_trees_all_close(b, ref)


def test_cpu_compile_switch_keeps_the_step(tiny_cfg):
    cfg = _cfg(tiny_cfg)
    model = TacMAE.from_config(cfg.model, SHAPE, 4)
    tx = state_lib.make_optimizer(cfg.opt, cfg.train)
    batch, key = _batch(), jax.random.key(1)
    out = {}
    assert jit_lib.compiler_options("o0") == {"xla_backend_optimization_level": 0}
    assert jit_lib.compiler_options("stock") is None  # XLA_FLAGS and XLA's defaults apply
    for name in ("o1", "o0"):  # o0: the tiny config's, and the suite's XLA_FLAGS (conftest)
        with jit_lib.cpu_compile(name):
            step = step_lib.make_train_step(model, tx)
            state = state_lib.create_state(model, tx, jax.random.key(0))
            out[name] = step(state, batch, key)
    assert jit_lib.compiler_options() == jit_lib.compiler_options("o1")  # restored
    (s1, m1), (s2, m2) = out["o1"], out["o0"]
    np.testing.assert_allclose(m1["loss"], m2["loss"], rtol=1e-6)
    chex.assert_trees_all_close(s1.params, s2.params, atol=1e-6)
    with pytest.raises(ValueError, match="cpu_compile"):
        jit_lib.set_cpu_compile("O3")


@pytest.mark.parametrize(
    "key,value", [("model.ops", "fast"), ("model.param_init", "numpy"), ("train.cpu_compile", "O2")]
)
def test_unknown_switch_values_are_config_errors(tiny_cfg, key, value):
    group, name = key.split(".")
    with pytest.raises(config.TacMAEError, match=key):
        config.validate(config.replace(tiny_cfg, **{group: {name: value}}))
