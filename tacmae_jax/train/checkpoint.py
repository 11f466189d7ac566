"""Orbax checkpoints: the full train state every K steps, and the exported encoder.

Layout of a workdir:
    config.json            the run's full config (a resumed run must match it)
    data.json              the data set it trains on: path and fingerprint (likewise)
    checkpoints/<step>/    orbax CheckpointManager: {"state": TrainState, "meta": JSON}
    export/                written when training ends: model.json and the encoder, head and
                           decoder params as separate orbax items (restore only what you use)
    damaged/               checkpoints that failed to restore, moved aside (never deleted)

Orbax writes each checkpoint to a temporary folder and renames it when complete, so a run
killed mid-save leaves no checkpoint that restores as valid. Checkpoints and exports also
carry a SHA-256 manifest (`fs.write_manifest`), so a file truncated or altered later is
named before anything restores. `restore_latest` restores the newest checkpoint that is
intact. The data position and the PRNG position are both pure functions of the step (see
`data.TrainLoader`, `train.step`), so the step in `meta` is all a resumed run needs.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from tacmae_jax import fs
from tacmae_jax.config import Config, ModelConfig, build_group, from_record
from tacmae_jax.errors import TacMAEError
from tacmae_jax.models.tacmae import Params, TacMAE
from tacmae_jax.train import preemption
from tacmae_jax.train.state import TrainState

CONFIG_FILE = "config.json"
DATA_FILE = "data.json"
EXPORT_DIR = "export"
MODEL_FILE = "model.json"
DAMAGED_DIR = "damaged"
ORBAX_METADATA = "_CHECKPOINT_METADATA"  # orbax writes it into every step it finishes


class OrbaxWriteErrors(logging.Filter):
    """Drops the logs of a failed checkpoint write's background work: orbax's record of each
    failed writer thread, of its failed background commit (an async save's; it keeps the
    exception for the waiting caller) and asyncio's of each failed write task (a traceback
    each, hundreds of lines on a full disk). The save raises as well, in one line naming the
    checkpoint and the reason (`save`, `export_model`, `save_params`). Also orbax's warning
    about a step folder without its metadata file, or with one it cannot read or parse (cut
    short, zeroed: the error quotes the whole file), which `restore_latest` reports in its own
    line as it moves that folder aside."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = str(record.msg)
        if "orbax" in record.pathname and (
            "raised an exception" in text
            or "in background save thread" in text
            or text.startswith(_METADATA_PROBLEMS)  # `restore` says it in its line
        ):
            return False
        lost_task = record.name == "asyncio" and "never retrieved" in text
        return not (lost_task and _from_checkpoint_io(record))


_METADATA_PROBLEMS = (
    "Metadata file does not exist",
    "Failed to read Metadata file",
    "Failed to json parse Metadata file",
)
_CHECKPOINT_IO = ("orbax", "tensorstore")


def _from_checkpoint_io(record: logging.LogRecord) -> bool:
    """Whether a lost asyncio task's record is orbax's: its task or exception names orbax or
    tensorstore, or the exception's traceback passes through their code. A failed restore's
    read task is asyncio's own `_wrap_awaitable` around a tensorstore future, so only its
    exception (`DATA_LOSS: Error opening "zarr" driver ... tensorstore_spec=...`) or its
    traceback tells whose it is."""
    message = record.getMessage()
    if any(name in message for name in _CHECKPOINT_IO):
        return True
    return _through_checkpoint_io(record.exc_info[1] if record.exc_info else None)


def _through_checkpoint_io(exc: BaseException | None) -> bool:
    """Whether `exc`'s traceback passes through orbax's or tensorstore's code."""
    tb = exc.__traceback__ if exc is not None else None
    while tb is not None:
        if any(name in tb.tb_frame.f_code.co_filename for name in _CHECKPOINT_IO):
            return True
        tb = tb.tb_next
    return False


def closed_loop_reports(previous):
    """`sys.unraisablehook` without the reports of I/O threads that finish after the event
    loop of a failed orbax read or write has closed. When a checkpoint fails to restore
    (damaged data behind no manifest) each of tensorstore's pending reads then tries to post
    its result to that loop and is reported: 150-250 tracebacks, interleaved, before and
    after the one-line error (`restore_latest` names the checkpoint and the reason). Also
    the read coroutines such a restore left unfinished: when the next restore drops them
    (in a notebook, say) each is closed and orbax reports the close as a failed read, a
    multi-line `Exception ignored in: <coroutine ...>` apiece. Every other unraisable
    exception reaches `previous`."""

    def hook(unraisable) -> None:
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        closed = isinstance(getattr(exc, "__cause__", None), GeneratorExit)  # exc may be None
        if closed and _through_checkpoint_io(exc):
            return
        previous(unraisable)

    hook.tacmae = True
    return hook


