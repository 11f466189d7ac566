"""The throughput benchmark runs at a tiny size and writes its JSON, markdown and PNG.

Numbers are never checked here (benchmarks are not unit tests), only that they are there.
"""

import json

import pytest

from tacmae_jax import benchmark, cli
from tacmae_jax.benchmark import measure
from tacmae_jax.errors import TacMAEError

REQUIRED = (
    "variant",
    "mask_ratio",
    "compute_dtype",
    "train_images_per_s",
    "encode_images_per_s",
    "compile_s",
    "init_s",
    "peak_rss_mb",
    "flops_per_step",
    "matmul_peak_share",
    "float32_peak_share",
    "bfloat16_peak_share",
)
TINY = ["--steps", "1", "--windows", "1", "--warmup", "1", "--max-windows", "2"]
TINY += ["--peak-n", "128", "--no-data", "--quiet"]


def _check_outputs(out, rows_expected):
    (json_path,) = out.glob("*.json")
    result = json.loads(json_path.read_text())
    rows = result["rows"]
    assert [(r["variant"], r["mask_ratio"], r["compute_dtype"]) for r in rows] == rows_expected
    for row in rows:
        missing = [k for k in REQUIRED if k not in row]
        assert not missing, missing
        assert row["train_images_per_s"] > 0 and row["flops_per_step"] > 0
    assert set(result["matmul_peak_gflops"]) == {"float32", "bfloat16"}
    assert result["machine"]["cores"] >= 1
    table = json_path.with_suffix(".md").read_text()
    assert table.count("\n| ") == len(rows)  # a line per row below the header
    assert json_path.with_suffix(".png").stat().st_size > 1000


def test_benchmark_in_process_writes_table_plot_and_results_md(
    configs_dir, tmp_path, monkeypatch
):
    # Only config B may write RESULTS.md (its throughput blocks sit under config B's heading);
    # the tiny config stands in for it here, so the block says "config B".
    from tacmae_jax.benchmark import runner

    monkeypatch.setattr(runner, "is_config_b", lambda cfg, batch_size=0: True)
    results_md = tmp_path / "RESULTS.md"
    results_md.write_text("# Results\n\nhand-written notes\n")
    args = ["--config", str(configs_dir / "tiny.py"), "--ratios", "0.5", "--dtypes", "float32"]
    args += ["--memory-size", "0", "--in-process", "--out", str(tmp_path / "out")]
    args += ["--results-md", str(results_md), *TINY]
    assert benchmark.main(args) == 0
    _check_outputs(tmp_path / "out", [("tacmae", 0.5, "float32"), ("vit", 0.0, "float32")])
    text = results_md.read_text()
    assert "hand-written notes" in text and text.count(benchmark.RESULTS_BEGIN) == 1
    assert "| vit | 32 | 0.0 | float32 |" in text
    assert "config B (`configs/bench.py`)), `" in text


def test_results_md_keeps_notes_and_replaces_the_generated_block(tmp_path):
    path = tmp_path / "RESULTS.md"
    path.write_text("# Results\n\nnotes before\n")
    machine = {"cpu": "cpu", "cores": 2, "isa": [], "memory_gb": 1, "jax": "x", "load_avg_1m": 0}
    benchmark.update_results_md(path, "table one\n", "cmd", machine)
    path.write_text(path.read_text() + "\nnotes after\n")
    benchmark.update_results_md(path, "table two\n", "cmd", machine)
    text = path.read_text()
    assert "table two" in text and "table one" not in text
    assert text.index("notes before") < text.index("table two") < text.index("notes after")


def test_cli_bench_measures_a_row_in_a_fresh_process(configs_dir, tmp_path):
    args = ["bench", "--config", str(configs_dir / "tiny.py"), "--ratios", "--no-vit"]
    args += ["--dtypes", "bfloat16", "--memory-size", "48"]
    args += ["--out", str(tmp_path), "--results-md", "", *TINY]
    assert cli.main(args) == 0
    _check_outputs(tmp_path, [("tacmae", 0.7, "bfloat16")])
    rows = json.loads(next(tmp_path.glob("*.json")).read_text())["rows"]
    assert rows[0]["image_size"] == 48 and rows[0]["num_patches"] == 36


