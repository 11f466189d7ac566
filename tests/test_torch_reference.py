"""The PyTorch reference of `bench/torch_reference.py` is the JAX model's twin: the same
trainable parameter count and the same matmul FLOPs in a forward pass (tiny config), and
the machine meter reads the CPU flags that key the benchmark's tables.

The torch tests are skipped when torch is not installed (`pip install -e '.[bench]'`)."""


import jax
import jax.numpy as jnp
import pytest

from tacmae_jax import config as config_lib
from tacmae_jax.benchmark import machine, measure
from tacmae_jax.models.tacmae import TacMAE, count_params
from tacmae_jax.train import step as step_lib

CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512bw avx512_bf16 amx_tile amx_bf16 amx_int8

processor\t: 1
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu
"""


def test_machine_meter_parses_model_and_flags(tmp_path):
    model, flags = machine.parse_cpuinfo(CPUINFO)
    assert model == "Intel(R) Xeon(R) Platinum 8480+"
    assert machine.isa_of(flags) == ["avx2", "avx512f", "avx512_bf16", "amx_bf16"]
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO.replace(" avx512f avx512bw avx512_bf16 amx_tile amx_bf16", ""))
    info = machine.cpu_info(str(path))
    assert info == {"cpu": "Intel(R) Xeon(R) Platinum 8480+", "isa": ["avx2"]}
    assert machine.machine_key(info) == "Intel(R) Xeon(R) Platinum 8480+ [avx2]"
    lscpu = "Model name:            AMD EPYC\nFlags:                 fpu avx2 fma\n"
    assert machine.parse_cpuinfo(lscpu) == ("AMD EPYC", {"fpu", "avx2", "fma"})
    # a vague model name: the family and model numbers tell Zen 2 from Zen 3
    zen3 = "cpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: avx2\n"
    path.write_text(zen3)
    info = machine.cpu_info(str(path))
    assert info == {"cpu": "AMD EPYC", "isa": ["avx2"], "cpu_family": 25, "cpu_model": 1}
    assert machine.machine_key(info) == "AMD EPYC (family 25 model 1) [avx2]"
    assert machine.cpu_generation("CPU family:  23\nModel:  49\nModel name:  AMD EPYC\n") == {
        "cpu_family": 23,
        "cpu_model": 49,
    }
    assert machine.cpu_generation("model name\t: AMD EPYC\n") == {}


def _reference(bench_script):
    pytest.importorskip("torch")
    return bench_script("torch_reference")


@pytest.mark.parametrize("ratio", [0.5, 0.75])
def test_torch_reference_matches_jax_params_and_forward_flops(configs_dir, bench_script, ratio):
    tr = _reference(bench_script)
    cd = config_lib.load_configdict(str(configs_dir / "tiny.py"))
    cfg, model, _, images, labels = tr.build(cd, ratio, batch_size=4)
    shape = (*cfg.data.image_size, cfg.data.channels)
    jax_model = TacMAE.from_config(cfg.model, shape, cfg.data.synth.num_classes)
    params = jax_model.init(jax.random.key(0))
    assert tr.count_params(model) == count_params(params)

    batch = {"image": jnp.asarray(images.numpy()), "label": jnp.asarray(labels.numpy())}
    keys = step_lib.example_keys(jax.random.key(1), jnp.int32(0), 4)
    loss = lambda p: step_lib.batch_loss(jax_model, p, batch, keys)  # noqa: E731
    jax_flops = measure.matmul_flops(loss, params)
    # torch's FlopCounterMode does not see the CPU kernel of scaled_dot_product_attention:
    # count on the written-out attention, whose values are the same
    explicit = tr.TorchMAE(cfg.model, shape, cfg.data.synth.num_classes, sdpa=False)
    assert tr.forward_matmul_flops(explicit, images, labels, ratio) == jax_flops > 0


def test_torch_reference_trains_and_sdpa_equals_written_attention(configs_dir, bench_script):
    tr = _reference(bench_script)
    torch = tr.torch
    cd = config_lib.load_configdict(str(configs_dir / "tiny.py"))
    cfg, model, opt, images, labels = tr.build(cd, 0.5, batch_size=8)
    shape = (*cfg.data.image_size, cfg.data.channels)
    explicit = tr.TorchMAE(cfg.model, shape, cfg.data.synth.num_classes, sdpa=False)
    explicit.load_state_dict(model.state_dict())
    torch.manual_seed(3)
    a = model(images, labels, 0.5)[0]
    torch.manual_seed(3)
    b = explicit(images, labels, 0.5)[0]
    assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    step = tr.make_train_step(model, opt, cfg, 0.5)
    losses = [float(step(images, labels)["loss"]) for _ in range(6)]
    assert all(map(torch.isfinite, map(torch.tensor, losses))) and losses[-1] < losses[0]