_ORBAX_WRITE_ERRORS = OrbaxWriteErrors()
# orbax's per-shard read coroutines (orbax/checkpoint/_src/serialization/serialization.py)
_UNSTARTED_READS = (
    r"coroutine '_read_(shard|array_index_and_device_put|and_create_array)' was never awaited"
)


def quiet_orbax_background() -> None:
    """Install the filters, once per process, before orbax first reads or writes for this
    library (`manager`, `_checkpointer`), so that the CLI and library callers alike see a
    failed read or write as one error, not as hundreds of background tracebacks. Idempotent:
    `addFilter` skips a filter it holds, and the hook is marked."""
    for name in ("absl", "asyncio"):
        logging.getLogger(name).addFilter(_ORBAX_WRITE_ERRORS)
    # and the read coroutines a failed restore never started: Python warns of each when it is
    # dropped, in a notebook below the one-line error (a filter added again moves to the front)
    warnings.filterwarnings("ignore", _UNSTARTED_READS, RuntimeWarning)
    if not getattr(sys.unraisablehook, "tacmae", False):
        sys.unraisablehook = closed_loop_reports(sys.unraisablehook)


def _checkpointer() -> ocp.StandardCheckpointer:
    quiet_orbax_background()
    return ocp.StandardCheckpointer()


def manager(workdir: str | Path, keep: int = 3) -> ocp.CheckpointManager:
    """The run's checkpoint manager over `<workdir>/checkpoints`, created if missing. A path
    there that is not a folder is a one-line error before any step trains (orbax would fail
    only at the first save)."""
    quiet_orbax_background()
    root = Path(workdir).absolute() / "checkpoints"
    if root.exists() and not root.is_dir():
        raise TacMAEError(
            f"{root}: not a folder, where the run keeps its checkpoints; move it away or use "
            "a new --workdir"
        )
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=True,
        enable_async_checkpointing=False,
        cleanup_tmp_directories=True,
    )
    return ocp.CheckpointManager(root, options=options, item_names=("state", "meta"))


def save(mngr: ocp.CheckpointManager, state: TrainState, meta: dict[str, Any]) -> None:
    """Save `state` and `meta` as checkpoint `meta["step"]`, then its SHA-256 manifest.

    A failed write (a full disk, no permission) removes what it wrote and raises a one-line
    `TacMAEError`; the checkpoints already there stay as they were."""
    step = int(meta["step"])
    with preemption.shielded():  # a signal waits for the write (see train.preemption)
        _save(mngr, step, state, meta)


def _save(mngr: ocp.CheckpointManager, step: int, state: TrainState, meta: dict) -> None:
    try:
        mngr.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            force=True,
        )
        mngr.wait_until_finished()
        barrier("tacmae_checkpoint_saved")
        if jax.process_index() == 0:
            fs.write_manifest(_step_dir(mngr, step))
    except Exception as e:
        _discard(mngr, step)
        raise TacMAEError(
            f"could not save checkpoint {step} in {mngr.directory}: {fs.reason(e)} "
            "(the earlier checkpoints are intact)"
        ) from e


def _step_dir(mngr: ocp.CheckpointManager, step: int) -> Path:
    return Path(mngr.directory) / str(step)


def _discard(mngr: ocp.CheckpointManager, step: int) -> None:
    """Remove a checkpoint whose save failed, and orbax's temporary folders for it."""
    if jax.process_index() == 0:
        root = Path(mngr.directory)
        for p in [root / str(step), *root.glob(f"{step}.orbax-checkpoint-tmp*")]:
            shutil.rmtree(p, ignore_errors=True)
    mngr.reload()


class OtherModelError(TacMAEError):
    """A checkpoint whose parameters have other shapes than the model: not damaged, another
    config's (copied in); `restore_latest` leaves it where it is."""


_OTHER_SHAPE = re.compile(
    r"Requested shape: (\(.*?\)) is not compatible with the stored shape: (\(.*?\))"
)