def test_timed_windows_reports_every_window():
    # every window is clean: the load share is at most 1 (the meter clamps it)
    timing = benchmark.Timing(steps=1, windows=2, max_windows=3, max_other_load=1.5)
    res = benchmark.timed_windows(lambda: 10, timing)
    assert len(res["windows"]) == 2 and res["clean_windows"] == 2 and res["median"] > 0


def test_ratio_interval_against_numpy_and_its_readings():
    import math

    import numpy as np

    from tacmae_jax.benchmark import report

    ratios = [0.89, 1.22, 1.00, 0.96, 0.92]
    mean, lo, hi = report.ratio_interval(ratios)
    logs = np.log(ratios)
    half = 2.776 * logs.std(ddof=1) / math.sqrt(5)  # t(0.975, 4 df)
    assert mean == np.exp(logs.mean()).item()
    assert (lo, hi) == (np.exp(logs.mean() - half).item(), np.exp(logs.mean() + half).item())
    assert report.ratio_reading(lo, hi).startswith("level")
    assert report.ratio_reading(*report.ratio_interval([1.17, 1.17, 1.27, 1.14, 1.21])[1:]) == (
        "ahead"
    )
    assert report.ratio_reading(*report.ratio_interval([0.80, 0.85, 0.83])[1:]) == "behind"
    assert math.isnan(report.ratio_interval([1.1])[1])  # one pair: no interval
    assert report._t975(11) == 2.228  # between table rows: the wider one


def test_settle_runs_windows_until_the_heap_stops_growing(monkeypatch):
    from tacmae_jax.benchmark import measure

    def faults_per_window(seq):
        state = {"total": 0, "windows": 0}
        monkeypatch.setattr(measure, "_minor_faults", lambda: state["total"])

        def run():
            state["total"] += seq[state["windows"]]
            state["windows"] += 1
            return 1

        return run

    timing = measure.Timing(max_settle=4)
    assert measure.settle(faults_per_window([140_000, 140_000, 12, 0]), timing) == [
        140_000,
        140_000,
        12,
    ]
    assert measure.settle(faults_per_window([0, 0]), timing) == [0]
    assert len(measure.settle(faults_per_window([9_000] * 9), timing)) == 4  # gives up


def test_torch_table_reads_each_mask_ratio():
    from tacmae_jax.benchmark import report

    def row(fw, rep, mask, ips):
        return {
            "framework": fw,
            "repeat": rep,
            "mask_ratio": mask,
            "train_images_per_s": ips,
            "train_cpu_s_per_image": 0.05,
            "batch_size": 32,
            "other_load": 0.0,
        }

    rows = []
    for rep, (t, j) in enumerate([(100.0, 120.0), (90.0, 110.0), (95.0, 118.0)]):
        rows += [row("torch", rep, 0.9, t), row("jax", rep, 0.9, j)]
    rows += [row("torch", 0, 0.1, 40.0), row("jax", 0, 0.1, 38.0)]
    table = report.torch_table(rows)
    line9 = next(x for x in table.splitlines() if x.startswith("| 0.9 | 3 |"))
    assert line9.endswith("| ahead |")
    line1 = next(x for x in table.splitlines() if x.startswith("| 0.1 | 1 |"))
    assert "one pair" in line1


