"""Bad input through the CLI: one line on stderr, exit code 2, nothing overwritten."""

import json

import pytest

from tacmae_jax import cli


def _run(capsys, *argv):
    code = cli.main(list(argv))
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize(
    "override,needle",
    [
        ("model.bogus=1", "unknown config key 'model.bogus'"),
        ("model.mask_ratio=1.0", "model.mask_ratio: 1.0 is outside [0, 1)"),
        ("data.image_size=[30,32]", "not divisible by model.patch_size 8"),
        ("model.variant=bert", "unknown variant 'bert'"),
        ("train.steps=ten", "train.steps: expected int"),
        ("eval.input=touched", "eval.input: 'touched' is not all or contact"),
    ],
)
def test_bad_config_is_one_line_exit_2(capsys, tmp_path, configs_dir, override, needle):
    work = tmp_path / "w"
    code, err = _run(
        capsys,
        "pretrain",
        "--config",
        str(configs_dir / "tiny.py"),
        "--workdir",
        str(work),
        "--set",
        override,
    )
    assert code == 2
    assert len(err.splitlines()) == 1 and needle in err, err
    assert not work.exists()


def test_missing_config_file(capsys, tmp_path):
    code, err = _run(
        capsys, "pretrain", "--config", str(tmp_path / "nope.py"), "--workdir", str(tmp_path / "w")
    )
    assert code == 2 and "nope.py does not exist" in err


def test_workdir_with_other_config_is_refused(capsys, tmp_path, configs_dir, tiny_cfg):
    work = tmp_path / "run"
    work.mkdir()
    (work / "config.json").write_text(tiny_cfg.to_json())
    (work / "metrics.jsonl").write_text("")  # it has trained (records alone are replaced)
    before = (work / "config.json").read_bytes()
    code, err = _run(
        capsys,
        "pretrain",
        "--config",
        str(configs_dir / "tiny.py"),
        "--workdir",
        str(work),
        "--set",
        "model.mask_ratio=0.5",
    )
    assert code == 2
    assert "holds a different config (model.mask_ratio was 0.7, now 0.5)" in err
    assert (work / "config.json").read_bytes() == before
    assert sorted(p.name for p in work.iterdir()) == ["config.json", "metrics.jsonl"]
    assert json.loads(before)["model"]["mask_ratio"] == 0.7
