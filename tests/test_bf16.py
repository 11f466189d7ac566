"""The bfloat16 step: bf16 dot operands with f32 accumulation in every Dense dot of the
compiled step, forward and backward (checked on the lowering, which needs no bf16 hardware),
the weight gradients as chunked contractions where bf16 dots run, attention's batched dots
in f32 on the CPU, f32 activations between the dots on the CPU, a step that runs (vmapped
over replicas too) and whose losses follow the float32 step, and `compute_dtype = "auto"`."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tacmae_jax import config, hardware
from tacmae_jax.models import ops, vit
from tacmae_jax.models.tacmae import TacMAE
from tacmae_jax.train import state as state_lib
from tacmae_jax.train import step as step_lib
from tests.arrays import ArrayLoader, toy_images

SHAPE = (16, 16, 3)
DOT = re.compile(
    r"stablehlo\.dot_general .*: \((tensor<[^>]*>), (tensor<[^>]*>)\) -> (tensor<[^>]*>)"
)


def _setup(tiny_cfg, dtype, variant="tacmae"):
    cfg = config.replace(
        tiny_cfg,
        model={"patch_size": 4, "enc_depth": 1, "compute_dtype": dtype, "variant": variant},
        train={"steps": 50, "batch_size": 8},
        opt={"warmup_steps": 5},
    )
    model = TacMAE.from_config(cfg.model, SHAPE, 4)
    return cfg, model, state_lib.make_optimizer(cfg.opt, cfg.train)


def _batch(n=8, seed=0):
    images, labels = toy_images(n, hw=SHAPE[:2], num_classes=4, seed=seed)
    return {"image": jnp.asarray(images), "label": jnp.asarray(labels)}


@pytest.mark.parametrize("variant", ["tacmae", "vit"])
def test_every_dense_dot_of_the_bf16_step_takes_bf16_and_accumulates_in_f32(
    tiny_cfg, variant, monkeypatch
):
    # the lowering a CPU with bf16 matrix units gets (lowering needs no such unit)
    monkeypatch.setattr(hardware, "bf16_matmul_units", lambda: True)
    _, model, tx = _setup(tiny_cfg, "bfloat16", variant)
    state = jax.eval_shape(lambda k: state_lib._create(model, tx, k), jax.random.key(0))

    def step(s, b, k):
        return step_lib.train_step(model, tx, s, b, k)

    text = jax.jit(step).lower(state, _batch(), jax.random.key(1)).as_text()
    dots = [(m.groups(), "batching_dims" in m.group(0)) for m in DOT.finditer(text)]
    dense = [d for d, batched in dots if not batched]
    batched = [d for d, b in dots if b]
    # forward, input gradient and weight gradient of each of the 6 (ViT: 5) Dense layers per
    # block ... at least 3 dots per Dense layer
    assert len(dense) >= 3 * 6, len(dense)
    bad = [d for d in dense if not (d[0].endswith("xbf16>") and d[1].endswith("xbf16>"))]
    bad += [d for d, _ in dots if not d[2].endswith("xf32>")]
    assert not bad, bad[:3]
    # attention's batched dots: XLA:CPU does not run them in bf16 on every CPU with bf16
    # units (AVX512-BF16 without AMX: "Unsupported element type for DotThunk"), so on the
    # CPU they take the bf16-rounded operands as f32
    assert len(batched) >= 6, len(batched)
    if hardware.backend() == "cpu":
        assert not [d for d in batched if "bf16" in d[0] + d[1]], batched[:3]


def test_batched_dots_take_bf16_where_the_backend_runs_them(monkeypatch):
    monkeypatch.setattr(hardware, "backend", lambda: "gpu")
    text = jax.jit(lambda a, b: ops.bf16_einsum("bik,bkj->bij", a, b)).lower(
        jnp.ones((2, 3, 4)), jnp.ones((2, 4, 5))
    ).as_text()
    assert "xbf16>, tensor<2x4x5xbf16>) -> tensor<2x3x5xf32>" in text


def test_f32_step_has_no_bf16(tiny_cfg):
    _, model, tx = _setup(tiny_cfg, "float32")
    state = jax.eval_shape(lambda k: state_lib._create(model, tx, k), jax.random.key(0))
    text = (
        jax.jit(lambda s, b, k: step_lib.train_step(model, tx, s, b, k))
        .lower(state, _batch(), jax.random.key(1))
        .as_text()
    )
    assert "bf16" not in text


def test_bf16_einsum_gradients_match_f32():
    a = jax.random.normal(jax.random.key(0), (5, 6, 7))
    b = jax.random.normal(jax.random.key(1), (5, 7, 3))
    w = jax.random.normal(jax.random.key(2), (5, 6, 3))
    spec = "bik,bkj->bij"
    f = lambda fn: jax.jit(jax.grad(lambda x, y: jnp.sum(w * fn(x, y)), argnums=(0, 1)))(a, b)
    ga = f(lambda x, y: ops.bf16_einsum(spec, x, y))
    gb = f(lambda x, y: jnp.einsum(spec, x, y))
    for u, v in zip(ga, gb):
        assert u.dtype == jnp.float32
        np.testing.assert_allclose(u, v, rtol=0.05, atol=0.05 * float(jnp.abs(v).max()))


def test_bf16_losses_follow_f32_over_50_steps(tiny_cfg):
    """Same init, data and masks: the bf16 run's loss stays within 5% (+0.02) of the f32
    run's at every one of 50 steps."""
    curves = {}
    images, labels = toy_images(64, hw=SHAPE[:2], num_classes=4)
    for dtype in ("float32", "bfloat16"):
        cfg, model, tx = _setup(tiny_cfg, dtype)
        step = step_lib.make_train_step(model, tx)
        state = state_lib.create_state(model, tx, jax.random.key(0))
        losses = []
        for _, b in ArrayLoader(images, labels, 8).iterate(0, 50):
            state, m = step(state, b, jax.random.key(1))
            losses.append(float(m["loss"]))
        curves[dtype] = np.array(losses)
    f32, bf16 = curves["float32"], curves["bfloat16"]
    assert np.all(np.isfinite(bf16))
    assert np.all(np.abs(bf16 - f32) <= 0.05 * np.abs(f32) + 0.02), np.abs(bf16 - f32).max()
    assert f32[-10:].mean() < f32[:5].mean()  # the runs did train