def restore(
    mngr: ocp.CheckpointManager, abstract: TrainState, step: int | None = None
) -> tuple[TrainState, dict[str, Any]]:
    """Restore checkpoint `step` (default: the latest), checking its manifest first."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise TacMAEError(f"no finished checkpoint in {mngr.directory}")
    folder = _step_dir(mngr, step)
    if not (folder / ORBAX_METADATA).is_file():  # an emptied or half-copied step folder
        raise TacMAEError(f"{folder / ORBAX_METADATA} is missing")
    problem = fs.verify_manifest(folder)
    if problem:
        raise TacMAEError(problem)
    try:
        with preemption.shielded():  # see `restore_params`
            out = mngr.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                ),
            )
    except ValueError as e:  # orbax's words for a checkpoint of another model
        shapes = _OTHER_SHAPE.search(str(e))
        if shapes is None:
            raise
        raise OtherModelError(
            f"checkpoint {step} in {mngr.directory} was made by another model config (a "
            f"parameter stored {shapes[2]}, this config's {shapes[1]}): resume with the config "
            "it was trained with, or use a new --workdir"
        ) from e
    meta = dict(out["meta"])
    if int(meta.get("step", -1)) != step:
        raise TacMAEError(f"{folder}: its metadata says step {meta.get('step')}")
    if not (folder / fs.MANIFEST_FILE).is_file() and jax.process_index() == 0:
        print(
            f"tacmae: note: {folder} has no {fs.MANIFEST_FILE} (a run stopped while saving "
            "it, or a checkpoint from before manifests): restored unchecked",
            file=sys.stderr,
        )
    return out["state"], meta


def restore_latest(
    mngr: ocp.CheckpointManager,
    abstract: TrainState,
    workdir: str | Path,
    again: str = "--fresh starts the run over",
) -> tuple[TrainState, dict[str, Any]] | None:
    """Restore the newest checkpoint that restores; None when there is none at all.

    Each one that fails (missing or truncated files, bad metadata) is reported on stderr in
    one line, moved to `workdir/damaged/`, and the next older one is tried. When every
    checkpoint fails, a one-line `TacMAEError` says so, ending with `again`: how the caller's
    command starts over (`tacmae pretrain --fresh`; the same command, for a group of seeds
    whose checkpoints hold no record a retraining would overwrite)."""
    steps = sorted(mngr.all_steps(), reverse=True)
    if not steps:
        return None
    failures: list[tuple[int, str]] = []
    why = ""
    for step in steps:
        try:
            restored = restore(mngr, abstract, step)
        except OtherModelError:
            raise  # nothing is wrong with the files: none is moved aside
        except Exception as e:
            reason = fs.reason(e)
            why = why or reason
            moved = _move_damaged(mngr, step, Path(workdir))
            note = f"checkpoint {step} cannot be restored ({reason}); moved to {moved}"
            failures.append((step, note))
            continue
        for _, notes in failures:  # said only when an older one restores: the run goes on
            print(f"tacmae: {notes}; restored checkpoint {step} instead", file=sys.stderr)
        return restored
    raise TacMAEError(
        f"none of the {len(failures)} checkpoints in {mngr.directory} restores (steps "
        f"{', '.join(str(s) for s, _ in failures)}; newest: {why}); they are kept in "
        f"{Path(workdir) / DAMAGED_DIR}; {again}"
    )


def damaged_checkpoints(workdir: str | Path) -> list[Path]:
    """Checkpoints of this run moved aside as damaged (`restore_latest`)."""
    d = Path(workdir) / DAMAGED_DIR
    return sorted(d.glob("checkpoint-*")) if d.is_dir() else []


def _move_damaged(mngr: ocp.CheckpointManager, step: int, workdir: Path) -> Path:
    dest = workdir / DAMAGED_DIR / f"checkpoint-{step}-{time.strftime('%Y%m%dT%H%M%S')}"
    barrier(f"tacmae_damaged_{step}")
    if jax.process_index() == 0:
        dest.parent.mkdir(parents=True, exist_ok=True)
        if dest.exists():
            dest = dest.with_name(f"{dest.name}-{os.getpid()}")
        os.replace(_step_dir(mngr, step), dest)
    barrier(f"tacmae_damaged_{step}_moved")
    mngr.reload()
    return dest


def write_config(workdir: Path, cfg: Config) -> None:
    """Record the run's config, or check that an existing workdir holds the same one (a
    folder that holds nothing but the records takes the new one: `_untrained`)."""
    path = workdir / CONFIG_FILE
    if path.exists() and not _untrained(workdir):
        old = _read_record(path, "use a new --workdir")
        try:  # a record from before a field existed compares at the value it ran with
            old = from_record(old).to_dict()
        except TacMAEError:
            pass
        new = cfg.to_dict()
        if old != new:
            diff = _first_difference(old, new)
            raise TacMAEError(
                f"{path} holds a different config ({diff}); use a new --workdir or the same config"
            )
        return
    workdir.mkdir(parents=True, exist_ok=True)
    fs.write_text(path, cfg.to_json())


def _untrained(workdir: Path) -> bool:
    """Whether a run folder holds its records alone (`config.json`, `data.json`, its own
    simulated `data/`): a run refused before it wrote anything else (a data set of other
    images, an option found bad late), whose records the corrected command replaces, as a
    new folder would take them."""
    records = (CONFIG_FILE, DATA_FILE)
    # its data/ is made from its config: the corrected config makes it again where it differs
    return all(
        p.name.startswith(".") or p.name in records or (p.name == "data" and p.is_dir())
        for p in workdir.iterdir()
    )


def write_data_record(workdir: Path, data_path: str | Path) -> None:
    """Record which data set the run trains on, or check that it is the one recorded.

    A run continued on other data (another `--data`, or the folder written again from other
    settings or recordings) would mix two data sets in one set of checkpoints and results;
    it is refused. The data set may move: the fingerprint is of its content
    (`data.fingerprint`), and the record follows it to its new path."""
    from tacmae_jax.data import fingerprint

    path = workdir / DATA_FILE
    new = {"path": str(Path(data_path).absolute()), "fingerprint": fingerprint(data_path)}
    if path.exists() and not _untrained(workdir):
        old = _read_record(path, "use a new --workdir")
        if old.get("fingerprint") == new["fingerprint"]:
            if old.get("path") != new["path"]:
                fs.write_json(path, new)
            return
        was = old.get("fingerprint")
        raise TacMAEError(
            f"{workdir} was trained on another data set ({old.get('path')}, fingerprint "
            f"{str(was)[:12]}) than {new['path']} ({new['fingerprint'][:12]}); use a new "
            "--workdir, or the data set it was trained on"
        )
    workdir.mkdir(parents=True, exist_ok=True)
    fs.write_json(path, new)


def _first_difference(old: dict, new: dict, prefix: str = "") -> str:
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            d = _first_difference(a, b, f"{prefix}{key}.")
            if d:
                return d
        elif a != b:
            return f"{prefix}{key} was {a!r}, now {b!r}"
    return ""


def read_config(workdir: str | Path) -> Config:
    path = Path(workdir) / CONFIG_FILE
    if not path.is_file():
        raise TacMAEError(f"{workdir} is not a run folder: it has no {CONFIG_FILE}")
    return from_record(_read_record(path))


def _read_record(path: Path, advice: str = "") -> dict:
    """A run's config record (a JSON object), or one line saying why it cannot be read."""
    tail = f"; {advice}" if advice else ""
    try:
        cd = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise TacMAEError(f"{path}: unreadable ({fs.reason(e)}){tail}") from e
    if not isinstance(cd, dict):
        raise TacMAEError(f"{path}: not a config record (a JSON object){tail}")
    return cd