def test_torch_table_pairs_each_jax_dtype_with_the_torch_row_of_its_repeat():
    from tacmae_jax.benchmark import report

    def row(fw, rep, ips, dtype="float32"):
        return {
            "framework": fw,
            "repeat": rep,
            "mask_ratio": 0.7,
            "compute_dtype": dtype,
            "train_images_per_s": ips,
            "train_cpu_s_per_image": 0.05,
            "batch_size": 32,
            "other_load": 0.0,
        }

    rows = []
    for rep, (t, f, b) in enumerate([(100.0, 120.0, 80.0), (50.0, 61.0, 41.0), (80.0, 95.0, 66.0)]):
        rows += [row("torch", rep, t), row("jax", rep, f), row("jax", rep, b, "bfloat16")]
    lines = report.torch_table(rows).splitlines()
    assert "| jax dtype |" in lines[0]
    # repeat 1's torch row was slow: each of its JAX rows is paired with it, not another's
    assert any(x.startswith("| 1 | 0.7 | bfloat16 | 50.0 | 41.0 | 0.82x |") for x in lines)
    f32 = next(x for x in lines if x.startswith("| 0.7 | float32 | 3 |"))
    bf16 = next(x for x in lines if x.startswith("| 0.7 | bfloat16 | 3 |"))
    assert f32.endswith("| ahead |") and bf16.endswith("| behind |")
    assert lines.index(f32) < lines.index(bf16)


def test_dots_einsum_flops_and_canonical_layout_against_numpy(bench_script):
    import jax.numpy as jnp
    import numpy as np
    from jax import lax

    dots = bench_script("dots")
    rng = np.random.default_rng(0)
    cases = [  # (lhs, rhs, dimension numbers): forward, input and weight gradients, attention
        ((6, 4), (4, 5), (((1,), (0,)), ((), ()))),
        ((6, 5), (4, 5), (((1,), (1,)), ((), ()))),
        ((6, 4), (6, 5), (((0,), (0,)), ((), ()))),
        ((2, 3, 7, 4), (2, 3, 4, 7), (((3,), (2,)), ((0, 1), (0, 1)))),
        ((2, 7, 3, 4), (2, 7, 3, 4), (((1,), (1,)), ((0, 2), (0, 2)))),
    ]
    for lhs, rhs, dims in cases:
        a = rng.standard_normal(lhs).astype(np.float32)
        b = rng.standard_normal(rhs).astype(np.float32)
        d = measure.Dot(lhs, rhs, dims, "float32", "float32")
        want = np.asarray(lax.dot_general(jnp.asarray(a), jnp.asarray(b), dims))
        np.testing.assert_allclose(np.einsum(d.einsum(), a, b), want, rtol=1e-5, atol=1e-5)
        (lc, rc), (lb, rb) = dims
        k = int(np.prod([lhs[i] for i in lc]))
        assert d.flops == 2 * want.size * k  # one multiply-add per output element and k
        cl, cr, cdims = dots.canonical(d)
        assert cdims[0] == ((len(cl) - 1,), (len(cr) - 2,))  # [.., M, K] x [.., K, N]
        assert (
            2 * int(np.prod(cl)) * cr[-1] == d.flops and int(np.prod(cl[:-1])) * cr[-1] == want.size
        )


def test_dots_of_a_jitted_gradient_are_found_and_counted():
    import jax
    import jax.numpy as jnp

    @jax.jit
    def loss(x, w1, w2):
        return jnp.sum(jax.jit(lambda h: h @ w2)(jnp.tanh(x @ w1)))

    x, w1, w2 = jnp.ones((8, 3)), jnp.ones((3, 4)), jnp.ones((4, 2))
    found = measure.jaxpr_dots(jax.make_jaxpr(jax.grad(loss, argnums=(1, 2)))(x, w1, w2))
    # 2 forward dots; backward: dw2, dh (input gradient of the second), dw1 (none for x)
    assert sum(found.values()) == 5
    assert {d.flops for d in found} == {2 * 8 * 3 * 4, 2 * 8 * 4 * 2}
    assert all(d.lhs_dtype == "float32" for d in found)


