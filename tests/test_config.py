"""The typed config: one source of defaults, overrides, shipped configs, old records."""

import dataclasses
import json

import pytest

from tacmae_jax import config
from tacmae_jax.errors import TacMAEError

GROUPS = [f.name for f in dataclasses.fields(config.Config) if f.name != "name"]


@pytest.mark.parametrize("group", GROUPS)
def test_dataclass_defaults_are_configs_default(configs_dir, group):
    default = config.load_config(configs_dir / "default.py")
    cls = type(getattr(default, group))
    assert cls() == getattr(default, group), group
    assert config.load_config("default") == default == config.Config()


def test_no_default_the_project_measured_broken():
    m = config.ModelConfig()
    assert not m.head_final_relu  # froze the head: ce stuck at ln 20, zero gradient
    assert m.norm_pix_loss and m.pixel_std == 0.07 and m.enc_dim == 96


def test_overrides_parse_by_field_type(configs_dir):
    cfg = config.load_config(
        configs_dir / "tiny.py",
        [
            "data.image_size=[48,48]",
            "model.variant=vit",
            "parallel.distributed=true",
            "opt.base_lr=1e-3",
            "model.mask_ratio=0",  # an int widens to the float field
            'experiment.variants=["tacmae","mae"]',
            "data.dir=123",  # a string field keeps the text
        ],
    )
    assert cfg.data.image_size == (48, 48) and cfg.model.variant == "vit"
    assert cfg.parallel.distributed is True and cfg.opt.base_lr == 1e-3
    assert cfg.model.mask_ratio == 0.0 and cfg.experiment.variants == ("tacmae", "mae")
    assert cfg.data.dir == "123"
    quoted = config.load_config(configs_dir / "tiny.py", ['model.variant="mae"', 'data.dir="a b"'])
    assert quoted.model.variant == "mae" and quoted.data.dir == "a b"  # JSON strings too


def test_a_config_copied_out_alone_builds_on_the_shipped_one(configs_dir, tmp_path):
    """`configs/tiny.py` builds on the `default.py` beside it, or on the shipped one where
    it has been copied out alone (a user's first step to a config of their own)."""
    alone = tmp_path / "alone" / "mytiny.py"
    alone.parent.mkdir()
    alone.write_text((configs_dir / "tiny.py").read_text())
    assert config.load_config(alone) == config.load_config(configs_dir / "tiny.py")
    pair = tmp_path / "pair"
    pair.mkdir()
    (pair / "tiny.py").write_text((configs_dir / "tiny.py").read_text())
    (pair / "default.py").write_text(
        (configs_dir / "default.py").read_text().replace('c.name = "default"', 'c.name = "d"\n'
                                                         "    c.train.seed = 7")
    )
    assert config.load_config(pair / "tiny.py").train.seed == 7  # the edited one beside it
    itself = tmp_path / "itself"  # tiny.py saved as default.py: it builds on the shipped one
    itself.mkdir()
    (itself / "default.py").write_text((configs_dir / "tiny.py").read_text())
    assert config.load_config(itself / "default.py") == config.load_config(configs_dir / "tiny.py")


@pytest.mark.parametrize(
    "override,needle",
    [
        ("model.bogus=1", "unknown config key 'model.bogus'"),
        ("nogroup.x=1", "unknown config key 'nogroup.x'"),
        ("train.steps=ten", "config train.steps: expected int, got 'ten'"),
        ("model.enc_dim=1.5", "config model.enc_dim: expected int"),
        ("model.head_final_relu=maybe", "config model.head_final_relu: expected bool"),
        ("model=1", "config key 'model' is a group"),
        ("train.steps", "is not of the form key=value"),
        ("data.synth.contrast=0", "data.synth.contrast must be > 0"),
        ("data.contact.tex_rel=1.0", "data.contact.tex_rel must be a finite number in [0, 1)"),
        ("data.contact.edge_rel=0", "data.contact.edge_rel must be a finite number in (0, 1), "),
        ("data.contact.edge_width=8", "data.contact.edge_width must be 0 (off) or >= 16, got 8"),
        # a NaN passes no comparison: it was taken, and changed every mask
        ("data.contact.threshold=nan", "data.contact.threshold must be a finite number > 0, got"),
        ("data.contact.tex_rel=inf", "data.contact.tex_rel must be a finite number in [0, 1)"),
        ("data.contact.min_area_fraction=1.5", "data.contact.min_area_fraction must be a finite"),
        ("data.contact.erode=-1", "data.contact.erode must be a finite number in [0, 256], got -1"),
        ("data.contact.work_width=-5", "data.contact.work_width must be a finite number in [16, "),
        ("train.ckpt_every=0", "train.ckpt_every must be at least 1, got 0"),
        ("train.log_every=0", "train.log_every must be at least 1, got 0"),
        ("train.in_flight=-1", "train.in_flight: -1 is negative (0: no limit)"),
        ("train.keep_checkpoints=0", "train.keep_checkpoints must be at least 1"),
        ("opt.base_lr=nan", "opt.base_lr must be finite and >= 0, got nan"),
        ("opt.base_lr=-1.0", "opt.base_lr must be finite and >= 0, got -1.0"),
        ("opt.base_lr=0.0", "opt.base_lr must be positive"),
        ("opt.b2=1.0", "opt.b1 and opt.b2 must be in [0, 1)"),
        ("baseline.lr=inf", "baseline.lr must be positive"),
        ("experiment.concurrent_runs=-1", "experiment.concurrent_runs must be 0 (every run at"),
        # sizes that ended in a ZeroDivisionError or a shape error inside JAX
        ("model.patch_size=0", "model.patch_size must be at least 1, got 0"),
        ("model.patch_size=-8", "model.patch_size must be at least 1, got -8"),
        ("model.enc_heads=0", "model.enc_heads must be at least 1, got 0"),
        ("model.enc_dim=-32", "model.enc_dim must be at least 1, got -32"),
        ("model.head_hidden=0", "model.head_hidden must be at least 1, got 0"),
        ("model.dec_depth=-1", "model.dec_depth must be 0 or more, got -1"),
        ("model.mlp_ratio=0", "model.mlp_ratio must leave an MLP at least 1 wide"),
        ("model.lambda_ce=-1.0", "model.lambda_ce must be finite and >= 0"),
        ("eval.batch_size=0", "eval.batch_size and eval.probe_epochs must be at least 1"),
        ("data.prefetch=-1", "data.prefetch must be 0 (none) or more, got -1"),
        ("baseline.hidden=0", "baseline: widths and hidden must be positive"),
        ("data.synth.num_classes=1", "data.synth: num_classes >= 2 (classes to tell apart)"),
    ],
)
def test_bad_override_is_one_line(configs_dir, override, needle):
    with pytest.raises(TacMAEError) as e:
        config.load_config(configs_dir / "tiny.py", [override])
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_an_override_not_a_string_is_one_line(configs_dir):
    """Found by an API user trial: a (key, value) pair in the overrides list ended in an
    AttributeError ('tuple' object has no attribute 'partition')."""
    with pytest.raises(TacMAEError, match=r"override \('train.steps', 3\): expected a 'key=value'"):
        config.load_config(configs_dir / "tiny.py", [("train.steps", 3)])


