"""Legal-looking settings of `configs/tiny.py` that passed validation and then crashed,
trained nothing or reported something meaningless: each is now a one-line error naming the
option, or handled. Validation-level and unit tests only (fast)."""

from __future__ import annotations

import numpy as np
import pytest

from tacmae_jax.config import load_config
from tacmae_jax.errors import TacMAEError


def tiny(*overrides: str):
    return load_config("tiny", list(overrides))


@pytest.mark.parametrize(
    "overrides, option",
    [
        (("model.variant=mae", "model.mask_ratio=0.0"), "model.mask_ratio"),
        (("model.variant=mae", "model.lambda_rec=0"), "model.lambda_rec"),
        (("model.variant=vit", "model.lambda_ce=0"), "model.lambda_ce"),
        (("model.lambda_ce=0", "model.lambda_rec=0"), "model.lambda_ce"),
        (("model.lambda_ce=0", "model.mask_ratio=0.0"), "model.lambda_ce"),
    ],
)
def test_a_model_with_no_loss_left_is_refused(overrides, option):
    # before: mae at mask 0 trained 30 steps with loss 0, grad_norm 0 and exit 0
    with pytest.raises(TacMAEError, match=option) as e:
        tiny(*overrides)
    assert "\n" not in str(e.value) and "no loss" in str(e.value)


@pytest.mark.parametrize(
    "overrides",
    [
        ("model.mask_ratio=0.0",),  # tacmae: the head's ce is left (a ViT with a decoder)
        ("model.variant=vit", "model.lambda_rec=0"),  # no decoder: lambda_rec unused
        ("model.variant=mae", "model.mask_ratio=0.05"),  # hides one patch of 16
        ("model.variant=mae", "model.lambda_ce=0"),
    ],
)
def test_a_model_with_a_loss_left_is_accepted(overrides):
    tiny(*overrides)


@pytest.mark.parametrize("name", ["sweep_ratios", "recon_ratios"])
def test_an_experiment_ratio_that_keeps_no_patch_names_its_option(name):
    # before: "experiment: mask ratio 0.9 is outside [0, 1) or keeps no patch", naming
    # neither list, at patch 16 (4 patches) with the default recon_ratios
    with pytest.raises(TacMAEError, match=rf"^experiment\.{name}: mask ratio 0.9 keeps no patch"):
        tiny("model.patch_size=16", f"experiment.{name}=[0.5,0.9]")
    with pytest.raises(TacMAEError, match=rf"^experiment\.{name}: mask ratio 1.0 is outside"):
        tiny(f"experiment.{name}=[1.0]")


def test_an_experiment_ratio_counts_kept_patches_as_the_model_does():
    # 40x16 at patch 8: 10 patches, of which 0.9 keeps 1 (model.mask_ratio=0.9 is accepted);
    # before, int(10 * (1 - 0.9)) = 0 refused the same ratio in the sweep and the figure
    cfg = tiny(
        "data.image_size=[40,16]",
        "model.mask_ratio=0.9",
        "experiment.sweep_ratios=[0.9]",
        "experiment.recon_ratios=[0.9]",
    )
    assert cfg.experiment.sweep_ratios == (0.9,)


def test_no_recon_ratios_draws_no_reconstruction_figure(tmp_path):
    # before: experiment.recon_ratios=[] wrote reconstructions.png holding the frames column
    # alone (no masked input, no reconstruction), listed in report.md's figures
    from tacmae_jax.experiments.report import reconstruction_figure

    cfg = tiny("experiment.recon_ratios=[]")
    out = tmp_path / "reconstructions.png"
    assert reconstruction_figure(cfg, {}, None, out) is None
    assert not out.exists()


def _probe_result(presses: int) -> dict:
    ci = {"mean": 0.0, "lo": 0.0, "hi": 0.0, "presses": presses}
    return {
        "zero_shot": 0.0, "zero_shot_by": "head", "probe": 0.0, "probe_val": 0.6,
        "probe_best_epoch": 2, "adequate": 0.0, "input": "all",
        "intervals": {"all": {"zero_shot": ci, "probe": ci, "adequate": {**ci, "presses": 3}}},
    }  # fmt: skip


