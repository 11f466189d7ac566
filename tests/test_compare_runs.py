"""bench/compare_runs.py on experiment folders made here, with known per-frame results."""

import importlib.util
import json
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "bench" / "compare_runs.py"


def _tool():
    spec = importlib.util.spec_from_file_location("compare_runs", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _folder(root: Path, jobs: dict[str, list[list[int]]]) -> Path:
    """An experiment folder whose jobs' seeds got the zero-shot results `jobs[job]`."""
    for job, seeds in jobs.items():
        run = root / "runs" / job
        run.mkdir(parents=True)
        rows = [
            {"seed": i, "modes": {"all": {"zero_shot_correct": c}}} for i, c in enumerate(seeds)
        ]
        (run / "result.json").write_text(json.dumps({"job": job, "seeds": rows}))
    return root


def test_paired_differences_job_by_job(tmp_path, capsys):
    rng = np.random.default_rng(0)
    half = [(rng.random(200) < 0.5).astype(int).tolist() for _ in range(3)]
    better = [[1] * 200 for _ in range(3)]
    before = _folder(tmp_path / "a", {"vit": half, "mae": half, "only_before": half})
    after = _folder(tmp_path / "b", {"vit": better, "mae": half})
    rows = _tool().compare(before, after)
    assert [(r["job"], r["input"], r["metric"]) for r in rows] == [
        ("mae", "all", "zero-shot"),
        ("vit", "all", "zero-shot"),
    ]
    mae, vit = rows
    assert mae["diff"]["diff"] == 0.0 and mae["diff"]["verdict"] == "unresolved"
    expected = 100 * (1.0 - np.mean(half))
    assert abs(vit["diff"]["diff"] - expected) < 1e-9 and vit["diff"]["verdict"] == "holds"
    assert vit["after"]["mean"] == 100.0
    out = tmp_path / "table.md"
    assert _tool().main([str(before), str(after), "--out", str(out)]) == 0
    assert "| vit | all | zero-shot |" in capsys.readouterr().out
    assert "holds" in out.read_text()


def test_other_test_splits_and_empty_folders_are_refused(tmp_path, capsys):
    tool = _tool()
    before = _folder(tmp_path / "a", {"vit": [[1, 0, 1]]})
    after = _folder(tmp_path / "b", {"vit": [[1, 0]]})
    assert tool.main([str(before), str(after)]) == 2
    assert "scored 3 and 2 frames: not the same test split" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert tool.main([str(before), str(tmp_path / "empty")]) == 2
    assert "no runs/<job>/result.json" in capsys.readouterr().err
