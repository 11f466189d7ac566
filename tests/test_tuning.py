"""Per-job learning-rate selection on the validation split (experiments.tuning)."""

import json

import numpy as np
import pytest

from tacmae_jax import cli, config
from tacmae_jax.experiments import tuning


def test_scaled_multiplies_the_rate_of_its_own_kind(tiny_cfg):
    vit = tuning.scaled(tiny_cfg, "variant", 2.5)
    assert vit.opt.base_lr == pytest.approx(2.5 * tiny_cfg.opt.base_lr)
    assert vit.baseline.lr == tiny_cfg.baseline.lr
    cnn = tuning.scaled(tiny_cfg, "baseline", 0.5)
    assert cnn.baseline.lr == pytest.approx(0.5 * tiny_cfg.baseline.lr)
    assert cnn.opt.base_lr == tiny_cfg.opt.base_lr
    per_step = tiny_cfg.opt.base_lr * tiny_cfg.train.batch_size / 256
    assert tuning.learning_rate(tiny_cfg, "sweep") == pytest.approx(per_step)
    with pytest.raises(config.TacMAEError, match="tune_lr"):
        config.replace(tiny_cfg, experiment={"tune_lr": (1.0, -2.0)})


@pytest.mark.slow  # tune_steps > 0; the default (0) is the next test's, which CI runs
def test_experiment_tunes_each_job_on_validation_then_trains_with_the_best(
    tmp_path, configs_dir, tiny_data_dir
):
    work = tmp_path / "exp"
    argv = ["experiment", "--config", str(configs_dir / "tiny.py"), "--workdir", str(work),
            "--data", str(tiny_data_dir), "--quiet", "--only", "mae", "--only", "yuan",
            "--set", "experiment.seeds=1", "--set", "train.steps=10",
            "--set", "experiment.tune_lr=[0.3,3.0]", "--set", "experiment.tune_steps=6"]
    assert cli.main(argv) == 0
    cfg = config.load_config(configs_dir / "tiny.py")
    for job, kind, base in (("mae", "variant", cfg.opt.base_lr * 16 / 256),
                            ("yuan", "baseline", cfg.baseline.lr)):
        r = json.loads((work / "runs" / job / "result.json").read_text())
        t = r["tuning"]
        assert t["scales"] == [0.3, 3.0] and t["split"] == "adequate/val" and t["steps"] == 6
        assert all(0.0 <= v <= 1.0 for v in t["val"]) and len(t["val"]) == 2
        best = t["scales"][max(range(2), key=lambda i: (t["val"][i], -i))]
        assert t["chosen"] == best
        assert r["lr"] == pytest.approx(t["lr"]) and t["lr"] == pytest.approx(best * base)
        seed_cfg = json.loads((work / "runs" / job / "seed0" / "config.json").read_text())
        got = seed_cfg["baseline"]["lr"] if kind == "baseline" else seed_cfg["opt"]["base_lr"]
        assert got * (16 / 256 if kind == "variant" else 1) == pytest.approx(t["lr"])
        assert not (work / "runs" / job / tuning.TUNE_DIR).exists()  # cleaned with the job
    report = (work / "report.md").read_text()
    assert "## Learning rates" in report and "| yuan | adequate/val |" in report


