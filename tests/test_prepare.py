"""Selection and splits exactly as the paper, the atomic writer, and ensure_dataset."""

import csv
import dataclasses
import json
import os
import shutil
from collections import defaultdict

import numpy as np
import pytest

from tacmae_jax import config as config_lib
from tacmae_jax import data, sim
from tacmae_jax.config import SelectConfig
from tacmae_jax.data import select, writer
from tacmae_jax.errors import TacMAEError

RATIOS = (0.7, 0.2, 0.1)


def test_select_frames_follows_the_paper():
    cfg = SelectConfig()
    fr = [0.0, 0.05, 0.12, 0.2, 0.3, 0.38, 0.45, 0.55, 0.8, 1.0]
    roles = select.select_frames(fr, cfg, "e1")
    assert [r for r, f in zip(roles, fr) if f > 0.5] == ["adequate"] * 3
    partial = [i for i, r in enumerate(roles) if r == "partial"]
    assert len(partial) == 3 and all(0.1 <= fr[i] <= 0.4 for i in partial)
    assert roles[0] == roles[1] == roles[6] == ""  # neither range: dropped
    assert select.select_frames(fr, cfg, "e1") == roles  # reproducible
    draws = {
        tuple(select.select_frames(fr, dataclasses.replace(cfg, seed=s), "e1")) for s in range(10)
    }
    assert len(draws) > 1  # random among the 4 candidates
    few = select.select_frames([0.2, 0.6], cfg, "e2")
    assert few == ["partial", "adequate"]  # fewer candidates than 3: all of them


def test_thresholds_are_configurable():
    cfg = SelectConfig(adequate_min=0.7, partial_min=0.2, partial_max=0.3, partial_per_event=1)
    roles = select.select_frames([0.15, 0.25, 0.28, 0.6, 0.75], cfg, "x")
    assert roles[3] == "" and roles[4] == "adequate" and roles.count("partial") == 1


def test_split_counts_largest_remainder():
    assert select.split_counts(10, RATIOS) == [7, 2, 1]
    assert select.split_counts(12, RATIOS) == [8, 3, 1]
    assert sum(select.split_counts(37, RATIOS)) == 37


def _events(classes=5, per_class=12, strata=("full",)):
    return [
        (f"c{c}_{s}_{i}", f"c{c}", s)
        for c in range(classes)
        for s in strata
        for i in range(per_class)
    ]


@pytest.mark.parametrize("per_class", [3, 4, 10, 12, 40])
def test_assign_splits_is_stratified_within_rounding(per_class):
    events = _events(6, per_class, ("full", "partial"))
    out = select.assign_splits(events, RATIOS, seed=0)
    assert set(out) == {e for e, _, _ in events}
    per = defaultdict(lambda: defaultdict(int))
    for eid, cls, stratum in events:
        per[(cls, stratum)][out[eid]] += 1
    for counts in per.values():
        for split, r in zip(data.SPLITS, RATIOS, strict=True):
            assert abs(counts[split] - per_class * r) < 1.0  # each class within rounding
    for stratum in ("full", "partial"):
        total = [sum(per[(f"c{c}", stratum)][s] for c in range(6)) for s in data.SPLITS]
        assert total == select.split_counts(6 * per_class, RATIOS)


def test_assign_splits_reproducible_by_seed_and_zero_ratio_respected():
    events = _events()
    assert select.assign_splits(events, RATIOS, 1) == select.assign_splits(events, RATIOS, 1)
    assert select.assign_splits(events, RATIOS, 1) != select.assign_splits(events, RATIOS, 2)
    out = select.assign_splits(events, (0.8, 0.2, 0.0), 0)
    assert "test" not in out.values()


def _rows(root):
    with (root / "manifest.csv").open() as f:
        return list(csv.DictReader(f))


def test_tiny_data_set_invariants(tiny_data_dir, tiny_cfg):
    rows = _rows(tiny_data_dir)
    sel = tiny_cfg.data.select
    split_of = {}
    partial_per_event = defaultdict(int)
    for r in rows:
        assert split_of.setdefault(r["event_id"], r["split"]) == r["split"]  # one side only
        f = float(r["contact_fraction"])
        if r["role"] == "adequate":
            assert f > sel.adequate_min
        else:
            assert sel.partial_min <= f <= sel.partial_max
            partial_per_event[r["event_id"]] += 1
        assert (tiny_data_dir / r["path"]).is_file() and (tiny_data_dir / r["reference"]).is_file()
        assert r["placement"] in ("flat", "fold", "random") and r["true_fraction"] != ""
    assert max(partial_per_event.values()) <= sel.partial_per_event
    ds = data.load_dataset(tiny_data_dir)
    for role in data.ROLES:
        for split in data.SPLITS:
            assert len(ds.select(role=role, split=split)) > 0, (role, split)


