"""End to end through the CLI on simulated data: pretrain + probe, and the tiny experiment."""

import json
import shutil

import numpy as np
import pytest

from tacmae_jax import cli


@pytest.fixture(scope="module")
def tiny_data(tiny_data_dir):
    return tiny_data_dir  # conftest: the tiny config's data set, synthesized once per session


def test_pretrain_standalone_then_probe(tiny_run, easy_data_dir, capsys):
    """No --data: the tiny config simulates its own data set into the workdir (conftest). Its
    accuracies on the 4 fabrics are not certain after 30 steps; the probe's on data whose
    classes differ by colour is (conftest `easy_data_dir`)."""
    run, argv = tiny_run
    assert (run / "data" / "manifest.csv").is_file()
    assert (run / "export" / "model.json").is_file() and (run / "loss.png").is_file()
    rows = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 30 and rows[-1]["loss"] < rows[0]["loss"]
    from tacmae_jax.train import tblog  # the same scalars as TensorBoard events

    events = {(t, s): v for t, s, v in tblog.read_scalars(run / "tensorboard")}
    assert [events[("train/loss", r["step"])] for r in rows] == pytest.approx(
        [r["loss"] for r in rows], rel=1e-6
    )
    # running again in the finished workdir resumes at the end and changes nothing
    before = (run / "export" / "model.json").read_text()
    assert cli.main(argv) == 0
    assert (run / "export" / "model.json").read_text() == before
    capsys.readouterr()
    assert cli.main(["probe", "--workdir", str(run)]) == 0
    out = capsys.readouterr().out
    assert "linear probe on partial contact" in out
    res = json.loads((run / "probe.json").read_text())
    m = res["modes"]["all"]  # the headline numbers are the per-frame results of the `all` mode
    assert res["zero_shot"] == pytest.approx(np.mean(m["zero_shot_correct"]))
    assert res["probe"] == pytest.approx(np.mean(m["probe_correct"]))
    # each number with its interval over the test presses (printed for the headline mode)
    ci = res["intervals"]["all"]["zero_shot"]
    assert ci["lo"] <= 100 * res["zero_shot"] <= ci["hi"] and set(res["intervals"]) == set(
        res["modes"]
    )
    assert f"{100 * res['zero_shot']:.1f}% [{ci['lo']:.1f}, {ci['hi']:.1f}]" in out
    # the same encoder, probed where learning is certain: well above chance (0.25)
    capsys.readouterr()
    assert cli.main(["probe", "--workdir", str(run), "--data", str(easy_data_dir)]) == 0
    easy = json.loads((run / "probe.json").read_text())
    assert easy["data_dir"] == str(easy_data_dir)
    assert easy["probe"] >= 0.75, easy
    # ... whose classes are not the head's: its zero-shot is not the head's, which would
    # score class i of the one as class i of the other (a user trial read 0% on its own
    # classes in another order, as if the model had learnt nothing)
    assert easy["zero_shot_by"] == "linear on adequate features"
    assert "zero-shot is by a linear classifier" in capsys.readouterr().err