def test_dots_bench_on_the_tiny_config_writes_rows_and_its_block(
    bench_script, configs_dir, tmp_path
):
    import json

    dots = bench_script("dots")
    md, out = tmp_path / "RESULTS.md", tmp_path / "dots.json"
    argv = ["--config", str(configs_dir / "tiny.py"), "--mask-ratio", "0.5", "--reps", "1"]
    argv += ["--no-bf16", "--top", "3", "--out", str(out), "--results-md", str(md)]
    assert dots.main(argv) == 0
    (res,) = json.loads(out.read_text())["results"]
    assert res["totals"]["dots"] == sum(r["count"] for r in res["rows"]) > 10
    assert all(r["jax_us"] > 0 and r["jax_canonical_us"] > 0 for r in res["rows"])
    text = md.read_text()
    assert dots.HEADING in text and "<!-- bench-dots:begin" in text
    assert text.count("\n| `") == 3  # the top 3 dots


def test_microbatches_bench_alternates_splits_and_tabulates_medians(
    bench_script, monkeypatch, capsys
):
    # The rows are the benchmark's own (`row_in_subprocess`, tested above); here they are
    # stood in for, to check the order (m alternating within a repeat), the override each row
    # gets and the medians of the table.
    mb = bench_script("microbatches")
    calls = []

    def fake_row(config, overrides, spec, timing, encode=True):
        m = int(overrides[0].split("=")[1])
        calls.append((spec.image_size, m))
        rss = 1000.0 / m + len(calls)  # distinct per call: the median is of two rows
        return {"peak_rss_mb": rss, "train_images_per_s": 10.0 * m, "compile_s": 1.0,
                "loss_after_warmup": 1.25}  # fmt: skip

    monkeypatch.setattr(mb.measure, "row_in_subprocess", fake_row)
    assert mb.main(["--sizes", "64", "--microbatches", "1", "4", "--repeats", "2"]) == 0
    assert calls == [(64, 1), (64, 4), (64, 1), (64, 4)]
    out = capsys.readouterr().out
    assert "| 64 | 1 | 1002 | 10.0 | 1.0 |" in out  # median of 1001 and 1003
    assert "| 64 | 4 | 253 | 40.0 | 1.0 |" in out  # median of 252 and 254
    with pytest.raises(SystemExit):
        mb.main(["--microbatches", "3"])  # does not split a batch of 32


def test_in_flight_bench_alternates_and_pairs_each_repeat(bench_script, monkeypatch, capsys):
    # rows stood in for (as above): the order alternates within each pair of rows, each row
    # gets its override, and each pair's ratio is of its own two rows
    inf = bench_script("in_flight")
    calls = []

    def fake_row(config, overrides, spec, timing, encode=True):
        n = int(overrides[0].split("=")[1])
        calls.append((spec.image_size, n))
        rep = (len(calls) - 1) // 2
        ips = {0: 20.0 * (rep + 1), 1: 30.0 * (rep + 1)}[n]  # 1.5x in every pair
        return {"train_images_per_s": ips, "peak_rss_mb": 1000.0 + 100 * n,
                "train_windows": [ips], "settle_faults": [0], "other_load": 0.0}  # fmt: skip

    monkeypatch.setattr(inf.measure, "row_in_subprocess", fake_row)
    assert inf.main(["--sizes", "96", "--repeats", "2"]) == 0
    assert calls == [(96, 0), (96, 1), (96, 1), (96, 0)]
    out = capsys.readouterr().out
    assert "| 96 | 30.0, 1000 | 45.0, 1100 | 1.50x [1.50, 1.50] |" in out


def test_contact_indenters_pairs_the_balanced_scores_with_the_defaults(bench_script):
    # known IoUs: the balance lifts every cylinder by 0.2 and leaves the spheres, per press;
    # 9 presses a kind (a verdict needs intervals.MIN_ITEMS = 8 independent presses)
    ind = bench_script("contact_indenters")
    default = {"sphere": [0.9, 0.8, 0.85] * 3, "cylinder": [0.3, 0.5, 0.4] * 3}
    balanced = {"sphere": [0.9, 0.8, 0.85] * 3, "cylinder": [0.5, 0.7, 0.6] * 3}
    d = ind.balanced_vs_default(balanced, default)
    assert d["sphere"] == {"diff": 0.0, "lo": 0.0, "hi": 0.0, "verdict": "unresolved"}
    assert d["cylinder"]["diff"] == pytest.approx(0.2) and d["cylinder"]["verdict"] == "holds"
    assert d["all"]["diff"] == pytest.approx(0.1) and d["all"]["lo"] > 0
    worse = ind.balanced_vs_default(
        {"cylinder": [0.1, 0.3, 0.2] * 3}, {"cylinder": [0.3, 0.5, 0.4] * 3}
    )
    assert worse["cylinder"]["verdict"] == "reversed"