@pytest.mark.parametrize(
    "body,needle",
    [
        ("def get_config():\n    raise ValueError('boom')\n", "get_config() failed: ValueError"),
        ("def get_config():\n    return 3\n", "get_config() returned int, not a ConfigDict"),
    ],
)
def test_broken_config_file_is_one_line(tmp_path, body, needle):
    path = tmp_path / "mine.py"
    path.write_text(body)
    with pytest.raises(TacMAEError) as e:
        config.load_config(path)
    assert needle in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)


def test_a_record_or_a_folder_is_not_a_config_file(tmp_path, tiny_cfg):
    record = tmp_path / "config.json"
    record.write_text(tiny_cfg.to_json())
    with pytest.raises(TacMAEError, match=r"not a Python file .*a run's config.json is a record"):
        config.load_config(record)
    with pytest.raises(TacMAEError, match="is a folder, not a config file"):
        config.load_config(tmp_path)


def test_shipped_config_by_name(configs_dir):
    assert {"default", "tiny", "paper"} <= set(config.shipped_configs())
    assert config.resolve_config("tiny").samefile(configs_dir / "tiny.py")
    assert config.load_config("tiny", ["train.steps=3"]).train.steps == 3
    with pytest.raises(TacMAEError, match="neither a file nor a shipped config"):
        config.load_config("nope")
    with pytest.raises(TacMAEError, match="nope.py does not exist"):
        config.load_config("nope.py")


def test_old_record_loads_as_it_ran(tiny_cfg):
    """A config.json / model.json written before model.pixel_* and baseline.pixel_* existed
    loads with the unstandardised input its code used, not today's defaults."""
    old = json.loads(tiny_cfg.to_json())
    for group in ("model", "baseline"):
        del old[group]["pixel_mean"], old[group]["pixel_std"]
    cfg = config.from_json(json.dumps(old))
    assert (cfg.model.pixel_mean, cfg.model.pixel_std) == (0.0, 1.0)
    assert (cfg.baseline.pixel_mean, cfg.baseline.pixel_std) == (0.0, 1.0)
    model = config.build_group(config.ModelConfig, old["model"], "model")
    assert model.pixel_std == 1.0 and model.enc_dim == tiny_cfg.model.enc_dim
    default = json.loads(config.Config().to_json())  # tunes by default; before: untuned
    del default["experiment"]["tune_lr"], default["experiment"]["tune_steps"]
    assert config.from_json(json.dumps(default)).experiment.tune_lr == ()
    # a nested group: contact settings recorded before tex_rel existed had none
    del old["data"]["contact"]["tex_rel"], old["data"]["contact"]["edge_width"]
    assert config.from_json(json.dumps(old)).data.contact.tex_rel == 0.0
    assert config.from_json(json.dumps(old)).data.contact.edge_width == 0  # edges not redrawn
    assert config.Config().data.contact.tex_rel > 0 and config.Config().data.contact.edge_width
    # a complete record is taken as written
    assert config.from_json(tiny_cfg.to_json()) == tiny_cfg


def test_every_shipped_config_loads_and_validates(configs_dir):
    """Each configs/*.py builds a valid Config; long is the default with more budget only."""
    names = sorted(p.stem for p in configs_dir.glob("*.py") if p.stem != "__init__")
    assert {"default", "tiny", "long", "paper", "bench", "transfer", "vit_base"} <= set(names)
    cfgs = {n: config.load_config(configs_dir / f"{n}.py") for n in names}
    assert all(c.name == n for n, c in cfgs.items()), {n: c.name for n, c in cfgs.items()}
    long, default = cfgs["long"], cfgs["default"]
    assert long.model == default.model and long.data == default.data
    assert long.train.steps >= 5 * default.train.steps and long.experiment.seeds >= 3
    assert long.experiment.tune_lr and 1.0 in long.experiment.tune_lr