def test_first_seed_is_the_chosen_tuning_run_when_tuning_has_the_seeds_budget(
    tmp_path, configs_dir, tiny_data_dir
):
    """tune_steps 0: the chosen rate's tuning run is the first seed's own run, kept; the job
    trains only the other seeds. The kept run equals a fresh run at the chosen rate."""
    base = ["--config", str(configs_dir / "tiny.py"), "--data", str(tiny_data_dir), "--quiet",
            "--only", "mae", "--only", "yuan", "--set", "train.steps=8",
            "--set", "experiment.vmap_seeds=false"]
    work = tmp_path / "tuned"
    argv = ["experiment", *base, "--workdir", str(work), "--set", "experiment.seeds=2",
            "--set", "experiment.tune_lr=[0.3,3.0]"]
    assert cli.main(argv) == 0
    fresh = {}
    for job in ("mae", "yuan"):
        r = json.loads((work / "runs" / job / "result.json").read_text())
        assert [s["seed"] for s in r["seeds"]] == [0, 1]
        assert r["tuning"]["run"] == str(work / "runs" / job / "seed0")
        assert not (work / "runs" / job / tuning.TUNE_DIR).exists()
        fresh[job] = r
    # the same first seed trained on its own at the chosen rates, without tuning
    cfg = config.load_config(configs_dir / "tiny.py")
    chosen = {j: fresh[j]["tuning"]["chosen"] for j in fresh}
    again = tmp_path / "fresh"
    argv = ["experiment", *base, "--workdir", str(again), "--set", "experiment.seeds=1",
            "--set", "experiment.tune_lr=[]",
            "--set", f"opt.base_lr={cfg.opt.base_lr * chosen['mae']!r}",
            "--set", f"baseline.lr={cfg.baseline.lr * chosen['yuan']!r}"]
    assert cli.main(argv) == 0
    for job in ("mae", "yuan"):
        kept = (work / "runs" / job / "seed0" / "metrics.jsonl").read_text()
        assert kept == (again / "runs" / job / "seed0" / "metrics.jsonl").read_text()
        r = json.loads((again / "runs" / job / "result.json").read_text())
        assert r["seeds"][0]["zero_shot"] == fresh[job]["seeds"][0]["zero_shot"]


def test_chance_and_the_next_multiplier_below_the_grid():
    labels = np.repeat(np.arange(20), 48)  # 960 frames, 5% each
    edge = 0.05 + 2 * np.sqrt(0.05 * 0.95 / 960)  # 0.06407
    assert tuning.at_chance(0.05, labels) and tuning.at_chance(edge - 1e-4, labels)
    assert not tuning.at_chance(edge + 1e-4, labels)
    skewed = np.array([0] * 90 + [1] * 10)  # a constant guess scores 90%
    assert tuning.at_chance(0.9, skewed) and not tuning.at_chance(0.97, skewed)
    assert tuning.next_scale([1.0, 2.5]) == 0.4 and tuning.next_scale([1.0, 2.5, 0.4]) == 0.16
    assert tuning.next_scale([6.25, 0.5, 1.0, 2.5]) == 0.25 and tuning.next_scale([3.0]) == 1.2


def test_chance_over_presses_counts_a_press_once():
    labels = np.repeat(np.arange(20), 48)  # 960 frames, 5% each
    # one frame a press: the binomial band, to float precision
    single = np.arange(960)
    for acc in (0.05, 0.0640, 0.0642, 0.2):
        assert tuning.at_chance(acc, labels, single) == tuning.at_chance(acc, labels)
    # presses of 4 frames of one class: a collapsed model gets 4 at once, so the band doubles
    # (sqrt(4)): 0.05 + 2 x 2 x sqrt(0.05 x 0.95 / 960) = 0.07814
    four = np.arange(960) // 4
    edge = 0.05 + 4 * np.sqrt(0.05 * 0.95 / 960)
    assert tuning.at_chance(edge - 1e-4, labels, four)
    assert not tuning.at_chance(edge + 1e-4, labels, four)
    assert tuning.at_chance(0.07, labels, four) and not tuning.at_chance(0.07, labels)
    # the same by brute force over presses, with presses of unequal size
    rng = np.random.default_rng(0)
    sizes = rng.integers(1, 7, 300)
    press = np.repeat(np.arange(300), sizes)
    lab = np.repeat(rng.integers(0, 10, 300), sizes)
    n, top = len(lab), np.bincount(lab).argmax()
    p = np.mean(lab == top)
    var = sum((np.sum(lab[press == g] == top) - p * np.sum(press == g)) ** 2 for g in range(300))
    edge = p + 2 * np.sqrt(var) / n
    assert tuning.at_chance(edge - 1e-6, lab, press)
    assert not tuning.at_chance(edge + 1e-6, lab, press)
    with pytest.raises(ValueError, match="press ids"):
        tuning.at_chance(0.1, labels, four[:-1])