def test_preempt_sweep_reads_each_ending_and_compares_without_times(bench_script):
    pre = bench_script("preempt")
    assert pre.ending(75, True) == "stopped"
    assert pre.ending(0, True) == "lost"  # still running when the signal went, yet exit 0
    assert pre.ending(0, False) == "finished"
    assert pre.ending(-15, True) == "unhandled" and pre.ending(-15, False) == "finished"
    assert pre.ending(139, True) == "exit 139"
    a = {"seeds": [{"zero_shot": 0.5, "run_dir": "/a/x", "probe": float("nan")}],
         "train_seconds": 1.0, "images_per_s": 80.0, "lr": 1e-3}
    b = {"seeds": [{"zero_shot": 0.5, "run_dir": "/b/y", "probe": float("nan")}],
         "train_seconds": 2.5, "images_per_s": 95.0, "lr": 1e-3}
    assert pre.comparable(a) == pre.comparable(b)
    assert pre.comparable(a) != pre.comparable({**b, "lr": 2e-3})
    rows = [{"ending": e, "identical": same} for e, same in
            [("stopped", True), ("lost", True), ("exit 139", True), ("unhandled", False),
             ("finished", True)]]
    assert [r["ending"] for r in pre.wrong(rows)] == ["lost", "exit 139", "unhandled"]


def test_bf16_step_bench_summary_against_known_windows(bench_script):
    b = bench_script("bf16_step")
    times = {"float32": [2.0, 4.0], "bfloat16": [1.0, 2.0], "slow": [4.0, 8.0]}
    rows = {r["form"]: r for r in b.summarise(times)}
    assert rows["float32"]["speedup"] == pytest.approx(1.0)
    assert rows["bfloat16"]["speedup"] == pytest.approx(2.0)  # 2x in both rounds
    assert rows["bfloat16"]["lo"] == pytest.approx(2.0) and rows["slow"]["hi"] == pytest.approx(0.5)
    assert rows["slow"]["median_s"] == pytest.approx(6.0)


def test_bf16_step_bench_runs_its_forms(bench_script, tmp_path, capsys):
    # a real run on the tiny model: each form's step is compiled with its own choices (the
    # script checks its lowering and exits otherwise) and timed; float32 is always the base.
    # Three of the four forms (the fourth only combines the two choices the others make)
    b = bench_script("bf16_step")
    out = tmp_path / "bf16.json"
    forms = ["bf16, bf16 activations, 2-D weight gradients", "bfloat16"]
    argv = ["--config", "configs/tiny.py", "--size", "32", "--ratios", "0.5", "--rounds", "2",
            "--steps", "1", "--batch-size", "4", "--out", str(out), "--forms", *forms]  # fmt: skip
    assert b.main(argv) == 0
    text = capsys.readouterr().out
    assert "float32: 0 chunked weight-gradient dots, 0 bf16 elementwise ops" in text
    rows = json.loads(out.read_text())["rows"]
    assert [r["form"] for r in rows] == ["float32", *forms]
    assert all(len(r["windows_s"]) == 2 and r["median_s"] > 0 for r in rows)
    assert "| 0.5 | bfloat16 |" in text
    with pytest.raises(SystemExit):
        b.main(["--forms", "bf17"])
    assert "--forms: 'bf17' is not one of: float32, " in capsys.readouterr().err


