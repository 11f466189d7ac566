"""What clusters and disks do to runs: damaged checkpoints and exports, preemption (SIGTERM),
failed writes, two runs on one folder, and unusable --workdir / --out paths."""

import errno
import gc
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from arrays import ArrayLoader, pretrain_fns, toy_images

from tacmae_jax import cli, config, fs
from tacmae_jax.errors import PREEMPTED_EXIT, Preempted, TacMAEError
from tacmae_jax.train import checkpoint, loop, preemption, replicas

TESTS = Path(__file__).parent
KW = dict(image_shape=(32, 32, 3), num_classes=4, progress=False)


def _leaves_equal(a, b) -> None:
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _largest_file(folder: Path) -> Path:
    files = [p for p in folder.rglob("*") if p.is_file() and p.name != fs.MANIFEST_FILE]
    return max(files, key=lambda p: p.stat().st_size)


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


class CrashAt(ArrayLoader):
    """Raises when asked for the batch of `crash` (a run that died after its checkpoints)."""

    def __init__(self, *a, crash: int, **k):
        super().__init__(*a, **k)
        self.crash = crash

    def batch(self, step):
        if step == self.crash:
            raise RuntimeError("simulated crash")
        return super().batch(step)


@pytest.fixture(scope="module")
def fit_cfg(configs_dir):
    return config.load_config(configs_dir / "tiny.py", ["train.steps=9", "train.ckpt_every=3"])


@pytest.fixture(scope="module")
def toy():
    return toy_images(64, seed=11)


@pytest.fixture(scope="module")
def uninterrupted(fit_cfg, toy, tmp_path_factory):
    return loop.fit(fit_cfg, tmp_path_factory.mktemp("full") / "run", ArrayLoader(*toy, 16), **KW)


def _disk_fills_after(monkeypatch, n: int) -> None:
    """`Path.write_bytes` fails with ENOSPC after `n` writes, as a full disk does."""
    real, calls = Path.write_bytes, {"n": 0}

    def write_bytes(self, content):
        calls["n"] += 1
        if calls["n"] > n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self))
        return real(self, content)

    monkeypatch.setattr(Path, "write_bytes", write_bytes)


def _crashed_run(cfg, toy, workdir: Path, crash: int = 7) -> Path:
    with pytest.raises(RuntimeError, match="simulated crash"):
        loop.fit(cfg, workdir, CrashAt(*toy, 16, crash=crash), **KW)
    return workdir / "checkpoints"


# --- damaged checkpoints ---------------------------------------------------------------------


def test_damaged_newest_checkpoint_falls_back_bit_identical(
    fit_cfg, toy, uninterrupted, tmp_path, capsys
):
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    assert sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit()) == [3, 6]
    victim = _largest_file(ckpts / "6")
    _truncate(victim)
    resumed = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert resumed.resumed_from == 3
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if "checkpoint 6" in ln)
    assert victim.name in line and "restored checkpoint 3 instead" in line
    assert len(list((tmp_path / "run" / "damaged").iterdir())) == 1  # moved aside, not lost
    _leaves_equal(uninterrupted.state, resumed.state)


def test_damaged_checkpoint_without_manifest_is_caught_by_restore(fit_cfg, toy, tmp_path):
    """Checkpoints written before manifests existed still fall back: orbax's own error."""
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    (ckpts / "6" / fs.MANIFEST_FILE).unlink()
    (ckpts / "6" / "meta" / "metadata").write_text("{not json")
    resumed = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert resumed.resumed_from == 3


def test_a_checkpoint_without_its_manifest_is_restored_with_a_note(fit_cfg, toy, tmp_path, capsys):
    """A run killed between orbax's write and the manifest leaves a checkpoint nothing can
    verify: it restores (it is most likely whole), and a line says it was not checked."""
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    (ckpts / "6" / fs.MANIFEST_FILE).unlink()
    capsys.readouterr()
    resumed = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert resumed.resumed_from == 6
    err = capsys.readouterr().err
    assert f"{ckpts / '6'} has no {fs.MANIFEST_FILE}" in err and "unchecked" in err, err


def test_checkpoints_of_another_model_config_say_so(fit_cfg, toy, tmp_path, monkeypatch, recwarn):
    """Checkpoints copied in from a run of another model (orbax: 'Requested shape ... is not
    compatible ... set `strict=False`') are named as such, not as damaged files."""
    wide = config.replace(fit_cfg, model={"enc_dim": 64})
    _crashed_run(fit_cfg, toy, tmp_path / "run")
    other = _crashed_run(wide, toy, tmp_path / "wide")
    shutil.rmtree(tmp_path / "run" / "checkpoints")
    shutil.copytree(other, tmp_path / "run" / "checkpoints")
    reports = []  # what reaches the process's hook under the library's filter
    monkeypatch.setattr(sys, "unraisablehook", reports.append)
    with pytest.raises(TacMAEError, match=r"was made by another model config \(a parameter") as e:
        loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert "strict=False" not in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "run" / checkpoint.DAMAGED_DIR).exists()  # not damaged: left alone
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == sorted(
        p.name for p in other.iterdir()
    )
    # the failed restore's read coroutines, closed unfinished when the next restore (here the
    # other run's) drops them, are not reported: each was a multi-line 'Exception ignored in:
    # <coroutine ...>' traceback, in a notebook after the one-line error
    del e
    loop.fit(wide, tmp_path / "wide", ArrayLoader(*toy, 16), **KW)
    gc.collect()
    assert not reports, [str(r.exc_value)[:200] for r in reports]
    # nor those it never started ("RuntimeWarning: coroutine '_read_...' was never awaited")
    assert not [w for w in recwarn if "never awaited" in str(w.message)], recwarn.list


def test_read_coroutines_a_failed_restore_never_started_are_not_warned_of(recwarn):
    # Which of them are dropped unstarted depends on timing (one in a full test run, under
    # the test above); here one is made and dropped as such
    import inspect

    from orbax.checkpoint._src.serialization import serialization

    checkpoint.quiet_orbax_background()
    read = serialization._read_array_index_and_device_put
    coroutine = read(**dict.fromkeys(inspect.signature(read).parameters))
    del coroutine
    gc.collect()
    assert not [w for w in recwarn if "never awaited" in str(w.message)], recwarn.list


def test_a_step_folder_without_orbax_metadata_is_one_line(fit_cfg, toy, tmp_path, capsys, caplog):
    """An emptied or half-copied step folder (no `_CHECKPOINT_METADATA`) newer than the good
    ones: moved aside in the one line that names the missing file, without orbax's warning."""
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    (ckpts / "8").mkdir()
    resumed = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert resumed.resumed_from == 6
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "checkpoint 8" in ln]
    assert len(lines) == 1, lines
    assert f"{checkpoint.ORBAX_METADATA} is missing" in lines[0]
    assert "restored checkpoint 6 instead" in lines[0]
    assert not [r for r in caplog.records if "Metadata file does not exist" in r.getMessage()]
    assert [p.name for p in (tmp_path / "run" / "damaged").iterdir()][0].startswith("checkpoint-8-")


def test_a_cut_orbax_metadata_file_is_one_line(fit_cfg, toy, tmp_path, capsys, caplog):
    """A `_CHECKPOINT_METADATA` cut short: the one line that moves the step aside, without
    orbax's error quoting the file's content (found by a user trial: `ERROR:absl:Failed to
    json parse Metadata file: ...` printed before it)."""
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    meta = ckpts / "6" / checkpoint.ORBAX_METADATA
    meta.write_bytes(meta.read_bytes()[:20])
    resumed = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert resumed.resumed_from == 3
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "checkpoint 6" in ln]
    assert len(lines) == 1 and checkpoint.ORBAX_METADATA in lines[0], lines
    assert not [r for r in caplog.records if "Metadata file" in r.getMessage()]