# -- the exported model (encoder for probes, head for zero-shot) ---------------------------


def export_model(
    workdir: str | Path, model: TacMAE, params: Params, extra: dict | None = None
) -> Path:
    """Write `export/`: encoder, head and decoder (those the variant has) + `model.json`.

    Written whole into `export.partial/` and renamed into place (the previous export is
    replaced only then), so a failed or killed export leaves the previous one intact and
    never one that loads half-written."""
    workdir = Path(workdir).absolute()
    out, tmp = workdir / EXPORT_DIR, workdir / (EXPORT_DIR + ".partial")
    main = jax.process_index() == 0
    if main:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    barrier("tacmae_export_start")
    parts = {k: params[k] for k in ("encoder", "head", "decoder") if k in params}
    meta = {
        "model": _model_dict(model.cfg),
        "image_shape": list(model.image_shape),
        "num_classes": model.num_classes,
        "parts": sorted(parts),
        **(extra or {}),
    }
    with preemption.shielded():
        _write_export(tmp, out, parts, meta, main)
    barrier("tacmae_export_done")
    return out


def _write_export(tmp: Path, out: Path, parts: dict, meta: dict, main: bool) -> None:
    try:
        ckptr = _checkpointer()
        for name, tree in parts.items():
            ckptr.save(tmp / name, tree)  # orbax: temporary folder, then rename
        ckptr.wait_until_finished()
        barrier("tacmae_export_saved")
        if main:
            fs.write_text(tmp / MODEL_FILE, json.dumps(meta, indent=2, sort_keys=True))
            fs.write_manifest(tmp)
            swap_in(tmp, out)
    except Exception as e:
        if main:
            shutil.rmtree(tmp, ignore_errors=True)
        raise TacMAEError(
            f"could not write the export {out}: {fs.reason(e)} (any previous export is intact)"
        ) from e


