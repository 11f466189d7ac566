"""Data parallelism on forced CPU devices and over two processes: same results as one device."""

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

TESTS = Path(__file__).parent
ROOT = TESTS.parent

MESH_CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    import jax, numpy as np
    from arrays import ArrayLoader, toy_images
    from tacmae_jax import config
    from tacmae_jax.train import loop
    assert jax.device_count() == 4, jax.devices()
    x, y = toy_images(64, seed=7)
    out = {{}}
    for name, sets in [("one", ["parallel.data_devices=1"]), ("four", []),
                       ("fsdp", ["parallel.fsdp=true"])]:
        cfg = config.load_config({cfg!r}, ["train.steps=4", "train.ckpt_every=2"] + sets)
        r = loop.fit(cfg, {work!r} + "/" + name, ArrayLoader(x, y, 16), image_shape=(32, 32, 3),
                     num_classes=4, progress=False)
        out[name] = (r.last_metrics["loss"], [np.asarray(a) for a in
                                             jax.tree_util.tree_leaves(r.state.params)])
        if name != "one":
            leaf = r.state.params["encoder"]["patch_embed"]["kernel"]
            print(name, "sharding", leaf.sharding.spec)
    for name in ("four", "fsdp"):
        assert abs(out[name][0] - out["one"][0]) < 1e-5, (name, out[name][0], out["one"][0])
        for a, b in zip(out[name][1], out["one"][1]):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    print("OK")
    """
)


def _env(**extra):
    """The environment of a child: the suite's compile flags (tests/conftest.py) stay, a forced
    device count comes only from `extra`."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + extra.pop("XLA_FLAGS", "").split())
    env.update(extra)
    return env


def test_four_devices_match_one(tmp_path, configs_dir):
    script = MESH_CHILD.format(
        tests=str(TESTS), cfg=str(configs_dir / "tiny.py"), work=str(tmp_path)
    )
    res = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=600,
        env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"),
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "OK" in res.stdout
    assert "four sharding P()" in res.stdout  # replicated
    assert "fsdp sharding P('data', None)" in res.stdout  # largest axis sharded


PROC_CHILD = textwrap.dedent(
    """
    import sys, json
    sys.path.insert(0, {tests!r})
    import jax, numpy as np
    from arrays import ArrayLoader, toy_images
    from tacmae_jax import config
    from tacmae_jax.train import loop
    steps = int(sys.argv[1])
    cfg = config.load_config({cfg!r}, ["train.steps=6", "train.ckpt_every=2",
                                      "parallel.distributed=true"])
    x, y = toy_images(64, seed=8)

    class Stop(Exception):
        pass

    class StopAt(ArrayLoader):
        def batch(self, step):
            if step == steps:
                raise Stop
            return super().batch(step)

    try:
        r = loop.fit(cfg, {work!r}, StopAt(x, y, 16), image_shape=(32, 32, 3), num_classes=4,
                     progress=False)
    except Stop:
        print("STOPPED", jax.process_index())
        sys.exit(0)
    assert jax.process_count() == 2
    leaves = [np.asarray(a.addressable_data(0)) for a in
              jax.tree_util.tree_leaves(r.state.params)]
    np.savez({work!r} + f"/params{{jax.process_index()}}.npz", *leaves)
    print("DONE", jax.process_index(), r.resumed_from)
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(script: str, arg: str) -> list[str]:
    port = _free_port()
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, arg],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(
                TACMAE_COORDINATOR=f"127.0.0.1:{port}",
                TACMAE_NUM_PROCESSES="2",
                TACMAE_PROCESS_ID=str(i),
            ),
        )
        for i in range(2)
    ]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
        outs.append(out)
    return outs


@pytest.mark.slow  # by default the sharded step runs in one process (four devices, above)
def test_two_processes_match_single_and_resume(tmp_path, configs_dir, tiny_cfg):
    import jax
    import numpy as np
    from arrays import ArrayLoader, toy_images

    from tacmae_jax import config
    from tacmae_jax.train import loop

    work = tmp_path / "mp"
    script = PROC_CHILD.format(tests=str(TESTS), cfg=str(configs_dir / "tiny.py"), work=str(work))
    outs = _two_processes(script, "3")  # stops after step 3: checkpoint at 2
    assert all("STOPPED" in o for o in outs)
    outs = _two_processes(script, "-1")  # resumes from step 2 and finishes
    assert all("DONE" in o and o.strip().endswith("2") for o in outs), outs

    cfg = config.replace(tiny_cfg, train={"steps": 6, "ckpt_every": 2})
    x, y = toy_images(64, seed=8)
    single = loop.fit(
        cfg,
        tmp_path / "single",
        ArrayLoader(x, y, 16),
        image_shape=(32, 32, 3),
        num_classes=4,
        progress=False,
    )
    want = [np.asarray(a) for a in jax.tree_util.tree_leaves(single.state.params)]
    for i in range(2):
        got = np.load(work / f"params{i}.npz")
        for j, w in enumerate(want):
            np.testing.assert_allclose(got[f"arr_{j}"], w, rtol=1e-4, atol=1e-5)
    assert (work / "export" / "model.json").is_file()


def test_the_command_line_starts_the_distributed_runtime(tmp_path):
    # `tacmae pretrain --distributed` always failed: the command line's signal handlers asked
    # jax.process_count(), which starts the backend, before the command called
    # jax.distributed.initialize (which must come first). One process of a one-process run
    # goes through the same order as each of several (the two-process run: the slow test).
    env = _env(
        TACMAE_COORDINATOR=f"127.0.0.1:{_free_port()}",
        TACMAE_NUM_PROCESSES="1",
        TACMAE_PROCESS_ID="0",
    )
    work = tmp_path / "run"
    args = ["pretrain", "--distributed", "--config", "tiny", "--workdir", str(work), "--quiet",
            "--set", "train.steps=2", "--set", "train.ckpt_every=2"]  # fmt: skip
    res = subprocess.run(
        [sys.executable, "-m", "tacmae_jax.cli", *args],
        capture_output=True, text=True, timeout=600, env=env,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    assert (work / "export" / "model.json").is_file()