def test_precision_bench_summary_of_known_runs(bench_script):
    prec = bench_script("precision")
    run = lambda rec, zs, lp, ad: {"rec_final": rec, "zero_shot": zs, "probe": lp, "adequate": ad}  # noqa: E731
    results = {
        "float32": {0: run(0.80, 0.20, 0.30, 0.80), 1: run(0.90, 0.30, 0.40, 0.90)},
        "bfloat16": {0: run(0.90, 0.25, 0.30, 0.80), 1: run(0.80, 0.25, 0.40, 0.80)},
    }
    text = prec.summarize(results)
    assert "| bfloat16 | 1 | 0.8000 | 25.0% | 40.0% | 80.0% |" in text
    # means: rec 0.85 against 0.85, zero-shot 25 against 25, probe 35 against 35, adequate 80 / 85
    assert "rec loss bf16/f32 = 1.0000 (+0.00%), zero-shot +0.0 points, probe +0.0 points, " \
        "adequate test -5.0 points." in text


# --- bad input: one line, exit 2, nothing written (bench/*.py, tacmae_jax.benchmark.script) ---


def _one_error_line(err: str, prog: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(
    "name, argv, says",
    [
        ("data_signal", ["--data", "{missing}"], "--data {missing}: no such data-set folder"),
        ("eval_masks", ["--data", "{missing}"], "--data {missing}: no such data-set folder"),
        ("eval_threads", ["--run", "{missing}"], "--run {missing}: no such folder"),
        ("latency", ["--model", "{missing}", "--frames", "2"], "--model {missing}: no such folder"),
    ],
)
def test_a_missing_folder_is_one_line_and_exit_2_in_a_fresh_process(
    name, argv, says, tmp_path
):
    # the trial's commands, as a user runs them: before, each ended in a traceback, exit 1
    import subprocess
    import sys
    from pathlib import Path

    missing = str(tmp_path / "nonexist")
    script = Path(__file__).resolve().parents[1] / "bench" / f"{name}.py"
    proc = subprocess.run(
        [sys.executable, str(script), *(a.format(missing=missing) for a in argv)],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert says.format(missing=missing) in _one_error_line(proc.stderr, name)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no bench/results/ made


def test_a_folder_of_another_kind_is_named_for_what_it_is(bench_script, tmp_path, capsys):
    exp = tmp_path / "exp"  # an experiment's layout: runs/, its data set in data/
    (exp / "runs").mkdir(parents=True)
    (exp / "data").mkdir()
    (exp / "data" / "dataset.json").write_text("{}")
    assert bench_script("data_signal").main(["--data", str(exp)]) == 2
    line = _one_error_line(capsys.readouterr().err, "data_signal")
    assert f"it is a tacmae experiment, not a data set (its data set: {exp / 'data'})" in line
    assert bench_script("eval_masks").main(["--data", str(exp)]) == 2
    assert "it is a tacmae experiment" in _one_error_line(capsys.readouterr().err, "eval_masks")
    data = exp / "data"
    assert bench_script("latency").main(["--model", str(data), "--out", str(tmp_path / "l.json")])
    assert "it is a tacmae data set, not a classifier" in _one_error_line(
        capsys.readouterr().err, "latency"
    )
    assert bench_script("eval_threads").main(["--run", str(data)]) == 2
    line = _one_error_line(capsys.readouterr().err, "eval_threads")
    assert "not a `tacmae experiment` folder (no runs/); it is a tacmae data set" in line
    assert not (tmp_path / "l.json").exists()


@pytest.mark.parametrize(
    "name, extra",
    [
        ("in_flight", []),
        ("microbatches", []),
        ("switches", ["--only", "model.ops"]),
        ("bf16_step", []),
        ("dots", []),
        ("rec_floor", []),
    ],
)
def test_a_config_that_does_not_load_is_refused_before_any_row(
    bench_script, name, extra, tmp_path, capsys
):
    # in_flight, microbatches and switches measure in child processes: the first child's
    # traceback was the error before
    argv = ["--config", str(tmp_path / "nonexist.py"), *extra]
    assert bench_script(name).main(argv) == 2
    line = _one_error_line(capsys.readouterr().err, name)
    assert line.endswith(f"--config: config file {tmp_path / 'nonexist.py'} does not exist")


def test_an_output_file_that_cannot_be_written_is_refused_first(bench_script, tmp_path, capsys):
    from tacmae_jax.benchmark import script

    (tmp_path / "afile").write_text("x")
    assert script.check_output_file(tmp_path / "new" / "deeper" / "r.json", "--out")  # made later
    with pytest.raises(TacMAEError, match="--out .*: is a folder, not a file"):
        script.check_output_file(tmp_path, "--out")
    with pytest.raises(TacMAEError, match="afile is a file, not a folder"):
        script.check_output_file(tmp_path / "afile" / "r.json", "--out")
    argv = ["--only", "model.ops", "--write", str(tmp_path / "afile" / "R.md")]
    assert bench_script("switches").main(argv) == 2
    assert "--write" in _one_error_line(capsys.readouterr().err, "switches")


# --- RESULTS.md is written only when asked, and only with config B's numbers ---------------


def test_results_md_is_left_alone_unless_named():
    import argparse

    p = argparse.ArgumentParser()
    benchmark.add_arguments(p)
    args = p.parse_args([])
    assert args.results_md is None and args.out is None and args.config == "bench"
    assert "default: no such file is touched" in p.format_help()


def test_config_b_is_told_from_other_configs(configs_dir):
    from tacmae_jax import config as config_lib
    from tacmae_jax.benchmark import runner

    b = config_lib.load_config("bench")
    assert runner.is_config_b(b)
    assert runner.is_config_b(config_lib.load_config(configs_dir / "bench.py"))
    assert runner.is_config_b(b, b.train.batch_size) and not runner.is_config_b(b, 8)
    assert not runner.is_config_b(config_lib.load_config("bench", ["train.steps=3"]))
    assert not runner.is_config_b(config_lib.load_config("tiny"))
    assert runner.config_label("bench", [], b) == "config B (`configs/bench.py`)"
    tiny = config_lib.load_config("tiny")
    assert runner.config_label("tiny", ["a.b=1"], tiny, 4) == (
        "config `tiny` --set a.b=1 --batch-size 4 (not config B)"
    )


def test_a_smoke_run_may_not_write_results_md(bench_script, configs_dir, tmp_path, capsys):
    # the trial's `throughput.py --config tiny` put 32 px numbers under "Config B": now it is
    # refused before any row, the file and --out untouched
    results_md = tmp_path / "RESULTS.md"
    results_md.write_text("# Results\n\n## Config B\n")
    argv = ["--config", str(configs_dir / "tiny.py"), "--out", str(tmp_path / "out")]
    argv += ["--results-md", str(results_md), "--in-process", *TINY]
    assert bench_script("throughput").main(argv) == 2
    line = _one_error_line(capsys.readouterr().err, "throughput")
    assert "(not config B)" in line and "leave --results-md out" in line
    assert results_md.read_text() == "# Results\n\n## Config B\n"
    assert not (tmp_path / "out").exists()


def test_bench_results_and_data_script_are_the_checkouts_from_any_folder(
    tmp_path, monkeypatch, capsys
):
    import argparse
    from pathlib import Path

    from tacmae_jax.benchmark import runner

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(tmp_path)
    assert runner.default_out() == root / "bench" / "results"
    p = argparse.ArgumentParser()
    benchmark.add_arguments(p)
    assert runner.data_script(p.parse_args([])) == root / "bench" / "data_throughput.py"
    assert runner.data_script(p.parse_args(["--no-data"])) is None
    with pytest.raises(TacMAEError, match="--data-script nope.py: no such"):
        runner.data_script(p.parse_args(["--data-script", "nope.py"]))
    monkeypatch.setattr(runner, "BENCH_DIR", tmp_path / "bench")  # installed without bench/
    assert runner.data_script(p.parse_args([])) is None
    assert "benchmark: note: no data-side numbers" in capsys.readouterr().err
    assert runner.default_out() == Path("bench/results")


def test_throughput_help_lists_the_torch_mode(bench_script, capsys):
    tp = bench_script("throughput")
    text = tp.build_parser().format_help()
    assert "--against-torch" in text and "--repeats" in text and "--results-md PATH" in text
    with pytest.raises(SystemExit) as e:
        tp.main(["--repeats", "3"])
    assert e.value.code == 2
    assert "--repeats: only with --against-torch" in capsys.readouterr().err


def test_dots_help_says_what_top_changes(bench_script, capsys):
    with pytest.raises(SystemExit):
        bench_script("dots").main(["--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "in the --results-md table" in help_text and "without --results-md" in help_text


# --- switches.py --write: its own block only ----------------------------------------------

SWITCHES_MD = """# Benchmark results

## Switches: fast path against stock twin

<!-- switches -->
Machine: AMD EPYC (avx2); config B, float32, mask 0.7, batch 32; ...
Command: `python bench/switches.py --repeats 2 --steps 3`

| switch | setting | init (s) | compile (s) | steady train img/s | runs |
|---|---|---|---|---|---|
| model.ops | fused (default) | 1.67 | 7.32 | 80.2 / 89.6 | 2 |

Reading (2026-12-16): hand-written.
<!-- switches -->

## Every dot of the step, alone
"""


def test_switches_write_replaces_only_its_own_block(bench_script, tmp_path):
    sw = bench_script("switches")
    path = tmp_path / "RESULTS.md"
    path.write_text(SWITCHES_MD)
    a = sw.block_key("CPU A [avx2]", "config B", 0.7, None)
    b = sw.block_key("CPU B [avx2+avx512f]", "config B", 0.7, None)
    sw.write_block(path, a, "rows of A, first\n")
    sw.write_block(path, b, "rows of B\n")
    sw.write_block(path, a, "rows of A, second\n")
    text = path.read_text()
    assert text.startswith(SWITCHES_MD.split("\n\n## Every dot")[0])  # the old block, as it was
    assert "Reading (2026-12-16): hand-written." in text
    assert text.endswith("## Every dot of the step, alone\n")
    assert "rows of A, first" not in text and text.count("rows of A, second") == 1
    assert text.index("Reading") < text.index("rows of A, second") < text.index("## Every dot")
    assert "rows of B" in text and text.count("<!-- switches:begin") == 2
    only = sw.block_key("CPU A [avx2]", "config B", 0.7, "model.ops")
    sw.write_block(path, only, "one switch\n")  # its own block: the full run's rows stay
    assert "rows of A, second" in path.read_text() and "one switch" in path.read_text()


def test_switches_header_and_command_are_what_ran(bench_script, configs_dir, tmp_path, monkeypatch):
    sw = bench_script("switches")
    calls = []

    def fake_row(switch, value, steps, config, ratio):
        calls.append((switch, value, steps, config, ratio))
        return {"switch": switch, "value": value, "init_s": 1.0, "compile_s": 2.0,
                "steady_images_per_s": 3.0}  # fmt: skip

    monkeypatch.setattr(sw, "_subprocess_row", fake_row)
    path = tmp_path / "RESULTS.md"
    path.write_text(SWITCHES_MD)
    tiny = str(configs_dir / "tiny.py")
    argv = ["--config", tiny, "--only", "model.param_init", "--repeats", "1", "--steps", "2"]
    argv += ["--ratio", "0.5", "--write", str(path)]
    assert sw.main(argv) == 0
    assert [c[:2] for c in calls] == [("model.param_init", "fast"), ("model.param_init", "flax")]
    text = path.read_text()
    assert SWITCHES_MD.split("\n\n## Every dot")[0] in text  # committed rows and reading kept
    block = text.split("<!-- switches:begin", 1)[1]
    assert f"config `{tiny}`, float32, 32x32 px, mask 0.5, batch 16;" in block
    assert "config B" not in block and "batch 32" not in block
    assert f"Command: `python bench/switches.py --config {tiny} --only model.param_init" in block
    assert "model.param_init only -->" in block