@pytest.mark.parametrize("variant", ["tacmae", "vit"])
def test_the_bf16_step_runs_vmapped_over_replicas(tiny_cfg, variant):
    """The experiment trains its seeds in one vmapped step, where every Dense dot gets a
    replica axis: on this machine's CPU that program must run, not only lower."""
    _, model, tx = _setup(tiny_cfg, "bfloat16", variant)
    keys = jax.random.split(jax.random.key(0), 2)
    states = jax.jit(jax.vmap(lambda k: state_lib._create(model, tx, k)))(keys)
    one = _batch()
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x[::-1]]), one)
    step = jax.jit(jax.vmap(lambda s, b, k: step_lib.train_step(model, tx, s, b, k)))
    _, metrics = step(states, batch, keys)
    loss = np.asarray(metrics["loss"])
    assert loss.shape == (2,) and np.all(np.isfinite(loss)), loss


def test_auto_compute_dtype_follows_the_cpu(monkeypatch):
    monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx2", "amx_bf16"}))
    assert hardware.resolve_compute_dtype("auto") == "bfloat16"
    if jax.default_backend() == "cpu":
        monkeypatch.setattr(hardware, "cpu_flags", lambda: frozenset({"avx2", "fma"}))
        assert hardware.resolve_compute_dtype("auto") == "float32"
        # AVX512-BF16 without AMX (AMD Zen 5): the bf16 step is the faster (bench/bf16_step.py)
        flags = frozenset({"avx2", "avx512f", "avx512_bf16"})
        monkeypatch.setattr(hardware, "cpu_flags", lambda: flags)
        assert hardware.resolve_compute_dtype("auto") == "bfloat16"
    assert hardware.resolve_compute_dtype("float32") == "float32"
    assert hardware.resolve_compute_dtype("bfloat16") == "bfloat16"


def test_bf16_weight_gradients_are_one_dot_over_the_batch(tiny_cfg):
    """No per-example weight-gradient dot `[B, K, N]` (and a sum) in the compiled step: each
    Dense kernel's gradient contracts the batch's tokens in one dot."""
    _, model, tx = _setup(tiny_cfg, "bfloat16")
    state = jax.eval_shape(lambda k: state_lib._create(model, tx, k), jax.random.key(0))
    kernels = {tuple(x.shape) for x in jax.tree_util.tree_leaves(state.params) if len(x.shape) == 2}
    step = jax.jit(lambda s, b, k: step_lib.train_step(model, tx, s, b, k))
    text = step.lower(state, _batch(), jax.random.key(1)).compile().as_text()
    shapes = re.findall(r"= f32\[(\d+),(\d+),(\d+)\]\{[0-9,]*\} dot\(", text)
    per_example = [s for s in shapes if int(s[0]) == 8 and (int(s[1]), int(s[2])) in kernels]
    assert not per_example, per_example