def test_probe_without_finished_run_is_exit_2(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert cli.main(["probe", "--workdir", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "holds no exported model" in err and len(err.strip().splitlines()) == 1
    assert cli.main(["probe", "--workdir", str(tmp_path / "missing")]) == 2
    assert "missing: no such run or export folder" in capsys.readouterr().err
    exp = tmp_path / "experiment"  # a finished experiment's models are its runs
    (exp / "runs" / "tacmae" / "seed0" / "export").mkdir(parents=True)
    (exp / "runs" / "tacmae" / "seed0" / "export" / "model.json").write_text("{}")
    (exp / "timing.json").write_text("{}")
    assert cli.main(["probe", "--workdir", str(exp)]) == 2
    err = capsys.readouterr().err
    assert "an experiment folder, whose models are its runs" in err and "seed0" in err, err


def test_experiment_rejects_unknown_variant(tmp_path, configs_dir, capsys):
    code = cli.main(
        [
            "experiment",
            "--config",
            str(configs_dir / "tiny.py"),
            "--workdir",
            str(tmp_path / "x"),
            "--set",
            'experiment.variants=["tacmae","bert"]',
        ]
    )
    assert code == 2
    assert "unknown variant 'bert'" in capsys.readouterr().err


def test_tiny_experiment_end_to_end_and_resume(
    tmp_path, configs_dir, tiny_data, capsys, bench_script, monkeypatch
):
    work = tmp_path / "exp"
    argv = [
        "experiment",
        "--config",
        str(configs_dir / "tiny.py"),
        "--workdir",
        str(work),
        "--data",
        str(tiny_data),
        "--quiet",
        # the object-transfer study from the experiment's own encoders and one of its CNNs
        # (tests/test_transfer.py runs the standalone study with the other, yuan)
        "--set",
        "experiment.transfer=true",
        "--set",
        "transfer.seeds=1",
        "--set",
        "transfer.steps=12",
        "--set",
        'transfer.baselines=["cao"]',
    ]
    assert cli.main(argv) == 0
    res = json.loads((work / "results.json").read_text())
    assert set(res["transfer"]["average_success"]) == {"tacmae", "cao"}
    study = json.loads((work / "transfer" / "results.json").read_text())
    assert study["encoder_kind"] == "experiment"
    assert study["encoders"][0].endswith("runs/tacmae/seed0")
    main = {"tacmae", "mae", "vit", "yuan", "cao", "oracle"}
    assert set(res["rows"]) >= main | {"sweep_0.50", "sweep_0.70"}
    for name, row in res["rows"].items():  # the headline numbers are the `all` cells (eval.input)
        for k in ("zero_shot", "probe"):
            assert row[k][0] == pytest.approx(row["modes"]["all"][k]["mean"]), (name, k, row)
    for name in main:  # both input modes, each accuracy with its interval, in distribution too
        modes = res["rows"][name]["modes"]
        assert set(modes) == {"all", "contact"}, name
        for cell in (modes[m][k] for m in modes for k in ("zero_shot", "probe", "adequate")):
            assert cell["lo"] <= cell["mean"] <= cell["hi"], (name, cell)
        assert 0 < res["rows"][name]["train_share"] < 1
    assert 0 < res["rows"]["tacmae"]["modes"]["contact"]["visible_share"] < 1
    assert res["input"] == "all" and 0 < res["train_share"] < 1
    checks = res["checks_by_mode"]
    assert len(checks["all"]) == len(checks["contact"]) == len(res["checks"]) == 10
    for c in res["checks"]:
        assert c["verdict"] in ("holds", "reversed", "unresolved") and c["lo"] <= c["hi"]
    report = (work / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "Mask-ratio sweep" in report
    # the machine of the invocation, recorded when it ran: CPU kind, flags and compute dtype
    from tacmae_jax.hardware import cpu_info, machine_key

    machines = json.loads((work / "timing.json").read_text())["_machines"]
    assert len(machines) == 1 and machine_key(cpu_info()) in machines[0]
    assert machines[0].endswith("compute float32") and f"Machine: {machines[0]}." in report
    assert "ceiling: ViT trained on partial contact" in report and "training share" in report
    assert "| TacMAE | contact |" in report and "does not hold" not in report
    # every job with a head has its training curve, read back from each seed's metrics.jsonl
    assert "## Training curves" in report
    assert res["rows"]["mae"]["curves"] is None and res["rows"]["sweep_0.50"]["curves"] is None
    for name in main - {"mae"}:
        curves = res["rows"][name]["curves"]
        assert len(curves) == res["rows"][name]["n_seeds"], name
        assert all(c["steps"] > 0 and c["final_ce"] > 0 for c in curves), (name, curves)
        assert f"| {name} | " in report.split("## Training curves")[1], name
    # a results.json / result.json from before the input modes still summarises and renders
    from tacmae_jax import config, data
    from tacmae_jax.experiments import report as report_lib

    old = {}
    for name in ("tacmae", "vit", "cao"):
        r = json.loads((work / "runs" / name / "result.json").read_text())
        for seed in r["seeds"]:
            for key in [k for k in seed if k == "modes" or k.endswith("_correct")]:
                del seed[key]
        old[name] = r
    cfg = config.load_config(configs_dir / "tiny.py")
    ds = data.load_dataset(tiny_data)
    summary = report_lib.summarize(cfg, old, ds, tiny_data, {"tacmae": 1.0}, 10.0)
    assert "unresolved" in report_lib.markdown(summary)
    legacy = {k: v for k, v in res.items() if k not in ("checks_by_mode", "stats", "input")}
    legacy["checks"] = [{"claim": "x", "holds": False, "values": [1.0, 2.0]}]
    legacy["rows"] = {
        "tacmae": {
            k: res["rows"]["tacmae"][k]
            for k in ("kind", "label", "mask_ratio", "zero_shot", "probe", "n_seeds")
        }
    }
    assert "| TacMAE | all |" in report_lib.markdown(legacy)
    assert "## Object transfer" in report and "| metal_plate |" in report
    for fig in ("ratio", "reconstructions", "training", "confusion"):
        assert (work / f"{fig}.png").stat().st_size > 2000, fig
    # the probe restores each run's encoder from its orbax export
    assert (work / "runs" / "tacmae" / "seed0" / "export" / "encoder").is_dir()
    # bench/head_visible.py re-scores the exported heads by another path: on every patch and
    # on the detected contact it gives the experiment's own numbers
    bench = bench_script("head_visible")
    out = tmp_path / "head.json"
    argv_b = ["--run", str(work), "--data", str(tiny_data), "--draws", "2", "--out", str(out)]
    assert bench.main(argv_b + ["--ratios", "0.5"]) == 0
    head = json.loads(out.read_text())
    for job in ("tacmae", "vit"):
        got = head["jobs"][job]
        for mode in ("all", "contact"):
            want = res["rows"][job]["modes"][mode]
            assert got["adequate/test"]["accuracy"][mode]["mean"] == pytest.approx(
                want["adequate"]["mean"]
            ), (job, mode)
            assert got["partial/test"]["accuracy"][mode]["mean"] == pytest.approx(
                want["zero_shot"]["mean"]
            ), (job, mode)
        assert "random 0.5" in got["partial/test"]["minus_all"]
    assert "| tacmae (" in out.with_suffix(".md").read_text()
    assert bench.main(argv_b + ["--jobs", "nothing"]) == 2  # one line, no traceback
    # bench/eval_speed.py: the protocol's one pass on visible tokens against the two passes
    # under a keep mask it replaced: the same features and classes, both input modes
    speed = bench_script("eval_speed")
    out_s = tmp_path / "speed.json"
    argv_s = ["--run", str(work), "--data", str(tiny_data), "--repeats", "1", "--out", str(out_s)]
    assert speed.main(argv_s + ["--jobs", "tacmae", "mae"]) == 0
    timed = json.loads(out_s.read_text())["jobs"]
    for job in ("tacmae", "mae"):
        for mode in ("all", "contact"):
            row = timed[job]["modes"][mode]
            assert row["max_feature_diff"] < 1e-4 and row["speedup"] > 0, (job, mode)
            assert row["same_class_share"] == (1.0 if job == "tacmae" else None), (job, mode)
    assert 0 < timed["tacmae"]["modes"]["contact"]["visible_share"] < 1
    assert speed.main(argv_s + ["--jobs", "nothing"]) == 2
    # bench/eval_threads.py: a job's later runs evaluated side by side give the same numbers
    threads = bench_script("eval_threads")
    out_t = tmp_path / "threads.json"
    assert threads.main(["--run", str(work), "--jobs", "mae", "--repeats", "1",
                         "--out", str(out_t)]) == 0
    assert json.loads(out_t.read_text())["jobs"][0]["same"] is True
    assert threads.main(["--run", str(work), "--jobs", "nothing"]) == 2
    # the intervals draw whole test presses; --report-only writes the report again from the
    # finished jobs (the same statistics here: the same report), training nothing
    partial_test = ds.select(role="partial", split="test")
    assert res["stats"]["resampled"] == "presses"
    assert res["stats"]["test_presses"]["zero_shot"] == len(set(partial_test.event_ids))
    report_before, timing_before = report, (work / "timing.json").read_text()
    rewrite = [a for a in argv if a not in ("--data", str(tiny_data))] + ["--report-only"]
    capsys.readouterr()
    assert cli.main(rewrite) == 0
    assert (work / "report.md").read_text() == report_before
    assert (work / "timing.json").read_text() == timing_before  # no invocation added
    assert json.loads((work / "results.json").read_text())["rows"] == res["rows"]
    assert cli.main(rewrite + ["--data", str(tiny_data)]) == 2
    assert "--report-only takes neither" in capsys.readouterr().err
    nothing = rewrite.copy()
    nothing[nothing.index(str(work))] = str(tmp_path / "nothing")
    assert cli.main(nothing) == 2 and not (tmp_path / "nothing").exists()
    assert "is not an experiment folder" in capsys.readouterr().err
    # a damaged timing.json: one line, and the folder left as it is (it was moved aside,
    # with a second line after the note)
    (work / "timing.json").write_text(timing_before[: len(timing_before) // 2])
    assert cli.main(rewrite) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "timing.json is unreadable" in err, err
    assert "report cannot be written again" in err and not list(work.glob("timing.json.*"))
    (work / "timing.json").write_text(timing_before)
    # resume: a finished job is kept, a removed one is redone
    keep = (work / "runs" / "tacmae" / "result.json").read_text()
    (work / "runs" / "cao" / "result.json").unlink()
    assert cli.main(rewrite) == 0  # an unfinished job is left out, with one line saying so
    err = capsys.readouterr().err.strip()
    assert "leaves out the jobs that have not finished (cao)" in err, err
    assert "cao" not in json.loads((work / "results.json").read_text())["rows"]
    # an invocation stopped in its first job has named its machine before it (the job may
    # resume on another host); --report-only named none
    from tacmae_jax.errors import PREEMPTED_EXIT, Preempted
    from tacmae_jax.experiments import experiment as experiment_lib

    def stopped(*args, **kwargs):
        raise Preempted("stopped in the job")

    with monkeypatch.context() as m:
        m.setattr(experiment_lib, "run_job", stopped)
        assert cli.main(argv + ["--only", "cao"]) == PREEMPTED_EXIT
    assert len(json.loads((work / "timing.json").read_text())["_machines"]) == 2
    assert cli.main(argv + ["--only", "cao"]) == 0
    assert (work / "runs" / "tacmae" / "result.json").read_text() == keep
    # the report holds the folder's other finished jobs too, not only the one run now
    assert set(json.loads((work / "results.json").read_text())["rows"]) == set(res["rows"])
    capsys.readouterr()
    assert cli.main(argv + ["--only", "caoo"]) == 2  # a typo runs and reports nothing
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--only caoo: no such job or kind" in err, err
    assert set(json.loads((work / "results.json").read_text())["rows"]) == set(res["rows"])
    assert (work / "runs" / "cao" / "result.json").is_file()
    assert len(json.loads((work / "timing.json").read_text())["_machines"]) == 3
    # the finished jobs were trained on tiny_data: a data set with one frame fewer is refused
    other = tmp_path / "other"
    shutil.copytree(tiny_data, other)
    rows = (other / "manifest.csv").read_text().splitlines(keepends=True)
    (other / "manifest.csv").write_text("".join(rows[:-1]))
    capsys.readouterr()
    argv[argv.index(str(tiny_data))] = str(other)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "trained on another data set" in err and len(err.splitlines()) == 1, err
    assert (work / "runs" / "tacmae" / "result.json").read_text() == keep
