"""The report reads results written before the linear probe's metric was named `probe`."""

import json

import pytest

from tacmae_jax.evaluation.protocol import upgrade
from tacmae_jax.experiments import report


def _cell(mean):
    return {"mean": mean, "std": 1.0, "lo": mean - 2.0, "hi": mean + 2.0}


def _old_results() -> dict:
    """A small results.json as written when the probe was called `finetune`."""
    row = {
        "kind": "variant",
        "label": "tacmae",
        "mask_ratio": 0.7,
        "zero_shot": [40.0, 1.0],
        "finetune": [61.5, 2.0],
        "modes": {"all": {"zero_shot": _cell(40.0), "finetune": _cell(61.5),
                          "adequate": _cell(80.0)}},
        "n_seeds": 2,
        "train_seconds": 5.0,
        "wall_seconds": 10.0,
        "train_share": 0.5,
        "images_per_s": 100.0,
    }
    check = {"claim": "TacMAE above the supervised ViT after fine-tuning", "mode": "all",
             "metric": "finetune", "values": [61.5, 50.0], "diff": 11.5, "lo": 3.0, "hi": 20.0,
             "verdict": "holds"}
    return {
        "config": "old", "data": "d", "num_classes": 4,
        "counts": {"partial/test": 40}, "rows": {"tacmae": row}, "input": "all",
        "checks": [check], "checks_by_mode": {"all": [check]},
        "paper": {"table1": {"tacmae": (71.4, 1.5, 85.8, 1.7)}, "table2": {}, "ratio": {}},
        "seconds": 20.0, "job_seconds": {"tacmae": 10.0}, "train_share": 0.25,
        "machine": "x86_64", "figures": {},
        "settings": {"image_size": [32, 32], "patch_size": 8, "encoder": "2x32",
                     "decoder": "1x32", "steps": 30, "batch_size": 16, "seeds": 2,
                     "normalize": "diff"},
    }


def test_old_results_json_reads_as_probe(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps(_old_results()))
    res = report.load_results(path)
    row = res["rows"]["tacmae"]
    assert row["probe"] == [61.5, 2.0] and "finetune" not in row
    assert row["modes"]["all"]["probe"]["mean"] == 61.5
    assert res["checks"][0]["metric"] == "probe"
    text = report.markdown(json.loads(path.read_text()))  # the raw old dict renders too
    assert "| TacMAE | all | 40.0 [38.0, 42.0] | 61.5 [59.5, 63.5] |" in text
    assert "linear probe" in text and "holds" in text
    # a folder with one job (--only): the tables say which jobs are not in it, the orderings
    # that there are none (they were a bare header and an empty list)
    assert "Not in this folder's finished jobs: w/o classification head (MAE), w/o " in text
    assert "Not in this folder's finished jobs: Yuan et al., Cao et al., ceiling" in text
    assert "None here: each compares two jobs" not in text
    old = json.loads(path.read_text())
    old["checks"], old["checks_by_mode"] = [], {"all": []}
    assert "None here: each compares two jobs" in report.markdown(old)


def test_old_job_result_summarises_as_probe():
    """A job's result.json (per seed) from before the rename: keys and per-frame lists."""
    seed = {"zero_shot": 0.5, "finetune": 0.75, "finetune_val": 0.7, "finetune_best_epoch": 3,
            "adequate": 0.9, "zero_shot_correct": [1, 0, 1, 0], "finetune_correct": [1, 1, 1, 0],
            "adequate_correct": [1, 1, 1, 1]}
    old = {"kind": "variant", "label": "tacmae", "mask_ratio": 0.7, "seeds": [seed, seed]}
    new = upgrade(old)
    assert new["seeds"][0]["probe"] == 0.75 and new["seeds"][0]["probe_correct"] == [1, 1, 1, 0]
    assert new["seeds"][0]["probe_best_epoch"] == 3 and "finetune" not in new["seeds"][0]
    assert upgrade(new) == new and old["seeds"][0]["finetune"] == 0.75  # idempotent, a copy


