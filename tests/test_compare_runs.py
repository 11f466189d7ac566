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
    assert vit["drawn"] == "frames"  # no data set recorded: frames one by one
    out = tmp_path / "table.md"
    assert _tool().main([str(before), str(after), "--out", str(out)]) == 0
    assert "| vit | all | zero-shot |" in capsys.readouterr().out
    assert "holds" in out.read_text() and "one by one" in out.read_text()
    # 100 presses of 2 frames, each press's frames right or wrong together: drawn by press,
    # the intervals are those of one frame a press (the same means), not the narrower ones
    # of 200 independent frames
    twice = [np.repeat(s[:100], 2).tolist() for s in half]
    c = _folder(tmp_path / "c", {"vit": twice})
    d = _folder(tmp_path / "d", {"vit": [[1] * 200 for _ in range(3)]})
    once = _tool().compare(_folder(tmp_path / "e", {"vit": [s[:100] for s in half]}),
                           _folder(tmp_path / "f", {"vit": [[1] * 100 for _ in range(3)]}))[0]
    presses = {"zero_shot": np.repeat(np.arange(100), 2)}
    by_press = _tool().compare(c, d, presses)[0]
    assert by_press["drawn"] == "presses"
    assert by_press["diff"] == once["diff"] and by_press["before"] == once["before"]
    by_frame = _tool().compare(c, d)[0]
    w = lambda r: r["before"]["hi"] - r["before"]["lo"]  # noqa: E731
    assert w(by_press) > 1.2 * w(by_frame)
    assert _tool().compare(c, d, {"zero_shot": np.arange(7)})[0]["drawn"] == "frames"


def test_other_test_splits_and_empty_folders_are_refused(tmp_path, capsys):
    tool = _tool()
    before = _folder(tmp_path / "a", {"vit": [[1, 0, 1]]})
    after = _folder(tmp_path / "b", {"vit": [[1, 0]]})
    assert tool.main([str(before), str(after)]) == 2
    assert "scored 3 and 2 frames: not the same test split" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert tool.main([str(before), str(tmp_path / "empty")]) == 2
    assert "no runs/<job>/result.json" in capsys.readouterr().err