def swap_in(tmp: Path, out: Path) -> None:
    """Rename the complete folder `tmp` to `out`, replacing a previous `out` only then."""
    old = out.with_name(out.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _model_dict(cfg: ModelConfig) -> dict:
    return Config(model=cfg).to_dict()["model"]


def load_export(
    path: str | Path, parts: tuple[str, ...] = ("encoder",)
) -> tuple[TacMAE, Params, dict]:
    """Restore an export (a run folder or its `export/`): (model, {part: params}, meta)."""
    path = Path(path).absolute()
    if (path / EXPORT_DIR / MODEL_FILE).is_file():
        path = path / EXPORT_DIR
    meta_file = path / MODEL_FILE
    if not path.is_dir():
        raise TacMAEError(f"{path}: no such run or export folder")
    if not meta_file.is_file():
        if (path / "runs").is_dir() and (path / "timing.json").is_file():
            seeds = sorted((path / "runs").glob(f"*/seed*/{EXPORT_DIR}/{MODEL_FILE}"))
            example = seeds[0].parents[1] if seeds else path / "runs" / "tacmae" / "seed0"
            raise TacMAEError(
                f"{path}: an experiment folder, whose models are its runs; give one of them, "
                f"e.g. {example}"
            )
        raise TacMAEError(
            f"{path} holds no exported model (no {MODEL_FILE}); has training finished?"
        )
    problem = fs.verify_manifest(path)
    if problem:
        raise TacMAEError(f"the exported model is damaged: {problem}")
    try:
        meta = json.loads(meta_file.read_text())
        cfg = build_group(ModelConfig, meta["model"], "model")
        model = TacMAE.from_config(cfg, tuple(meta["image_shape"]), meta["num_classes"])
        if not isinstance(meta["parts"], list):
            raise TypeError(f"parts is {meta['parts']!r}, not a list of names")
    except (ValueError, KeyError, TypeError) as e:
        raise TacMAEError(f"{meta_file}: malformed ({fs.reason(e)})") from e
    missing = [p for p in parts if p not in meta["parts"]]
    if missing:
        raise TacMAEError(
            f"{path} has no '{missing[0]}' (the {cfg.variant} variant has {meta['parts']})"
        )
    abstract = jax.eval_shape(model.init, jax.random.key(0))
    params = {p: restore_params(path / p, abstract[p]) for p in parts}
    return model, params, meta


def save_params(path: str | Path, tree: Any) -> Path:
    """Write one parameter tree as an orbax item with a manifest, replacing `path` only once
    the new one is complete (a failed write leaves the previous one intact)."""
    path = Path(path).absolute()
    tmp = path.with_name(path.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    with preemption.shielded():
        _write_params(tmp, path, tree)
    return path


def _write_params(tmp: Path, path: Path, tree: Any) -> None:
    try:
        ckptr = _checkpointer()
        ckptr.save(tmp, jax.device_get(tree))
        ckptr.wait_until_finished()
        fs.write_manifest(tmp)
        swap_in(tmp, path)
    except Exception as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise TacMAEError(f"could not write {path}: {fs.reason(e)}") from e


def restore_params(path: str | Path, abstract: Any) -> Any:
    """Restore one orbax item; a damaged one raises a one-line error naming the file."""
    path = Path(path).absolute()
    problem = fs.verify_manifest(path)
    if problem:
        raise TacMAEError(f"damaged parameters: {problem}")
    # A signal waits for the read: orbax turns an interrupt inside it into a plain error
    # ("Encountered error while reading array index"), which would read as a damaged item (and
    # move a good checkpoint aside, `restore_latest`) while the stop itself was lost.
    try:
        with preemption.shielded():
            return _checkpointer().restore(path, abstract)
    except Exception as e:
        raise TacMAEError(f"{path} cannot be restored: {fs.reason(e)}") from e