def test_a_ceiling_below_a_transfer_is_said_to_bound_nothing():
    def row(kind, zero_shot):
        return {"kind": kind, "modes": {"all": {"zero_shot": _cell(zero_shot)}}}

    rows = {"vit": row("variant", 30.3), "tacmae": row("variant", 17.4),
            "cao": row("baseline", 39.2), report.ORACLE: row("oracle", 20.1)}
    note = report._ceiling_note(rows, "all")
    assert "the supervised ViT trained on adequate contact (20.1% against 30.3%" in note
    assert "bounds nothing" in note
    # a CNN above the ceiling says nothing about the ceiling's training: no note
    rows["vit"] = row("variant", 19.0)
    assert report._ceiling_note(rows, "all") == ""
    assert report._ceiling_note(rows, "contact") == ""  # a mode nobody evaluated
    del rows[report.ORACLE]
    assert report._ceiling_note(rows, "all") == ""


def _logs(ces, every=20):
    """A run's metrics.jsonl rows: step 1, then every `every` steps, with these ce values."""
    steps = [1] + [every * i for i in range(1, len(ces))]
    return [{"step": s, "ce": ce, "acc": 0.5, "loss": ce} for s, ce in zip(steps, ces)]


def test_left_chance_is_where_the_smoothed_cross_entropy_leaves_ln_c():
    # 20 classes: chance ln 20 = 3.00, the bar 0.9 x 3.00 = 2.70
    plateau = _logs([3.3, 3.0, 3.0, 2.95, 3.0, 2.5, 2.3, 2.1, 1.9])
    assert report.left_chance(plateau, 20) == 100  # logs at 80, 100, 120: 3.0, 2.5, 2.3
    # one low batch inside the plateau is not leaving it: 3 logs are averaged
    dip = _logs([3.3, 3.0, 2.3, 3.0, 3.0, 2.9, 2.9, 3.0])
    assert report.left_chance(dip, 20) is None
    assert report.left_chance(dip, 20, window=1) == 40
    assert report.left_chance(_logs([3.0, 1.0, 0.5, 0.2]), 20) == 20  # (3.0 + 1.0 + 0.5) / 3
    assert report.left_chance(_logs([0.0] * 6), 20) is None  # MAE logs ce 0: no head
    assert report.left_chance(_logs([2.0, 1.5, 1.0]), 2) is None  # 2 classes: bar 0.62


def test_training_curve_reads_the_end_of_the_run_and_the_report_shows_it():
    run = _logs([3.3, 3.0, 3.0, 2.95, 3.0, 2.5, 2.3, 2.1, 1.9])
    run[-1]["acc"], run[-2]["acc"], run[-3]["acc"] = 0.75, 0.5, 0.25
    curve = report.training_curve(run, 20)
    assert curve == {"left_chance": 100, "steps": 160, "final_ce": pytest.approx(2.1),
                     "final_acc": pytest.approx(0.5)}
    assert report.training_curve(_logs([0.0] * 4), 20) is None
    late = dict(curve, left_chance=None)  # a seed that never left: all its steps at chance
    rows = {"oracle": {"kind": "oracle", "curves": [curve, late],
                       "modes": {"all": {"zero_shot": _cell(20.0)}}},
            "mae": {"kind": "variant", "curves": None}}
    text = "\n".join(report._curves_section(rows, 20, 32, "all"))
    assert "0.9 x ln 20 = 2.70" in text and "| mae |" not in text
    # (100 / 160 + 160 / 160) / 2 = 81% of the steps at chance
    assert "| oracle | 100, never of 160 | 81% | 2.10 | 50.0% | 20.0 [18.0, 22.0] |" in text
    assert "Spent more than half of their steps at chance: oracle (81%)." in text
    assert report._curves_section({"mae": rows["mae"]}, 20, 32, "all") == []
    quick = {"vit": dict(rows["oracle"], kind="variant", curves=[curve])}  # 100 of 160: 62%
    assert "at chance: vit (62%)." in "\n".join(report._curves_section(quick, 20, 32, "all"))
    early = dict(curve, left_chance=40)  # 25% at chance: not named
    quick["vit"]["curves"] = [early]
    assert "Spent more" not in "\n".join(report._curves_section(quick, 20, 32, "all"))