def test_a_grid_that_leaves_the_job_at_chance_goes_on_below_it(
    tmp_path, configs_dir, tiny_data_dir, monkeypatch
):
    """Both multipliers score at chance (a collapsed model), so x0.03 is tried next; it
    learns, is chosen, and its run is the first seed's; the second seed trains at it."""
    calls = []
    real = tuning.score_tacmae

    def score(*args):
        calls.append(real(*args))
        return 0.0 if len(calls) <= 2 else 0.9  # the grid's two runs collapse; x0.03 learns

    monkeypatch.setattr(tuning, "score_tacmae", score)
    # The tiny validation split holds 3 presses, too few to show any score above chance over
    # presses (test_chance_over_presses_counts_a_press_once): here each frame is its own press,
    # and the test checks that the search passes the split's press ids to at_chance.
    def frames_as_presses(ds, name):
        role, split = name.split("/")
        return np.arange(len(ds.select(role=role, split=split)))

    monkeypatch.setattr(tuning.protocol, "split_presses", frames_as_presses)
    seen = []
    real_chance = tuning.at_chance

    def chance(accuracy, labels, presses=None):
        seen.append(None if presses is None else len(presses))
        return real_chance(accuracy, labels, presses)

    monkeypatch.setattr(tuning, "at_chance", chance)
    work = tmp_path / "exp"
    argv = ["experiment", "--config", str(configs_dir / "tiny.py"), "--workdir", str(work),
            "--data", str(tiny_data_dir), "--quiet", "--only", "vit",
            "--set", "experiment.seeds=2", "--set", "train.steps=8",
            "--set", "experiment.tune_lr=[0.3,3.0]", "--set", "experiment.tune_extend=2"]
    assert cli.main(argv) == 0
    assert len(calls) == 3
    assert seen and all(k is not None and k > 0 for k in seen), seen
    r = json.loads((work / "runs" / "vit" / "result.json").read_text())
    t = r["tuning"]
    assert t["scales"] == [0.3, 3.0, 0.03] and t["val"] == [0.0, 0.0, 0.9]
    assert t["chosen"] == 0.03 and t["extended"] == 1
    assert t["run"] == str(work / "runs" / "vit" / "seed0")
    cfg = config.load_config(configs_dir / "tiny.py")
    for seed in (0, 1):
        seed_cfg = json.loads((work / "runs" / "vit" / f"seed{seed}" / "config.json").read_text())
        assert seed_cfg["opt"]["base_lr"] == pytest.approx(0.03 * cfg.opt.base_lr)
    report = (work / "report.md").read_text()
    assert "| job | split | x0.03 | x0.3 | x3 | chosen | lr |" in report
    assert "| vit | adequate/val | 90.0 | 0.0 | 0.0 | x0.03 |" in report
    with pytest.raises(config.TacMAEError, match="tune_extend"):
        config.replace(cfg, experiment={"tune_extend": -1})


def test_a_damaged_tuning_record_is_moved_aside_and_its_rate_trained_again(
    tmp_path, configs_dir, tiny_data_dir, monkeypatch, capsys
):
    """A run stopped after its learning-rate search, whose record of one rate is then
    damaged (a disk fault, an edit): the same command trains that rate again, with one line,
    instead of a JSONDecodeError traceback."""
    from tacmae_jax.errors import Preempted
    from tacmae_jax.experiments import groups

    real, calls = groups.train_baseline_group, []

    def stop_after_tuning(*args, **kw):
        calls.append(None)
        if len(calls) == 2:  # the seeds' group, after the search's
            raise Preempted("stopped")
        return real(*args, **kw)

    monkeypatch.setattr(groups, "train_baseline_group", stop_after_tuning)
    work = tmp_path / "exp"
    argv = ["experiment", "--config", str(configs_dir / "tiny.py"), "--workdir", str(work),
            "--data", str(tiny_data_dir), "--quiet", "--only", "yuan",
            "--set", "experiment.seeds=2", "--set", "train.steps=8",
            "--set", "experiment.tune_lr=[0.3,3.0]"]
    assert cli.main(argv) == 75
    record = work / "runs" / "yuan" / tuning.TUNE_DIR / "x0.3.json"
    val = json.loads(record.read_text())["val"]
    record.write_bytes(bytes(len(record.read_bytes())))  # zeroed, as a power loss leaves it
    monkeypatch.setattr(groups, "train_baseline_group", real)
    capsys.readouterr()
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    assert "x0.3.json is unreadable" in err and "training x0.3 again" in err, err
    t = json.loads((work / "runs" / "yuan" / "result.json").read_text())["tuning"]
    assert t["scales"] == [0.3, 3.0] and t["val"][0] == val