def test_probe_says_an_interval_from_one_test_press_is_none(monkeypatch, tmp_path, capsys):
    # data.synth.events_per_class=3 on tiny: one partial-contact test press. Before, probe
    # printed "0.0% [0.0, 0.0]", a bootstrap of that press alone, as if it were an interval
    from tacmae_jax import cli
    from tacmae_jax.evaluation import protocol

    monkeypatch.setattr(protocol, "probe_run", lambda *a, **k: _probe_result(1))
    assert cli.main(["probe", "--workdir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "zero-shot transfer to partial contact: 0.0% (one test press: no interval)" in out
    assert "[0.0, 0.0]" in out.splitlines()[2]  # adequate: three presses, an interval
    assert "each with all its frames: 1 partial-contact, 3 adequate-contact)" in out


def test_probe_intervals_record_how_many_presses_each_drew():
    from tacmae_jax.evaluation import protocol

    modes = {"all": {"zero_shot_correct": [1, 0, 1], "probe_correct": [1, 0, 1],
                     "adequate_correct": [1, 1]}}  # fmt: skip
    presses = {"zero_shot": np.array(["a", "a", "a"]), "probe": np.array(["a", "a", "a"]),
               "adequate": np.array(["b", "c"])}  # fmt: skip
    got = protocol.probe_intervals(modes, presses)["all"]
    assert {m: v["presses"] for m, v in got.items()} == {"zero_shot": 1, "probe": 1, "adequate": 2}


def test_cnn_blocks_that_pool_the_image_away_are_refused():
    # before: 7 blocks on 32x32 pooled the map to 0x0 and the experiment's yuan job stopped
    # with "training stopped: replica 0 has loss nan at step 1"
    with pytest.raises(TacMAEError, match=r"^baseline\.widths: 6 blocks.*at most 5 blocks"):
        tiny("baseline.widths=[4,4,4,4,4,4]")
    tiny("baseline.widths=[4,4,4,4,4]")  # 32 -> 1: one pixel left, as trained
    tiny("baseline.widths=[4,4,4,4,4,4]", "experiment.baselines=[]", "transfer.baselines=[]")


@pytest.mark.parametrize(
    "text", ["[flip,crop]", "flip,crop", "[flip, crop]", '["flip",crop]', "(flip,crop)"]
)
def test_a_list_of_unquoted_names_parses_as_the_names(text):
    # before: --set data.augment=[flip,crop] (what a shell passes for ["flip","crop"]
    # unquoted) was the one name '[flip,crop]': "'[flip,crop]' is not one of flip, crop"
    assert tiny(f"data.augment={text}").data.augment == ("flip", "crop")


def test_lists_that_were_literals_parse_as_before():
    cfg = tiny(
        "experiment.variants=[tacmae,vit]",
        'experiment.baselines=["yuan"]',
        "experiment.sweep_ratios=[0.5,0.7]",
        "experiment.recon_ratios=[]",
        "data.image_size=[32,32]",
        "transfer.objects=baseball,spatula",
        "data.augment=flip",
    )
    assert cfg.experiment.variants == ("tacmae", "vit") and cfg.experiment.baselines == ("yuan",)
    assert cfg.experiment.sweep_ratios == (0.5, 0.7) and cfg.experiment.recon_ratios == ()
    assert cfg.transfer.objects == ("baseball", "spatula") and cfg.data.augment == ("flip",)
    with pytest.raises(TacMAEError, match="experiment.variants: unknown variant 'bogus'"):
        tiny("experiment.variants=[tacmae,bogus]")


def test_a_sweep_point_at_mask_0_reports_no_reconstruction_loss_not_nan():
    # before: experiment.sweep_ratios=[0.0, ...] put "| sweep_0.00 | 0.00 | nan | nan | nan |"
    # in report.md (mask 0 hides no patch to score) and warned "Mean of empty slice"
    import json
    import warnings

    from tacmae_jax.experiments import report

    nan = float("nan")
    rec0 = {"rec": nan, "rec_touched": nan, "rec_untouched": nan, "untouched_share": 0.0,
            "train_untouched_share": 0.17, "frames": 5, "mask_ratio": 0.0}  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = report._reconstruction({"seeds": [{"reconstruction": rec0}] * 2})
    assert np.isnan(got["rec"]) and got["train_untouched_share"] == pytest.approx(0.17)
    half = {**rec0, "rec": 1.0, "rec_touched": 1.0}  # one seed scored, the other not
    assert report._reconstruction({"seeds": [{"reconstruction": rec0}, {"reconstruction": half}]})[
        "rec"
    ] == pytest.approx(1.0)
    res = json.loads(json.dumps(_report_results()))
    res["rows"]["tacmae"]["reconstruction"] = got
    text = report.markdown(res)
    assert "| tacmae | 0.00 | - | - | - | 0% | 17% |" in text and "nan" not in text


def _report_results() -> dict:
    cell = {"mean": 40.0, "std": 1.0, "lo": 38.0, "hi": 42.0}
    row = {"kind": "sweep", "label": "tacmae@0.00", "mask_ratio": 0.0, "zero_shot": [40.0, 1.0],
           "probe": [40.0, 1.0], "modes": {"all": {"zero_shot": cell, "probe": cell,
                                                   "adequate": cell}},
           "n_seeds": 2, "train_seconds": 5.0, "wall_seconds": 10.0, "train_share": 0.5,
           "images_per_s": 100.0}  # fmt: skip
    return {
        "config": "t", "data": "d", "num_classes": 4, "counts": {"partial/test": 40},
        "rows": {"tacmae": row}, "input": "all", "checks": [], "checks_by_mode": {"all": []},
        "paper": {"table1": {}, "table2": {}, "ratio": {}}, "seconds": 20.0,
        "job_seconds": {"tacmae": 10.0}, "train_share": 0.25, "machine": "x86_64",
        "figures": {}, "settings": {"image_size": [32, 32], "patch_size": 8, "encoder": "2x32",
                                    "decoder": "1x32", "steps": 30, "batch_size": 16,
                                    "seeds": 2, "normalize": "diff"},
    }  # fmt: skip


def _transfer_results(seeds: int) -> dict:
    from tacmae_jax.config import OBJECTS

    model = {"per_object_mean": [0.0] * 5 + [1.0], "per_object_std": [0.0] * 6,
             "success_rate_mean": 16.7, "success_rate_std": 0.0 if seeds == 1 else 2.5,
             "full_contact_test": [0.43] * seeds, "by_mode": {}}  # fmt: skip
    return {
        "objects": list(OBJECTS), "attempts_per_object": 1, "ordering": None, "seeds": seeds,
        "contact_detected_mean": 0.14, "contact_true_mean": 0.12, "steps": 20,
        "layer_decay": 0.75, "input": "all", "models": {"tacmae": model},
    }  # fmt: skip


def test_a_transfer_study_of_one_seed_prints_no_spread():
    # before: transfer.seeds=1 reported "16.7 ± 0.0%" ("+- 0.0%" on the command line), a std
    # of one value, "mean ± std over 1 fine-tuning seeds"
    from tacmae_jax.experiments import transfer

    one = transfer.markdown(_transfer_results(1))
    assert "**16.7%**" in one and "± 0.0%" not in one and "no ± std: one seed" in one
    two = transfer.markdown(_transfer_results(2))
    assert "**16.7 ± 2.5%**" in two and "mean ± std over 2 fine-tuning seeds" in two
    assert transfer.success_spread({"success_rate_std": 0.0}, 1) == ""  # an older results.json


def test_an_experiment_of_one_seed_says_its_intervals_are_over_presses_only():
    # before: experiment.seeds=1 read "1 seeds" and "the mean over seeds with a 95% bootstrap
    # interval (2000 resamples of seeds and of test presses ...)"
    from tacmae_jax.experiments import report

    res = _report_results()
    res["stats"] = {"resamples": 2000, "rng_seed": 0, "coverage": 0.5, "resampled": "presses",
                    "test_presses": {"zero_shot": 3, "adequate": 2}}  # fmt: skip
    res["settings"]["seeds"] = 1
    text = report.markdown(res)
    assert "; 1 seed; input" in text and "resamples of seeds" not in text
    assert "Accuracies are of one seed (`experiment.seeds`; a sweep row: of its seeds " in text
    assert "with a 95% bootstrap interval `[lo, hi]` over the test presses only" in text
    res["settings"]["seeds"] = 2
    text = report.markdown(res)
    assert "; 2 seeds; input" in text and "(2000 resamples of seeds and of test presses" in text


def test_a_train_split_smaller_than_the_batch_names_train_batch_size():
    # before: data.synth.frames_per_event=2 on tiny left 12 adequate-contact train frames,
    # and pretrain stopped with "the data subset has 12 images, fewer than the batch size 16"
    # (the experiment's jobs the same)
    from tacmae_jax.data.dataset import require_batch

    with pytest.raises(TacMAEError, match=r"^runs/d's adequate-contact train split has 12 "
                       r"frames, fewer than train.batch_size 16 \("):  # fmt: skip
        require_batch(range(12), 16, "runs/d's adequate-contact train split")
    require_batch(range(16), 16, "x")
    require_batch([], 16, "x")  # an empty split: the loader's own error says so
    # an experiment's job is named (it said "the train split the job trains on")
    from tacmae_jax.experiments import groups

    with pytest.raises(TacMAEError, match=r"^job 'TacMAE': the train split it trains on has "
                       r"12 frames, fewer than train.batch_size 16 \("):  # fmt: skip
        groups._loaders(None, range(12), [0], 16, "TacMAE")


def test_a_transfer_mask_ratio_that_keeps_no_patch_is_refused_before_any_work():
    # before: transfer.mask_ratio=0.95 on a tiny encoder (16 patches) simulated the objects,
    # then stopped in fine-tuning with "mask ratio 0.95 keeps no patch out of 16"
    with pytest.raises(TacMAEError, match=r"^transfer\.mask_ratio: 0.95 keeps no patch of 16$"):
        tiny("transfer.mask_ratio=0.95")
    tiny("transfer.mask_ratio=0.9")  # keeps 1 of 16


def test_an_experiment_with_no_job_is_refused(tmp_path, capsys):
    # before: every job list empty and no oracle: `tacmae experiment` wrote a report.md of
    # empty tables and exited 0
    from tacmae_jax import cli

    argv = ["experiment", "--config", "tiny", "--workdir", str(tmp_path / "ex")]
    for s in ("experiment.variants=[]", "experiment.baselines=[]", "experiment.oracle=false",
              "experiment.sweep_ratios=[]"):  # fmt: skip
        argv += ["--set", s]
    assert cli.main(argv) == 2
    assert "error: experiment: no job to run (experiment.variants" in capsys.readouterr().err
    assert not (tmp_path / "ex").exists()
    assert cli.main([*argv[:-2], "--set", "experiment.sweep_ratios=[0.5]", "--only", "bogus"]) == 2


def test_a_run_logged_too_sparsely_gets_no_training_curve():
    # before: train.log_every=1000 on tiny's 30 steps logged steps 1 and 30 only; the report
    # said the job "never" left chance and "spent more than half of their steps at chance",
    # from no window of 3 logs at all
    from tacmae_jax.experiments import report

    logs = [{"step": s, "ce": 0.1, "acc": 1.0} for s in (1, 30)]
    assert report.training_curve(logs, 4) is None
    logs.insert(1, {"step": 15, "ce": 0.1, "acc": 1.0})
    assert report.training_curve(logs, 4)["left_chance"] == 15


def test_norm_pix_loss_on_one_value_patches_is_refused():
    # before: model.patch_size=1 with data.channels=1 normalised each one-value patch by its
    # ddof=1 variance (0/0): "the loss became nan at step 1 (... lower opt.base_lr ...)"
    with pytest.raises(TacMAEError, match=r"^model\.norm_pix_loss: a 1x1 patch of 1 channel"):
        tiny("model.patch_size=1", "data.channels=1", "experiment.recon_ratios=[0.5]")
    tiny("model.patch_size=1", "data.channels=1", "experiment.recon_ratios=[0.5]",
         "model.norm_pix_loss=false")  # fmt: skip
    tiny("model.patch_size=1", "experiment.recon_ratios=[0.5]")  # three values: a variance
    tiny("model.patch_size=1", "data.channels=1", "model.variant=vit")  # no reconstruction