def _bf16_rounded(x: np.ndarray) -> np.ndarray:
    return np.asarray(jnp.asarray(x, jnp.bfloat16).astype(jnp.float32), np.float64)


@pytest.mark.parametrize("rows, chunk", [(2048, 64), (608, 32), (96, 32), (600, 8), (37, 0)])
def test_row_chunk(rows, chunk):
    assert ops._row_chunk(rows) == chunk


@pytest.mark.parametrize("chunk", [0, 8, 32])
def test_bf16_weight_gradient_matches_numpy(chunk):
    """x^T g of the bf16-rounded operands, summed in float64 by NumPy, against the 2-D dot
    and the chunked contraction (each bf16 product is exact in f32; only the f32 sums differ).
    Where the CPU has no bf16 units the same dots run on the rounded values in f32."""
    rng = np.random.default_rng(chunk)
    x = rng.standard_normal((4, 24, 12)).astype(np.float32)  # leading axes: examples, tokens
    g = rng.standard_normal((4, 24, 10)).astype(np.float32)
    got = jax.jit(lambda a, b: ops._weight_grad(a, b, True, chunk))(x, g)
    want = _bf16_rounded(x).reshape(-1, 12).T @ _bf16_rounded(g).reshape(-1, 10)
    assert got.dtype == jnp.float32 and got.shape == (12, 10)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _dot_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if "stablehlo.dot_general" in line]


def test_bf16_weight_gradients_are_chunked_where_bf16_dots_run(tiny_cfg, monkeypatch):
    """Where bf16 dots run (patched: lowering needs no bf16 unit), each Dense kernel's
    gradient contracts chunks of token rows (two contracted axes, bf16 operands); without
    bf16 units it stays one 2-D dot."""
    _, model, tx = _setup(tiny_cfg, "bfloat16")
    state = jax.eval_shape(lambda k: state_lib._create(model, tx, k), jax.random.key(0))

    def lowered() -> str:
        step = jax.jit(lambda s, b, k: step_lib.train_step(model, tx, s, b, k))
        return step.lower(state, _batch(), jax.random.key(1)).as_text()

    chunked = re.compile(r"contracting_dims = \[0, 1\] x \[0, 1\].*xbf16>, tensor<.*xbf16>\)")
    monkeypatch.setattr(hardware, "bf16_matmul_units", lambda: True)
    kernels = [x for x in jax.tree_util.tree_leaves(state.params) if len(x.shape) == 2]
    assert len([d for d in _dot_lines(lowered()) if chunked.search(d)]) == len(kernels)
    monkeypatch.setattr(hardware, "bf16_matmul_units", lambda: False)
    assert not [d for d in _dot_lines(lowered()) if "contracting_dims = [0, 1]" in d]


_ELEMENTWISE = re.compile(r"stablehlo\.(add|multiply|subtract|exponential|erf|maximum)\b.*")


def _bf16_elementwise_ops(backend: str, monkeypatch) -> list[str]:
    monkeypatch.setattr(hardware, "backend", lambda: backend)
    model = TacMAE.from_config(
        config.replace(
            config.Config(), model={"patch_size": 4, "enc_depth": 1, "compute_dtype": "bfloat16"}
        ).model,
        SHAPE,
        4,
    )
    params = jax.eval_shape(model.init, jax.random.key(0))
    patches = jnp.zeros((2, model.num_patches, model.patch_dim))
    text = jax.jit(lambda p, x: model.encoder.apply({"params": p}, x)).lower(
        params["encoder"], patches
    ).as_text()
    return [m.group(0) for m in _ELEMENTWISE.finditer(text) if "bf16" in m.group(0)]


def test_bf16_activations_are_f32_on_the_cpu_and_bf16_elsewhere(monkeypatch):
    """XLA:CPU rounds after every bf16 elementwise op; on the CPU the bf16 encoder's adds,
    GELU and LayerNorm work in f32, on an accelerator (patched) in bf16."""
    assert vit.activation_dtype(jnp.float32) == jnp.float32
    assert not _bf16_elementwise_ops("cpu", monkeypatch)
    assert vit.activation_dtype(jnp.bfloat16) == jnp.float32
    assert _bf16_elementwise_ops("gpu", monkeypatch)
    assert vit.activation_dtype(jnp.bfloat16) == jnp.bfloat16