def test_a_metrics_line_that_is_not_utf8_is_dropped_on_resume(
    fit_cfg, toy, uninterrupted, tmp_path
):
    """A flipped bit in `metrics.jsonl` (a byte that is not UTF-8) is a damaged line, dropped
    as a line cut short by a kill is; before, the resumed run stopped with a
    UnicodeDecodeError traceback (found by a user trial)."""
    _crashed_run(fit_cfg, toy, tmp_path / "run")
    path = tmp_path / "run" / loop.METRICS_FILE
    data = bytearray(path.read_bytes())
    data[2] |= 0x80  # inside the first line's first key
    path.write_bytes(bytes(data))
    resumed = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert resumed.resumed_from == 6
    _leaves_equal(uninterrupted.state, resumed.state)
    steps = [r["step"] for r in loop.read_metrics(tmp_path / "run")]
    assert steps == [r["step"] for r in loop.read_metrics(uninterrupted.workdir)][1:]


def test_a_stop_during_a_restore_keeps_the_checkpoint(fit_cfg, toy, tmp_path, monkeypatch):
    """A SIGTERM while orbax reads the newest checkpoint (resuming) stops the run once the read
    is done; orbax would turn the interrupt into a read error, and the good checkpoint would
    be moved aside as damaged, the older one restored, and the stop lost."""
    serialization = pytest.importorskip("orbax.checkpoint._src.serialization.serialization")
    if not hasattr(serialization, "_read_shard"):
        pytest.skip("this orbax reads its arrays through another function")
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    original, sent = serialization._read_shard, []

    async def read_with_a_signal(*args, **kwargs):
        if not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGTERM)  # handled at once, inside the read
        return await original(*args, **kwargs)

    monkeypatch.setattr(serialization, "_read_shard", read_with_a_signal)
    with preemption.handle_signals(), pytest.raises(Preempted, match="SIGTERM"):
        loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert sent
    assert not (tmp_path / "run" / "damaged").exists()
    assert sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit()) == [3, 6]
    monkeypatch.setattr(serialization, "_read_shard", original)
    resumed = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert resumed.resumed_from == 6


def test_all_checkpoints_damaged_is_one_line_error(fit_cfg, toy, tmp_path):
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    _truncate(_largest_file(ckpts / "3"))
    (ckpts / "6" / fs.MANIFEST_FILE).unlink()
    for p in (ckpts / "6" / "state").rglob("*"):
        if p.is_file() and p.parent.name == "d":
            p.write_bytes(b"\0" * p.stat().st_size)
    with pytest.raises(TacMAEError, match=r"none of the 2 checkpoints .* restores") as e:
        loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert "\n" not in str(e.value) and "--fresh" in str(e.value)
    assert len(list((tmp_path / "run" / "damaged").iterdir())) == 2  # kept, not deleted
    # the same command again must not retrain from step 0 over the run's metrics unasked
    metrics = (tmp_path / "run" / "metrics.jsonl").read_text()
    with pytest.raises(TacMAEError, match="every checkpoint of this run was damaged"):
        loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == metrics
    fresh = loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **{**KW, "resume": False})
    assert fresh.resumed_from is None and int(fresh.state.step) == fit_cfg.train.steps


def test_damaged_export_names_the_file(uninterrupted, tmp_path):
    import shutil

    from tacmae_jax import Classifier
    from tacmae_jax.evaluation import protocol

    run = tmp_path / "run"
    shutil.copytree(uninterrupted.workdir, run)
    victim = _largest_file(run / "export" / "encoder")
    _truncate(victim)
    with pytest.raises(TacMAEError, match=victim.name):
        checkpoint.load_export(run)
    with pytest.raises(TacMAEError, match=victim.name):
        Classifier.load(run)
    with pytest.raises(TacMAEError, match=victim.name):
        protocol.probe_run(run)
    shutil.rmtree(run)
    shutil.copytree(uninterrupted.workdir, run)
    (run / "export" / "model.json").write_text("{")
    with pytest.raises(TacMAEError, match="model.json"):
        Classifier.load(run)
    (run / "export" / fs.MANIFEST_FILE).unlink()  # an export written before manifests
    with pytest.raises(TacMAEError, match="model.json: malformed"):
        Classifier.load(run)


@pytest.mark.parametrize("manifest", ['{"files": []}', '{"files": null}', '{"files": {"a": 5}}'])
def test_a_manifest_of_the_wrong_shape_is_one_line(uninterrupted, tmp_path, manifest):
    """A manifest that is JSON but not {path: [size, SHA-256]} is unreadable, like a cut one
    (found by a user trial: a TypeError / AttributeError traceback)."""
    run = tmp_path / "run"
    shutil.copytree(uninterrupted.workdir, run)
    (run / "export" / fs.MANIFEST_FILE).write_text(manifest)
    with pytest.raises(TacMAEError, match=f"{fs.MANIFEST_FILE}: unreadable manifest"):
        checkpoint.load_export(run)


def test_an_export_record_without_its_parts_is_one_line(uninterrupted, tmp_path):
    """`model.json` edited without its `parts` (no manifest to catch the edit): one line
    naming the file, for `probe` too (found by a user trial: a KeyError traceback)."""
    from tacmae_jax.evaluation import protocol

    run = tmp_path / "run"
    shutil.copytree(uninterrupted.workdir, run)
    (run / "export" / fs.MANIFEST_FILE).unlink()
    record = run / "export" / checkpoint.MODEL_FILE
    for parts in (None, "encoder"):
        meta = json.loads(record.read_text())
        meta.pop("parts") if parts is None else meta.update(parts=parts)
        record.write_text(json.dumps(meta))
        with pytest.raises(TacMAEError, match="model.json: malformed"):
            protocol.load_for_eval(run)


# --- preemption --------------------------------------------------------------------------------

CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from tacmae_jax import cli, data

    class Slow(data.TrainLoader):
        def iterate(self, start_step=0, num_steps=None):
            for step, batch in super().iterate(start_step, num_steps):
                if step == 5:
                    Path({marker!r}).write_text("5")
                if step >= 5:
                    time.sleep(0.3)  # leave the parent time to send SIGTERM mid-run
                yield step, batch

    data.TrainLoader = Slow
    sys.argv = ["tacmae", *{argv!r}]
    cli.run()  # as the `tacmae` command
    """
)


# slow: the experiment's SIGTERM (test_replicas_preempted_...) and a SIGKILL of `tacmae pretrain`
# (test_resume_kill) run by default
@pytest.mark.slow
def test_sigterm_saves_current_step_and_resumes_bit_identical(
    configs_dir, tiny_data_dir, tmp_path
):
    overrides = ["train.steps=14", "train.ckpt_every=100"]
    workdir = tmp_path / "run"
    argv = ["pretrain", "--config", str(configs_dir / "tiny.py"), "--workdir", str(workdir),
            "--data", str(tiny_data_dir), "--quiet"]
    argv += [x for o in overrides for x in ("--set", o)]
    marker = tmp_path / "at5"
    script = CHILD.format(marker=str(marker), argv=argv)
    proc = subprocess.Popen([sys.executable, "-c", script], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while not marker.exists():
        assert proc.poll() is None, proc.stderr.read()
        assert time.time() < deadline, "the child never reached step 5"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == PREEMPTED_EXIT, err
    msg = err.strip().splitlines()[-1]
    assert "SIGTERM" in msg and "run the same command to continue" in msg
    steps = [int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit()]
    assert len(steps) == 1 and 6 <= steps[0] < 14  # the step it was on, not a scheduled one
    assert not (workdir / "export").exists()

    cfg = config.load_config(configs_dir / "tiny.py", overrides)
    resumed = loop.pretrain(cfg, workdir, data_dir=str(tiny_data_dir), progress=False)
    assert resumed.resumed_from == steps[0]
    full = loop.pretrain(cfg, tmp_path / "full", data_dir=str(tiny_data_dir), progress=False)
    _leaves_equal(full.state, resumed.state)


def test_a_run_continues_only_on_the_data_set_it_started_on(
    configs_dir, tiny_data_dir, tmp_path
):
    import csv
    import shutil

    from tacmae_jax import data

    cfg = config.load_config(configs_dir / "tiny.py", ["train.steps=2", "train.ckpt_every=1"])
    moved, other = tmp_path / "moved", tmp_path / "other"
    shutil.copytree(tiny_data_dir, moved)
    shutil.copytree(tiny_data_dir, other)
    with (other / "manifest.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    i = next(i for i, r in enumerate(rows) if (r["role"], r["split"]) == ("adequate", "train"))
    rows[i]["split"] = "val"  # one frame moved out of the training split
    with (other / "manifest.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    work = tmp_path / "run"
    loop.pretrain(cfg, work, data_dir=str(tiny_data_dir), progress=False)
    record = json.loads((work / checkpoint.DATA_FILE).read_text())
    assert record["path"] == str(tiny_data_dir.absolute())
    assert record["fingerprint"] == data.fingerprint(moved) != data.fingerprint(other)
    with pytest.raises(TacMAEError, match=r"trained on another data set .* use a new --workdir"):
        loop.pretrain(cfg, work, data_dir=str(other), progress=False)
    resumed = loop.pretrain(cfg, work, data_dir=str(moved), progress=False)  # moved: the same
    assert resumed.resumed_from == 2
    assert json.loads((work / checkpoint.DATA_FILE).read_text())["path"] == str(moved.absolute())


class SignalAt(ArrayLoader):
    """Sends this process `signum` (SIGTERM, or Ctrl-C's SIGINT) while it prepares the batch
    of `at`."""

    def __init__(self, *a, at: int, signum: int = signal.SIGTERM, **k):
        super().__init__(*a, **k)
        self.at, self.signum = at, signum

    def batch(self, step):
        if step == self.at:
            os.kill(os.getpid(), self.signum)
        return super().batch(step)


def test_replicas_preempted_resume_bit_identical(tiny_cfg, toy, tmp_path):
    """The experiment's and the transfer study's trainer (vmapped seeds) stops and resumes."""
    cfg = config.replace(tiny_cfg, train={"steps": 8})
    init, step = pretrain_fns(cfg)

    def loaders(cls=ArrayLoader, **kw):  # the special loader for the second seed only
        return [ArrayLoader(*toy, 16, seed=0), cls(*toy, 16, seed=1, **kw)]

    kw = dict(log_every=2, progress=False)
    full, full_hist, _ = replicas.run_replicas(init, step, [0, 1], loaders(), 8, **kw)
    ckpt = tmp_path / "group"
    with pytest.raises(Preempted, match="after step 4"):
        replicas.run_replicas(
            init, step, [0, 1], loaders(SignalAt, at=3), 8, checkpoint_dir=ckpt, **kw
        )
    assert checkpoint.manager(ckpt).latest_step() == 4
    again, hist, _ = replicas.run_replicas(
        init, step, [0, 1], loaders(), 8, checkpoint_dir=ckpt, **kw
    )
    _leaves_equal(full, again)
    assert hist == full_hist
    # a finished group is kept, and not trained again
    done, _, _ = replicas.run_replicas(
        init, step, [0, 1], loaders(CrashAt, crash=0), 8, checkpoint_dir=ckpt, **kw
    )
    _leaves_equal(full, done)


class HeldAt(ArrayLoader):
    """Holds its batch of `at` until a stop is requested (a run on another thread sends the
    signal, or this one, at `signal_at`): this run cannot finish before it. `own_thread`: the
    signal is delivered to the thread that sends it, as the kernel may deliver a SIGTERM to
    any thread of the process (the main thread runs the handler all the same)."""

    def __init__(self, *a, at: int, signal_at: int | None = None, own_thread=False, **k):
        super().__init__(*a, **k)
        self.at, self.signal_at, self.own_thread = at, signal_at, own_thread

    def batch(self, step):
        if step == self.signal_at and self.own_thread:
            signal.pthread_kill(threading.get_ident(), signal.SIGTERM)
        elif step == self.signal_at:
            os.kill(os.getpid(), signal.SIGTERM)
        if step == self.at:
            t0 = time.monotonic()
            while not preemption.requested(0) and time.monotonic() - t0 < 60:
                time.sleep(0.005)
        return super().batch(step)


def test_concurrent_runs_are_the_sequential_runs_and_stop_together(tiny_cfg, toy, tmp_path):
    """Runs that train one after another (`vmap=False`: the CNNs' seeds and rates) trained
    two at once on threads (`concurrent`): the same params and metrics bit for bit; a SIGTERM
    stops both loops after their current step, each checkpointed, and the same call then
    finishes both to the uninterrupted result; an error on one thread is raised as itself."""
    cfg = config.replace(tiny_cfg, train={"steps": 6})
    init, step = pretrain_fns(cfg)

    def loaders(cls=ArrayLoader, **kw):  # the special loader for the second run only
        return [ArrayLoader(*toy, 16, seed=0), cls(*toy, 16, seed=1, **kw)]

    kw = dict(vmap=False, log_every=2, progress=False)
    one_by_one, hist, _ = replicas.train_groups(init, step, [0, 1], loaders(), 6, **kw)
    both, both_hist, sec = replicas.train_groups(
        init, step, [0, 1], loaders(), 6, concurrent=2, **kw
    )
    _leaves_equal(one_by_one, both)
    assert both_hist == hist and sec > 0
    ckpt = tmp_path / "groups"
    # the second run signals at step 2 and holds there until the main thread has heard it:
    # without the hold it could finish its 6 tiny steps before the handler ran (CI, 2 workers)
    held = [HeldAt(*toy, 16, seed=0, at=3), HeldAt(*toy, 16, seed=1, at=2, signal_at=2)]
    stop = r"after step [1-5] of train \[0\], step [1-5] of train \[1\]: checkpoints written in "
    with pytest.raises(Preempted, match=stop + re.escape(str(ckpt)) + ";"):
        replicas.train_groups(
            init, step, [0, 1], held, 6, concurrent=2, checkpoint_dir=ckpt, **kw
        )
    stopped = {d.name: checkpoint.manager(d).latest_step() for d in sorted(ckpt.iterdir())}
    assert set(stopped) == {"seeds-0", "seeds-1"}, stopped
    assert all(s is not None and 1 <= s < 6 for s in stopped.values()), stopped
    assert not preemption.requested(0)  # the flag went with the loops
    again, hist_again, _ = replicas.train_groups(
        init, step, [0, 1], loaders(), 6, concurrent=2, checkpoint_dir=ckpt, **kw
    )
    _leaves_equal(one_by_one, again)
    assert hist_again == hist
    with pytest.raises(RuntimeError, match="simulated crash"):
        replicas.train_groups(
            init, step, [0, 1], loaders(CrashAt, crash=3), 6, concurrent=2, **kw
        )
    # a failure wins over a stop: the stopped run is saved, the failed one would fail again;
    # the signal lands on the stopped run's thread, not on the main thread that handles it
    signals = HeldAt(*toy, 16, seed=0, at=2, signal_at=1, own_thread=True)
    failing = [signals, CrashAt(*toy, 16, seed=1, crash=0)]
    with pytest.raises(RuntimeError, match="simulated crash"):
        replicas.train_groups(
            init, step, [0, 1], failing, 6, concurrent=2, checkpoint_dir=tmp_path / "f", **kw
        )
    assert checkpoint.manager(tmp_path / "f" / "seeds-0").latest_step() in (2, 3)
    with pytest.raises(ValueError, match="concurrent"):
        replicas.train_groups(init, step, [0, 1], loaders(), 6, concurrent=0, **kw)


def test_waits_hear_signals_that_land_on_another_thread():
    """A signal the kernel hands to a worker thread: the main thread, waiting on that worker,
    runs the handler while the worker still runs (a plain `future.result()` would not wake
    until the worker ends, here after 30 s)."""
    from concurrent.futures import ThreadPoolExecutor

    from tacmae_jax import waiting

    heard = threading.Event()

    def worker():
        time.sleep(0.2)  # the main thread is waiting by now (else it would run the handler
        signal.pthread_kill(threading.get_ident(), signal.SIGUSR1)  # before it waits)
        return heard.wait(timeout=30)

    previous = signal.signal(signal.SIGUSR1, lambda *_: heard.set())
    try:
        with ThreadPoolExecutor(1) as pool:
            assert waiting.result(pool.submit(worker)) is True
            heard.clear()
            future = pool.submit(worker)
            waiting.wait([future])
            assert future.result() is True
    finally:
        signal.signal(signal.SIGUSR1, previous)


def test_runs_evaluated_side_by_side_stop_together_and_resume(
    configs_dir, tiny_data_dir, tmp_path, monkeypatch, capsys
):
    """A job's runs after its first are evaluated two at a time on threads: the same numbers
    as one after another; a SIGTERM while they run stops both after their current batch
    (exit 75, one line, no result written), and the same command finishes the job."""
    from tacmae_jax.evaluation import protocol
    from tacmae_jax.experiments import groups

    def argv(work, *extra):
        return ["experiment", "--config", str(configs_dir / "tiny.py"), "--workdir",
                str(work), "--data", str(tiny_data_dir), "--quiet", "--only", "vit",
                "--set", "experiment.seeds=3", "--set", "train.steps=6", *extra]

    assert cli.main(argv(tmp_path / "seq", "--set", "experiment.concurrent_runs=1")) == 0
    monkeypatch.setattr(groups, "concurrent_evaluations", lambda cfg: 2)
    real, threads = protocol.evaluate_loaded, set()

    def stopping(model, params, data, ecfg, where):
        threads.add(threading.current_thread().name)
        if where.endswith("seed2"):  # the second of the pair asks for the stop, then works
            os.kill(os.getpid(), signal.SIGTERM)
            t0 = time.monotonic()
            while not preemption.requested(0) and time.monotonic() - t0 < 60:
                time.sleep(0.005)
        return real(model, params, data, ecfg, where)

    monkeypatch.setattr(protocol, "evaluate_loaded", stopping)
    capsys.readouterr()
    work = tmp_path / "side"
    assert cli.main(argv(work)) == PREEMPTED_EXIT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "SIGTERM" in err[0] and "run the same command" in err[0], err
    assert len(threads) == 3 and not (work / "runs" / "vit" / "result.json").exists()
    monkeypatch.setattr(protocol, "evaluate_loaded", real)
    assert cli.main(argv(work)) == 0
    side, seq = (
        json.loads((w / "runs" / "vit" / "result.json").read_text())["seeds"]
        for w in (work, tmp_path / "seq")
    )
    for a, b in zip(side, seq, strict=True):
        assert a["modes"] == b["modes"] and a["seed"] == b["seed"]


def _interrupting(real, again: bool = False):
    """`real`, with a Ctrl-C arriving as it starts (mid-write); with `again`, only a second
    one (while a first is pending: the stop's own save, not a scheduled one before it)."""

    def write(*a, **k):
        if not again or preemption.requested(0):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)  # the handler runs here, inside the write
        return real(*a, **k)

    return write


def test_ctrl_c_twice_does_not_cut_a_checkpoint_short(fit_cfg, toy, tmp_path, monkeypatch):
    """The second Ctrl-C lands in the stop's own save: the save completes and the run stops
    with it (orbax's writer threads do not survive an interrupt between them)."""
    monkeypatch.setattr(checkpoint, "_save", _interrupting(checkpoint._save, again=True))
    work = tmp_path / "run"
    with pytest.raises(Preempted, match="SIGINT after step 4"):
        loop.fit(fit_cfg, work, SignalAt(*toy, 16, at=3, signum=signal.SIGINT), **KW)
    assert sorted(p.name for p in (work / "checkpoints").iterdir()) == ["3", "4"]  # no tmp
    assert fs.verify_manifest(work / "checkpoints" / "4") is None
    monkeypatch.undo()
    assert loop.fit(fit_cfg, work, ArrayLoader(*toy, 16), **KW).resumed_from == 4


def test_a_signal_during_an_export_waits_for_it(uninterrupted, tmp_path, monkeypatch):
    """Outside a training loop a signal stops at once, but not in the middle of a write."""
    run = tmp_path / "run"
    monkeypatch.setattr(checkpoint, "_write_export", _interrupting(checkpoint._write_export))
    with preemption.handle_signals(), pytest.raises(Preempted, match="stopped by SIGINT"):
        checkpoint.export_model(run, uninterrupted.model, uninterrupted.state.params)
    _, params, meta = checkpoint.load_export(run)  # complete: it loads
    assert meta["num_classes"] == KW["num_classes"]
    _leaves_equal(params["encoder"], uninterrupted.state.params["encoder"])


def test_a_loop_stopping_closes_its_batches_whatever_the_signals():
    closed = []

    def batches():
        try:
            yield 1
        finally:  # a prefetch thread's join, with Ctrl-C pressed again meanwhile
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            closed.append(True)

    with preemption.steps(), pytest.raises(Preempted, match="after step 1"):
        with preemption.closing(batches()) as it:
            next(it)
            os.kill(os.getpid(), signal.SIGINT)  # the first: stop after this step
            time.sleep(0.01)
            assert preemption.requested(1)
            raise preemption.saved(1, "somewhere")
    assert closed == [True]


def test_signal_outside_a_training_loop_stops_at_once():
    with preemption.handle_signals(), pytest.raises(Preempted, match="SIGTERM"):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_stop_raised_where_python_swallows_it_comes_again():
    # The handler raises where the main thread is; in a garbage-collector callback (JAX runs
    # one at every collection) or a `__del__` Python prints that as "ignored" and goes on, and
    # the run finished as if no signal had come (exit 0). It is sent again and stops here.
    import gc

    sent = []

    def signal_inside_a_collection(phase, info):
        if phase == "start" and not sent:
            sent.append(True)
            os.kill(os.getpid(), signal.SIGTERM)  # handled at once, inside this callback

    previous = sys.unraisablehook
    back = []  # when the collection had ended (0.1-1.4 s in a full test run), if the stop
    with preemption.handle_signals(), pytest.raises(Preempted, match="SIGTERM"):  # had not
        gc.callbacks.append(signal_inside_a_collection)  # landed already, in a callback of it
        try:
            gc.collect()
            assert sent
            back.append(time.perf_counter())
            for _ in range(500):  # ordinary code, where the stop sent again lands
                time.sleep(0.01)
        finally:
            gc.callbacks.remove(signal_inside_a_collection)
    assert not back or time.perf_counter() - back[0] < 1.0
    assert sys.unraisablehook is previous  # the hook is the caller's again


def test_a_stop_that_lands_inside_the_hook_is_sent_again():
    # Python drops what `sys.unraisablehook` raises ("Exception ignored in sys.unraisablehook").
    # A stop that lands while the hook runs (seen: it waited on a thread it had started) is
    # sent again rather than raised there; here it lands in the report's next hook.
    import types

    landed = []

    def next_hook(unraisable):
        os.kill(os.getpid(), signal.SIGTERM)  # handled at once, inside the hook
        landed.append(True)

    t0 = time.perf_counter()
    with preemption.handle_signals():
        hook = preemption._redelivering(next_hook)
        hook(types.SimpleNamespace(exc_value=ValueError("another report")))  # returns
        assert landed
        with pytest.raises(Preempted, match="SIGTERM"):
            time.sleep(5)  # where the stop sent again lands
    assert time.perf_counter() - t0 < 2.0


def test_a_stop_sent_again_belongs_to_its_block():
    # A stop still to be sent again when its block ends is dropped, not raised in the next.
    with preemption.handle_signals():
        state = preemption._State
        preemption._RESEND.put((signal.SIGTERM, state.blocks, state.handled))
    with preemption.handle_signals():
        time.sleep(0.3)  # nothing comes


def test_a_stop_queued_twice_raises_once():
    # The handler inside the hook queues the stop, and the hook queues the same stop: it is
    # raised once, not a second time in the code that handles the first.
    with preemption.handle_signals():
        state = preemption._State
        for _ in range(2):
            preemption._RESEND.put((signal.SIGTERM, state.blocks, state.handled))
        with pytest.raises(Preempted, match="SIGTERM"):
            for _ in range(200):
                time.sleep(0.01)
        for _ in range(50):  # nothing more comes
            time.sleep(0.01)


# --- failed writes -------------------------------------------------------------------------


def _enospc(*a, **k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_full_disk_while_checkpointing_keeps_previous(fit_cfg, toy, tmp_path, monkeypatch):
    real = ocp.CheckpointManager.save

    def save(self, step, *a, **k):
        if step == 6:
            _enospc()
        return real(self, step, *a, **k)

    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    with pytest.raises(TacMAEError, match="checkpoint 6.*No space left on device") as e:
        loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert "\n" not in str(e.value)
    ckpts = tmp_path / "run" / "checkpoints"
    assert sorted(p.name for p in ckpts.iterdir()) == ["3"]
    assert fs.verify_manifest(ckpts / "3") is None


def test_a_file_where_the_checkpoints_go_stops_the_run_before_it_trains(
    fit_cfg, toy, tmp_path
):
    # A crashed run whose checkpoints folder was replaced by a file (a user's mistake, a sync
    # tool): resuming names the path at once, instead of training to the first save.
    ckpts = _crashed_run(fit_cfg, toy, tmp_path / "run")
    shutil.rmtree(ckpts)
    ckpts.write_text("not checkpoints")
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    with pytest.raises(TacMAEError, match="checkpoints: not a folder, where the run keeps") as e:
        loop.fit(fit_cfg, tmp_path / "run", ArrayLoader(*toy, 16), **KW)
    assert "\n" not in str(e.value)
    assert (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() == lines
    assert ckpts.read_text() == "not checkpoints"


def test_failed_export_keeps_previous(uninterrupted, tmp_path, monkeypatch):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(uninterrupted.workdir, run)
    _, before, _ = checkpoint.load_export(run)
    monkeypatch.setattr(ocp.StandardCheckpointer, "save", _enospc)
    params = jax.tree_util.tree_map(lambda x: x + 1, uninterrupted.state.params)
    with pytest.raises(TacMAEError, match="No space left on device"):
        checkpoint.export_model(run, uninterrupted.model, params)
    _, after, _ = checkpoint.load_export(run)
    _leaves_equal(before, after)
    assert sorted(p.name for p in run.iterdir() if p.name.startswith("export")) == ["export"]


def test_storage_errors_read_as_their_os_error():
    """orbax's storage (tensorstore) reports a full disk as a ValueError whose text carries
    the OS error code; the one-line errors name the OS error, as for a plain OSError."""
    full = ValueError(
        'RESOURCE_EXHAUSTED: Error writing local file "/run/export.partial/head.orbax-'
        'checkpoint-tmp/_sharding": Failed writing: "/run/export.partial/head.orbax-checkpoint-'
        "tmp/_sharding.__lock\": Failed to write 2957 bytes to file 8: No space left on device "
        "[os_error_code='28']"
    )
    assert fs.reason(full) == os.strerror(errno.ENOSPC)
    gone = ValueError(
        'NOT_FOUND: Error reading local file "/run/checkpoints/3/state/d/ab12": '
        "[os_error_code=2]"
    )
    assert fs.reason(gone) == f"{os.strerror(errno.ENOENT)}: /run/checkpoints/3/state/d/ab12"
    assert fs.reason(OSError(errno.EACCES, os.strerror(errno.EACCES))) == os.strerror(errno.EACCES)
    assert fs.reason(ValueError("bad shape\nmore")) == "bad shape"


def test_failed_file_write_keeps_previous(tmp_path, monkeypatch):
    path = tmp_path / "report.md"
    fs.write_text(path, "old, complete")
    monkeypatch.setattr(os, "fsync", _enospc)
    with pytest.raises(TacMAEError, match=r"report.md: No space left on device"):
        fs.write_text(path, "new")
    assert path.read_text() == "old, complete"
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"]


def test_failed_dataset_write_keeps_previous(tiny_cfg, tiny_data_dir, tmp_path, monkeypatch):
    import shutil

    from tacmae_jax import data, sim

    out = tmp_path / "ds"
    shutil.copytree(tiny_data_dir, out)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    _disk_fills_after(monkeypatch, 5)  # images
    full = r"\.png: could not be written \(No space left on device\)"
    with pytest.raises(TacMAEError, match=full):
        sim.synthesize(tiny_cfg, out, progress=False, overwrite=True)
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    data.load_dataset(out)


# --- one run per folder, and the path cases --------------------------------------------------

HOLDER = "import sys, time\nfrom tacmae_jax import fs\nwith fs.run_lock(sys.argv[1]):\n" \
         "    print('locked', flush=True)\n    time.sleep(120)\n"


def _pretrain_argv(configs_dir, workdir, *extra):
    return ["pretrain", "--config", str(configs_dir / "tiny.py"), "--workdir", str(workdir),
            "--quiet", *extra]


def test_second_run_on_a_folder_refused_and_stale_lock_ignored(configs_dir, tmp_path, capsys):
    workdir = tmp_path / "run"
    workdir.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(workdir)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert cli.main(_pretrain_argv(configs_dir, workdir)) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert f"in use by process {holder.pid}" in err
        with pytest.raises(TacMAEError, match="in use"):
            with fs.run_lock(workdir):
                pass
    finally:
        holder.kill()
        holder.wait()
    # the killed holder left its lock file behind; it does not block
    assert (workdir / fs.LOCK_FILE).exists()
    with fs.run_lock(workdir):
        with fs.run_lock(workdir):  # re-entrant in one process
            pass


@pytest.mark.parametrize("command", ["pretrain", "experiment", "transfer", "synth", "prepare"])
def test_unusable_paths_are_one_line_errors(command, configs_dir, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a run")
    option = "--out" if command in ("synth", "prepare") else "--workdir"
    base = {
        "pretrain": ["pretrain", "--config", str(configs_dir / "tiny.py")],
        "experiment": ["experiment", "--config", str(configs_dir / "tiny.py")],
        "transfer": ["transfer", "--encoder", str(tmp_path)],
        "synth": ["synth"],
        "prepare": ["prepare", "--src", str(tmp_path)],
    }[command]
    cases = {
        afile: "is a file",
        tmp_path / "missing" / "run": "parent folder .* does not exist",
        afile / "run": "parent folder .* is not a folder",
        foreign: "not a tacmae run",
    }
    for path, message in cases.items():
        assert cli.main([*base, option, str(path)]) == 2, path
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and f"{option} {path}" in err, err
        assert __import__("re").search(message, err), err
    assert (foreign / "notes.txt").read_text() == "not a run"
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def test_overwrite_never_replaces_a_foreign_folder(tiny_cfg, tmp_path):
    from tacmae_jax import sim

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("years of work")
    with pytest.raises(TacMAEError, match="not a data set"):
        sim.synthesize(tiny_cfg, foreign, progress=False, overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "years of work"


def _folder(path: Path, *entries: str) -> Path:
    """A folder holding these entries (a name with a dot is a file, else a folder)."""
    path.mkdir()
    for e in entries:
        (path / e).write_text("{}") if "." in e else (path / e).mkdir()
    return path


def test_each_command_refuses_another_commands_folder(configs_dir, tmp_path, capsys):
    """A pretraining run written into a data set went with it on `synth --overwrite`; one
    written into an experiment folder was taken for its encoders by `transfer`."""
    folders = {
        fs.DATA_SET: _folder(tmp_path / "data", "dataset.json", "images"),
        fs.PRETRAIN: _folder(tmp_path / "pre", "config.json", "checkpoints", "metrics.jsonl"),
        fs.EXPERIMENT: _folder(tmp_path / "exp", "config.json", "runs", "timing.json"),
        fs.TRANSFER: _folder(tmp_path / "tra", "config.json", "models", "objects"),
    }
    tiny = str(configs_dir / "tiny.py")
    commands = {
        fs.DATA_SET: (["synth", "--config", tiny], "--out"),
        fs.PRETRAIN: (["pretrain", "--config", tiny, "--quiet"], "--workdir"),
        fs.EXPERIMENT: (["experiment", "--config", tiny, "--quiet"], "--workdir"),
        fs.TRANSFER: (["transfer", "--encoder", str(tmp_path), "--quiet"], "--workdir"),
    }
    before = {k: sorted(p.name for p in f.iterdir()) for k, f in folders.items()}
    for kind, (argv, option) in commands.items():
        for other, folder in folders.items():
            if other == kind:
                assert fs.check_run_dir(folder, kind=kind) == folder
                continue
            assert cli.main([*argv, option, str(folder)]) == 2
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1, err
            assert f"{option} {folder}: holds a tacmae {other} (" in err and kind in err, err
            assert f"), not {'an' if kind == 'experiment' else 'a'} {kind}; " in err, err
    assert {k: sorted(p.name for p in f.iterdir()) for k, f in folders.items()} == before
    assert fs.folder_kinds(tmp_path / "nothing") == {}
    assert fs.folder_kinds(_folder(tmp_path / "fresh", "config.json")) == {}  # not yet trained


def test_overwrite_never_replaces_a_run_kept_in_a_data_set(tiny_cfg, tiny_data_dir, tmp_path):
    from tacmae_jax import sim

    for entry in ("checkpoints", "config.json"):
        ds = tmp_path / entry.replace(".", "_")
        shutil.copytree(tiny_data_dir, ds)
        _ = (ds / entry).write_text("{}") if "." in entry else (ds / entry).mkdir()
        before = sorted(p.name for p in ds.iterdir())
        with pytest.raises(TacMAEError, match=f"besides the data set \\('{entry}'\\)"):
            sim.synthesize(tiny_cfg, ds, progress=False, overwrite=True)
        assert sorted(p.name for p in ds.iterdir()) == before


def test_a_folder_a_refused_run_left_takes_the_corrected_config(tiny_cfg, tiny_data_dir, tmp_path):
    """A run refused after it wrote its records (a data set of other images) leaves only
    them; the corrected command uses the folder. Once anything else is there, it is refused."""
    run = tmp_path / "run"
    run.mkdir()
    other = config.replace(tiny_cfg, train={"steps": 3})
    checkpoint.write_config(run, other)
    checkpoint.write_config(run, tiny_cfg)  # only records: replaced
    assert config.from_record(json.loads((run / "config.json").read_text())) == tiny_cfg
    (run / "metrics.jsonl").write_text("")
    with pytest.raises(TacMAEError, match="holds a different config"):
        checkpoint.write_config(run, other)
    (run / "metrics.jsonl").unlink()
    checkpoint.write_data_record(run, tiny_data_dir)
    elsewhere = tmp_path / "copy"
    shutil.copytree(tiny_data_dir, elsewhere)
    rows = (elsewhere / "manifest.csv").read_text().splitlines(keepends=True)
    (elsewhere / "manifest.csv").write_text("".join(rows[:-1]))  # another data set
    checkpoint.write_data_record(run, elsewhere)  # only records: replaced
    assert json.loads((run / "data.json").read_text())["path"] == str(elsewhere.absolute())
    (run / "data").mkdir()  # the run's own simulated data set is one of its records
    checkpoint.write_config(run, other)
    (run / "checkpoints").mkdir()
    with pytest.raises(TacMAEError, match="trained on another data set"):
        checkpoint.write_data_record(run, tiny_data_dir)


def test_a_corrected_command_reuses_the_folder_of_a_refused_one(
    configs_dir, tiny_data_dir, tmp_path, capsys
):
    """The whole path: `pretrain` refused for a data set of other images (after it wrote its
    records), then the same folder with the image size put right trains."""
    argv = _pretrain_argv(configs_dir, tmp_path / "run", "--data", str(tiny_data_dir),
                          "--set", "train.steps=2")  # fmt: skip
    assert cli.main([*argv, "--set", "data.image_size=[48,48]"]) == 2
    assert "the config wants 48x48x3" in capsys.readouterr().err
    assert cli.main(argv) == 0
    assert (tmp_path / "run" / "export").is_dir()


def test_workdir_checks_accept_run_folders(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / ".nfs0001").write_text("")  # hidden files are not foreign
    assert fs.check_run_dir(run) == run
    (run / "config.json").write_text(json.dumps({}))
    (run / "slurm-1.out").write_text("log")  # a run folder may hold the user's files too
    assert fs.check_run_dir(run) == run


def test_library_callers_get_missing_parents_created(tmp_path):
    deep = tmp_path / "runs" / "a" / "b"
    with pytest.raises(TacMAEError, match="does not exist"):
        fs.check_run_dir(deep)  # the CLI's check
    with fs.use_run_dir(deep):  # pretrain() / run_experiment() from Python or a notebook
        assert deep.is_dir()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(TacMAEError, match="is not a folder"):
        fs.check_run_dir(tmp_path / "afile" / "a" / "b", parents=True)


# --- damaged records and bookkeeping --------------------------------------------------------


@pytest.mark.parametrize("text", ["{garb", "[1, 2]", "\udcff"])
def test_a_damaged_record_of_finished_work_is_moved_aside_and_redone(tmp_path, capsys, text):
    path = tmp_path / "result.json"
    path.write_text(text, errors="surrogateescape")
    assert fs.read_cached_json(path, "redoing job vit") is None
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "result.json is unreadable" in err, err
    assert err.endswith("redoing job vit")
    kept = list(tmp_path.glob("result.json.damaged-*"))  # kept for the user, not deleted
    assert not path.exists() and len(kept) == 1
    assert kept[0].read_bytes() == text.encode(errors="surrogateescape")
    path.write_text('{"job": "vit"}')
    assert fs.read_cached_json(path, "x") == {"job": "vit"}
    assert fs.read_cached_json(tmp_path / "absent.json", "x") is None


@pytest.mark.parametrize("text,needle", [("{garb", "unreadable"), ("[]", "not a config record")])
def test_a_damaged_run_config_is_one_line(tmp_path, tiny_cfg, text, needle):
    from tacmae_jax.inference import Classifier

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(text)
    (run / "checkpoints").mkdir()  # a run that has trained (records alone are replaced)
    with pytest.raises(TacMAEError, match=needle) as e:
        checkpoint.write_config(run, tiny_cfg)
    assert "\n" not in str(e.value) and "new --workdir" in str(e.value)
    with pytest.raises(TacMAEError, match=needle):
        checkpoint.read_config(run)
    with pytest.raises(TacMAEError):  # never a silent guess at the run's preprocessing
        Classifier.load(run)


def test_an_error_prints_below_the_progress_bar_it_cut_short(
    tmp_path, monkeypatch, capsys, configs_dir
):
    """The disk fills while `tacmae synth` shows its bar (found by a user trial: the one line
    was glued onto the bar's line, `synth:  54%|... 13/24 [...]tacmae synth: error: ...`, and
    the bar drawn again below it when it was collected, so a terminal's last line was the bar)."""
    _disk_fills_after(monkeypatch, 5)  # images
    argv = ["synth", "--config", str(configs_dir / "tiny.py"), "--out", str(tmp_path / "ds"),
            "--workers", "1"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "synth: " in err  # the bar was drawn
    last = err.splitlines()[-1]
    assert last.startswith("tacmae synth: error: ") and "No space left" in last, err[-600:]


def test_a_full_disk_names_the_data_set_file(tmp_path, monkeypatch):
    from tacmae_jax.data import writer

    def full(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Path, "write_bytes", full)
    monkeypatch.setattr(Path, "write_text", full)
    target = tmp_path / "frames" / "0001.png"
    with pytest.raises(TacMAEError, match=r"frames/0001.png: could not be written \(No space"):
        writer._write_png(target, np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(TacMAEError, match=r"manifest.csv: could not be written"):
        writer._write_text(tmp_path / "manifest.csv", "x")


def test_orbax_background_write_errors_are_left_to_the_one_line_report():
    import logging

    f = checkpoint.OrbaxWriteErrors()

    def record(name, path, msg, *args):
        return logging.LogRecord(name, logging.ERROR, path, 1, msg, args, None)

    orbax_py = "/x/site-packages/orbax/checkpoint/_src/futures/future.py"
    assert not f.filter(
        record("absl", orbax_py, "%s _SignalingThread.run() raised an exception: %s", "t", "ENOSPC")
    )
    # an async save's failed commit (a real full disk under `export_model`: 91 lines)
    commit = "/x/site-packages/orbax/checkpoint/_src/checkpointers/async_checkpointer.py"
    assert not f.filter(
        record(
            "absl",
            commit,
            "[process=0] Failed to run 2 Handler Commit operations or the Commit callback in "
            "background save thread, directory: /run/export.partial/encoder",
        )
    )
    assert f.filter(
        record("absl", commit, "[process=0] Background save thread was cancelled cleanly.")
    )
    task = "<Task finished coro=<async_serialize() defined at /x/orbax/checkpoint/s.py:1>>"
    assert not f.filter(
        record(
            "asyncio",
            "/py/asyncio/base_events.py",
            "Task exception was never retrieved\nfuture: %s",
            task,
        )
    )
    # a failed restore's read task: asyncio's own wrapper around a tensorstore future, whose
    # exception alone names tensorstore (seen in CI: one such record broke the one-line error)
    read = (
        "<Task finished name='Task-278' coro=<_wrap_awaitable() defined at /py/asyncio/tasks.py"
        ":687> exception=ValueError('DATA_LOSS: Error opening \"zarr\" driver: ... "
        "[tensorstore_spec=\\'{...}\\']')>"
    )
    lost = "Task exception was never retrieved\nfuture: %s"
    assert not f.filter(record("asyncio", "/py/asyncio/base_events.py", lost, read))
    # ... or whose traceback passes through orbax's code
    def raised_in(filename):
        namespace = {}
        code = compile("def read():\n    raise ValueError('DATA_LOSS')\n", filename, "exec")
        exec(code, namespace)
        try:
            namespace["read"]()
        except ValueError as e:
            return e
    exc = raised_in("/x/site-packages/orbax/checkpoint/_src/serialization/serialization.py")
    r = record("asyncio", "/py/asyncio/base_events.py", lost, "<Task wrapped>")
    r.exc_info = (type(exc), exc, exc.__traceback__)
    assert not f.filter(r)
    mine = raised_in("/x/my_robot/driver.py")
    r = record("asyncio", "/py/asyncio/base_events.py", lost, "<Task wrapped>")
    r.exc_info = (type(mine), mine, mine.__traceback__)
    assert f.filter(r)
    # everything else still reaches the log
    assert f.filter(record("absl", orbax_py, "Saving checkpoint at step %d", 3))
    assert f.filter(
        record(
            "asyncio",
            "/py/asyncio/base_events.py",
            "Task exception was never retrieved\nfuture: %s",
            "<Task mine>",
        )
    )
    assert f.filter(record("absl", "/x/tacmae_jax/train/loop.py", "raised an exception"))


def test_unreadable_checkpoints_behind_no_manifest_are_one_line(
    configs_dir, tiny_data_dir, tmp_path
):
    """Damaged data that no manifest guards (a checkpoint from before manifests): orbax's
    failed reads leave tensorstore's threads posting to a closed event loop, each reported
    as a traceback, unless those reports are dropped (`checkpoint.closed_loop_reports`, in
    place from the first checkpoint the library opens: the CLI and a library caller alike)."""
    work = tmp_path / "run"
    argv = ["-m", "tacmae_jax.cli", "pretrain", "--config", str(configs_dir / "tiny.py"),
            "--workdir", str(work), "--data", str(tiny_data_dir), "--quiet",
            "--set", "train.steps=4", "--set", "train.ckpt_every=2"]
    subprocess.run([sys.executable, *argv], check=True, capture_output=True, timeout=300)
    for ckpt in (work / "checkpoints").iterdir():
        (ckpt / fs.MANIFEST_FILE).unlink()
        for p in (ckpt / "state").rglob("*"):
            if p.is_file() and p.parent.name == "d":
                p.write_bytes(b"\0" * p.stat().st_size)
    shutil.rmtree(work / "export")  # not finished: the run restores to continue
    shutil.copytree(work, tmp_path / "run_lib")  # the CLI moves its damaged checkpoints aside
    done = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "none of the 2 checkpoints" in done.stderr, (
        done.stderr[:2000]
    )
    # the same from Python: the library's own call, its one error, no background reports
    code = (
        "import sys\n"
        "from tacmae_jax import load_config\n"
        "from tacmae_jax.errors import TacMAEError\n"
        "from tacmae_jax.train.loop import pretrain\n"
        f"cfg = load_config({str(configs_dir / 'tiny.py')!r}, [{argv[-3]!r}, {argv[-1]!r}])\n"
        f"try: pretrain(cfg, {str(tmp_path / 'run_lib')!r}, data_dir={str(tiny_data_dir)!r},"
        " progress=False)\n"
        "except TacMAEError as e: print('error:', e, file=sys.stderr)\n"
    )
    lib = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert lib.stderr.count("\n") == 1 and "none of the 2 checkpoints" in lib.stderr, (
        lib.stderr[:2000]
    )
    passed = []  # only those reports are dropped
    hook = checkpoint.closed_loop_reports(passed.append)
    for exc in (RuntimeError("Event loop is closed"), RuntimeError("other"), ValueError("x")):
        hook(SimpleNamespace(exc_value=exc))
    assert [str(u.exc_value) for u in passed] == ["other", "x"]


def test_an_interrupted_synth_says_to_start_again(monkeypatch, tmp_path, capsys, configs_dir):
    # a data set is written whole or not at all, so "continue" would promise what it cannot
    from tacmae_jax import sim

    def stopped(*args, **kwargs):
        raise Preempted(preemption._AT_ONCE.format("SIGINT"), signal_name="SIGINT")

    monkeypatch.setattr(sim, "synthesize", stopped)
    out = tmp_path / "ds"
    argv = ["synth", "--config", str(configs_dir / "tiny.py"), "--out", str(out), "--quiet"]
    assert cli.main(argv) == PREEMPTED_EXIT
    err = capsys.readouterr().err.strip()
    assert err == (
        f"tacmae synth: stopped by SIGINT: no data set written to {out} (a data set is "
        "written whole); run the same command to start again"
    )


@pytest.mark.parametrize("command", ["calibrate-contact", "probe"])
def test_an_interrupted_calibration_or_probe_says_to_start_again(
    monkeypatch, tmp_path, capsys, command
):
    # both write their one file at the end, so there is nothing to continue from
    from tacmae_jax.data import calibrate
    from tacmae_jax.evaluation import protocol

    def stopped(*args, **kwargs):
        raise Preempted(preemption._AT_ONCE.format("SIGTERM"), signal_name="SIGTERM")

    monkeypatch.setattr(calibrate, "read_folder", lambda src: ([], None, []))
    monkeypatch.setattr(calibrate, "calibrate", stopped)
    monkeypatch.setattr(protocol, "probe_run", stopped)
    out = tmp_path / "contact.json"
    argv = {
        "calibrate-contact": [command, "--src", str(tmp_path), "--out", str(out)],
        "probe": [command, "--workdir", str(tmp_path)],
    }[command]
    assert cli.main(argv) == PREEMPTED_EXIT
    err = capsys.readouterr().err.strip()
    where = {"calibrate-contact": f"calibration written to {out}",
             "probe": f"probe.json written to {tmp_path}"}[command]
    assert err == (
        f"tacmae {command}: stopped by SIGTERM: no {where}; run the same command to start again"
    )
    assert not out.exists() and not (tmp_path / "probe.json").exists()


def test_output_files_are_checked_before_any_work(tmp_path, capsys, configs_dir):
    # a calibration or a preview sheet is written at the end: a path that cannot take it is
    # refused in one line first, not after minutes of fitting or simulating
    (tmp_path / "afile").write_text("x")
    (tmp_path / "folder").mkdir()
    bad = {
        tmp_path / "nowhere" / "c.json": "its parent folder {} does not exist",
        tmp_path / "afile" / "c.json": "its parent folder {} is not a folder",
        tmp_path / "folder": "is a folder, not a file",
    }
    for path, why in bad.items():
        with pytest.raises(TacMAEError) as e:
            fs.check_output_file(path, "--out")
        assert str(e.value) == f"--out {path}: " + why.format(path.absolute().parent), e.value
    for ok in (tmp_path / "new.json", tmp_path / "afile"):  # a new file, or one replaced
        assert fs.check_output_file(ok, "--out") == ok
    # the CLI checks the output first: the source folder (empty: an error of its own) is not
    # read, and nothing is made where the output was to go
    argv = ["calibrate-contact", "--src", str(tmp_path / "folder"), "--out",
            str(tmp_path / "nowhere" / "c.json")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tacmae calibrate-contact: error: --out"), err
    assert not (tmp_path / "nowhere").exists()
    out = tmp_path / "ds"
    argv = ["synth", "--config", str(configs_dir / "tiny.py"), "--out", str(out), "--quiet",
            "--preview", str(tmp_path / "nowhere" / "p.png")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tacmae synth: error: --preview") and len(err.splitlines()) == 1, err
    assert not out.exists()


# A SIGTERM that lands while XLA compiles an evaluation program (sent from a thread once the
# compile has started, as a cluster's would arrive): the run stops with its one line, and the
# process must then exit 75, not crash in the interpreter's teardown (it did: 139, every time).
_SIGNAL_MID_COMPILE = """
import os, signal, sys, threading, time
import jax._src.compiler as compiler
from tacmae_jax import cli

original, sent = compiler.backend_compile_and_load, []

def _within(name):
    f = sys._getframe()
    while f is not None and f.f_code.co_name != name:
        f = f.f_back
    return f is not None

compiling = []

def kill():
    time.sleep(0.05)
    if compiling:  # whether XLA was still compiling when the signal went
        sys.stderr.write("signal sent mid-compile\\n")
        sys.stderr.flush()
    os.kill(os.getpid(), signal.SIGTERM)

def compile_with_a_signal(*args, **kwargs):
    if not sent and _within("extract_visible"):
        sent.append(True)
        threading.Thread(target=kill, daemon=True).start()
    compiling.append(True)
    try:
        return original(*args, **kwargs)
    finally:
        compiling.pop()

compiler.backend_compile_and_load = compile_with_a_signal
sys.argv = ["tacmae", "probe", "--workdir", sys.argv[1]]
cli.run()
"""


def test_a_stop_during_a_compile_exits_75_not_a_crash(tiny_run, tmp_path):
    import tomllib

    import jax._src.compiler as compiler

    if not hasattr(compiler, "backend_compile_and_load"):
        pytest.skip("this JAX compiles through another function")
    run = tmp_path / "run"
    shutil.copytree(tiny_run[0], run)
    (run / "probe.json").unlink(missing_ok=True)
    script = tmp_path / "stop_mid_compile.py"
    script.write_text(_SIGNAL_MID_COMPILE)
    # every program compiles, at XLA's own level (the suite's -O0 compiles too fast to be hit)
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "optimization_level" not in f]
    env = {**os.environ, "JAX_ENABLE_COMPILATION_CACHE": "false", "XLA_FLAGS": " ".join(flags)}
    p = subprocess.run(
        [sys.executable, str(script), str(run)],
        env=env, capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == PREEMPTED_EXIT, p.stderr[-2000:]
    if "signal sent mid-compile" not in p.stderr:
        pytest.skip("the compile ended before the signal came: nothing to test on this machine")
    assert p.stderr.strip().splitlines()[-1] == (
        f"tacmae probe: stopped by SIGTERM: no probe.json written to {run}; "
        "run the same command to start again"
    )
    assert not (run / "probe.json").exists()
    scripts = tomllib.loads((TESTS.parent / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["tacmae"] == "tacmae_jax.cli:run"  # the command is `run`, not `main`