def test_field_window_and_stored_size():
    assert writer.field_window((120, 160), (64, 64), "crop") == (slice(0, 120), slice(20, 140))
    assert writer.field_window((480, 320), (64, 64), "crop") == (slice(80, 400), slice(0, 320))
    assert writer.field_window((120, 160), (64, 64), "stretch") == (slice(0, 120), slice(0, 160))
    img = np.zeros((120, 120, 3), np.uint8)
    assert writer.to_stored(img, (32, 32), 3).shape == (32, 32, 3)
    assert writer.to_stored(img, (32, 32), 1).shape == (32, 32, 1)


def _write_one(tmp_path, tiny_cfg, out, fail=False, **kw):
    ref = np.full((40, 40, 3), 120, np.uint8)
    frames = [ref.copy() for _ in range(4)]
    with writer.DatasetWriter(out, tiny_cfg, source="prepare", class_names=["a"], **kw) as w:
        w.add_event("ev", 0, "", ref, frames, [0.0, 0.2, 0.6, 0.9])
        if fail:
            raise RuntimeError("interrupted")
        return w.commit()


def test_writer_is_atomic(tmp_path, tiny_cfg):
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        _write_one(tmp_path, tiny_cfg, out, fail=True)
    assert not out.exists() and not list(tmp_path.glob(".ds.*"))  # nothing half-written
    # a leftover of a killed run (dead pid) is cleaned when the next run starts
    (tmp_path / ".ds.partial-999999999").mkdir()
    (tmp_path / ".ds.partial-999999999" / "manifest.csv").write_text("junk")
    assert _write_one(tmp_path, tiny_cfg, out) == out
    assert not list(tmp_path.glob(".ds.*"))
    ds = data.load_dataset(out)
    assert len(ds) == 3 and sorted(set(ds.column("role"))) == ["adequate", "partial"]
    with pytest.raises(TacMAEError, match="already exists"):
        _write_one(tmp_path, tiny_cfg, out)
    assert _write_one(tmp_path, tiny_cfg, out, overwrite=True) == out


def test_folder_without_summary_does_not_load(tmp_path):
    (tmp_path / "manifest.csv").write_text(",".join(data.COLUMNS) + "\n")
    with pytest.raises(TacMAEError, match="not a complete data set"):
        data.load_dataset(tmp_path)


def test_ensure_dataset_reuses_given_and_synthesized(tiny_cfg, tiny_data_dir, tmp_path):
    assert sim.ensure_dataset(tiny_cfg, tmp_path, str(tiny_data_dir)) == tiny_data_dir
    with pytest.raises(TacMAEError):
        sim.ensure_dataset(tiny_cfg, tmp_path, str(tmp_path / "missing"))
    wrong = config_lib.replace(tiny_cfg, data={"image_size": (64, 64)}, model={"patch_size": 8})
    with pytest.raises(TacMAEError, match="images are 32x32"):
        sim.ensure_dataset(wrong, tmp_path, str(tiny_data_dir))
    edited = tmp_path / "edited"  # a record that disagrees with its images is named as such
    shutil.copytree(tiny_data_dir, edited)
    info = json.loads((edited / "dataset.json").read_text())
    (edited / "dataset.json").write_text(json.dumps({**info, "image_size": [64, 64]}))
    with pytest.raises(TacMAEError, match=r"records 64x64x3 images, but images/.* is 32x32x3"):
        sim.ensure_dataset(tiny_cfg, tmp_path, str(edited))
    small = config_lib.replace(
        tiny_cfg,
        data={"synth": dataclasses.replace(tiny_cfg.data.synth, num_classes=2, events_per_class=3)},
    )
    path = sim.ensure_dataset(small, tmp_path / "run", progress=False)
    assert path == tmp_path / "run" / "data" and data.load_dataset(path).num_classes == 2
    stamp = os.stat(path / "dataset.json").st_mtime_ns
    assert sim.ensure_dataset(small, tmp_path / "run", progress=False) == path
    assert os.stat(path / "dataset.json").st_mtime_ns == stamp  # reused, not rewritten
    other = config_lib.replace(small, data={"synth": dataclasses.replace(small.data.synth, seed=5)})
    sim.ensure_dataset(other, tmp_path / "run", progress=False)
    assert os.stat(path / "dataset.json").st_mtime_ns != stamp  # settings changed: remade


def test_a_data_set_records_a_slope_balance_only_where_there_is_one(tiny_cfg):
    # Without a balance the detector runs as before the setting existed: the recorded settings
    # leave it out, so data sets written then are still reused. With one, it is recorded.
    assert "slope_balance" not in writer.data_settings(tiny_cfg, "synth")["contact"]
    b = tuple(float(v) for v in np.diag([1.0, 2.0, 1.0]).reshape(-1))
    cfg = config_lib.replace(
        tiny_cfg, data={"contact": dataclasses.replace(tiny_cfg.data.contact, slope_balance=b)}
    )
    assert writer.data_settings(cfg, "synth")["contact"]["slope_balance"] == b
