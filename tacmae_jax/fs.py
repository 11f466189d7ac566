"""File-system safety shared by every writer: atomic files, checksummed folders, run folders
checked before use, and one run per folder.

- `write_text` / `write_figure`: written beside the target and renamed over it, so a reader
  (or a crash) sees the old complete file or the new one, never half of one.
- `write_manifest` / `verify_manifest`: SHA-256 of every file of a written folder (a
  checkpoint, an export), so truncated or altered files are named before anything restores.
- `check_run_dir`: a `--workdir` / `--out` that is a file, has no parent, or holds another
  program's files is refused in one line before any work; `check_output_file` the same for
  a file written at the end (a calibration, a preview sheet).
- `run_lock`: an exclusive `flock` on `<folder>/.tacmae.lock`, held while a run writes there
  and removed after; the kernel drops the lock when the process dies, so the file a killed
  run leaves behind never blocks the next.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tacmae_jax.errors import TacMAEError

MANIFEST_FILE = "tacmae_sha256.json"
LOCK_FILE = ".tacmae.lock"


# tensorstore's I/O errors (orbax): 'Error writing local file "PATH": ... [os_error_code=N]'
_OS_ERROR_CODE = re.compile(r"os_error_code='?(\d+)")
_LOCAL_FILE = re.compile(r'local file "([^"]+)"')


def reason(exc: BaseException, limit: int = 160) -> str:
    """One line for an exception: `strerror` for OS errors, and for the errors of tensorstore
    (orbax's storage) that carry an OS error code, with the file they name (except a full
    disk's: any file fails there), else the first line of the text."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    text = str(exc)
    code = _OS_ERROR_CODE.search(text)
    if code:
        errnum = int(code.group(1))
        line = os.strerror(errnum)
        where = _LOCAL_FILE.search(text)
        if where and errnum not in (errno.ENOSPC, errno.EDQUOT):
            line += f": {where.group(1)}"
    else:
        lines = text.strip().splitlines()
        line = lines[0] if lines else type(exc).__name__
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _atomic(path: str | Path, write) -> Path:
    """`write(tmp)` a temporary file beside `path`, then rename it over `path`."""
    path = Path(path)
    tmp = _tmp_name(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise TacMAEError(f"could not write {path}: {reason(e)}") from e
    return path


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically (temporary file, fsync, rename)."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())

    return _atomic(path, write)


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode())


def write_json(path: str | Path, obj: Any, indent: int = 2) -> Path:
    return write_text(path, json.dumps(obj, indent=indent))


def write_figure(fig: Any, path: str | Path) -> Path:
    """`fig.savefig(path)` through a temporary file (matplotlib `Figure`, PNG)."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    return _atomic(path, lambda tmp: fig.savefig(tmp, format=fmt))


# --- checksummed folders --------------------------------------------------------------------


def read_cached_json(path: str | Path, redo: str, move: bool = True) -> Any | None:
    """A JSON file that a resumable command wrote as a record of finished work, or None when
    it is absent or unreadable. An unreadable one (truncated, hand-edited, not a JSON object)
    is moved aside to `<name>.damaged-<time>`, never deleted, with one line on stderr saying
    `redo` (what the command does instead). With `move` False, for a command that cannot go
    on without it and must leave the folder as it is, it stays where it is and the one line
    is a `TacMAEError` ending in `redo`."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        obj = json.loads(path.read_text())
        if not isinstance(obj, dict):
            raise ValueError(f"a JSON {type(obj).__name__}, not an object")
        return obj
    except (OSError, UnicodeDecodeError, ValueError) as e:
        why = reason(e)
    if not move:
        raise TacMAEError(f"{path} is unreadable ({why}); {redo}")
    dest = path.with_name(f"{path.name}.damaged-{time.strftime('%Y%m%dT%H%M%S')}")
    os.replace(path, dest)
    print(f"tacmae: {path} is unreadable ({why}); moved to {dest.name}, {redo}", file=sys.stderr)
    return None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST_FILE
    )


def write_manifest(folder: str | Path) -> Path:
    """Record size and SHA-256 of every file under `folder` in `folder/tacmae_sha256.json`."""
    folder = Path(folder)
    files = {
        str(p.relative_to(folder)): [p.stat().st_size, _sha256(p)] for p in _files(folder)
    }
    return write_json(folder / MANIFEST_FILE, {"files": files}, indent=0)


def verify_manifest(folder: str | Path) -> str | None:
    """None if every file recorded in the folder's manifest is there, whole and unchanged
    (or the folder has no manifest: written before manifests, or killed just before it);
    otherwise what is wrong, naming the file."""
    folder = Path(folder)
    path = folder / MANIFEST_FILE
    if not path.is_file():
        return None
    try:  # {relative path: [size, SHA-256]}
        files = {
            str(rel): (int(size), str(digest))
            for rel, (size, digest) in json.loads(path.read_text())["files"].items()
        }
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        return f"{path}: unreadable manifest ({reason(e)})"
    for rel, (size, digest) in sorted(files.items()):
        p = folder / rel
        if not p.is_file():
            return f"{p} is missing"
        if p.stat().st_size != size:
            return f"{p} has {p.stat().st_size} bytes, {size} were written"
        if _sha256(p) != digest:
            return f"{p} differs from what was written (SHA-256)"
    return None


# --- run folders ----------------------------------------------------------------------------

# What tacmae writes into the folders it is given (`--workdir`, `--out`).
RUN_MARKERS = ("config.json", "dataset.json")

# The kinds of folder the commands make, each told apart by entries only it writes
# (`folder_kinds`): a data set (`synth`, `prepare`), a pretraining run (`pretrain`), an
# experiment and an object-transfer study.
DATA_SET, PRETRAIN, EXPERIMENT, TRANSFER = (
    "data set", "pretraining run", "experiment", "transfer study"
)
FOLDER_KINDS = {
    DATA_SET: ("dataset.json",),
    PRETRAIN: ("checkpoints", "export", "metrics.jsonl"),
    EXPERIMENT: ("runs", "timing.json"),
    TRANSFER: ("models", "objects"),
}


def _a(noun: str) -> str:
    """`noun` with its indefinite article: 'an experiment', 'a data set'."""
    return ("an " if noun[:1].lower() in "aeiou" else "a ") + noun


def folder_kinds(path: str | Path) -> dict[str, str]:
    """Each kind of tacmae folder (`FOLDER_KINDS`) that `path` holds the files of, with the
    first entry that shows it; empty for a missing, empty or foreign folder, or a run that
    has written only its config so far."""
    path = Path(path)
    found = {}
    for kind, entries in FOLDER_KINDS.items():
        entry = next((e for e in entries if (path / e).exists()), None)
        if entry is not None:
            found[kind] = entry
    return found


def other_kind(path: str | Path, kinds: tuple[str, ...]) -> tuple[str, str] | None:
    """The first kind of `kinds` whose files `path` holds, with the entry that shows it."""
    return next(((k, e) for k, e in folder_kinds(path).items() if k in kinds), None)


def check_run_dir(
    path: str | Path, option: str = "--workdir", parents: bool = False, kind: str | None = None
) -> Path:
    """Refuse, in one line, a run folder that cannot be used: a file, a missing or unwritable
    parent, or an existing folder of someone else's files (not empty, no tacmae marker).
    Hidden files (a `.nfs*`, `.DS_Store`, our lock) do not count as foreign. `parents=True`
    (library callers) accepts missing parents that can be created; the CLI refuses them, so
    a mistyped path does not grow a tree in the wrong place. With `kind` (one of
    `FOLDER_KINDS`), a folder that holds another command's files is refused too: a pretraining
    run written into a data set is deleted with it by `synth --overwrite`, and one written
    into an experiment is taken for the experiment's encoders by `transfer`."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise TacMAEError(f"{option} {path}: is a file, not a folder")
    if not path.exists():
        parent = path.absolute().parent
        while parents and not parent.exists() and parent != parent.parent:
            parent = parent.parent
        _check_parent(path, parent, option)
        return path
    if not os.access(path, os.W_OK | os.X_OK):
        raise TacMAEError(f"{option} {path}: the folder is not writable")
    other = other_kind(path, tuple(k for k in FOLDER_KINDS if k != kind)) if kind else None
    if other is not None:
        found, entry = other
        raise TacMAEError(
            f"{option} {path}: holds a tacmae {found} ('{entry}'), not {_a(kind)}; use a new "
            "folder"
        )
    if any((path / m).is_file() for m in RUN_MARKERS):
        return path
    foreign = sorted(p.name for p in path.iterdir() if not p.name.startswith("."))
    if foreign:
        raise TacMAEError(
            f"{option} {path}: holds files that are not a tacmae run (e.g. '{foreign[0]}'); "
            "use an empty or new folder"
        )
    return path


def check_output_file(path: str | Path, option: str) -> Path:
    """Refuse, in one line and before any work, an output file that could not be written at
    the end: a folder in its place, or a parent folder that is missing, a file, or not
    writable (as `check_run_dir` refuses a missing parent: a mistyped path does not grow a
    tree in the wrong place). An existing file is fine: it is replaced whole."""
    path = Path(path)
    if path.is_dir():
        raise TacMAEError(f"{option} {path}: is a folder, not a file")
    _check_parent(path, path.absolute().parent, option)
    return path


def _check_parent(path: Path, parent: Path, option: str) -> None:
    """The one-line refusal of a `parent` folder that is missing, a file, or not writable."""
    if not parent.is_dir():
        what = "is not a folder" if parent.exists() else "does not exist"
        raise TacMAEError(f"{option} {path}: its parent folder {parent} {what}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise TacMAEError(f"{option} {path}: its parent folder {parent} is not writable")


_held: dict[str, tuple[Any, int]] = {}  # lock path -> (open file, depth) of this process


def _owner(f: Any) -> str:
    f.seek(0)
    try:
        info = json.loads(f.read() or "{}")
    except ValueError:
        info = {}
    if not info:
        return "another process"
    since = time.strftime("%Y-%m-%d %H:%M", time.localtime(info.get("since", 0)))
    pid, host, cmd = info.get("pid"), info.get("host"), info.get("command")
    return f"process {pid} on {host} ('{cmd}', since {since})"


@contextlib.contextmanager
def run_lock(folder: str | Path) -> Iterator[Path]:
    """Hold `folder`'s run lock for the block; re-entrant within one process.

    A second process gets a one-line `TacMAEError` naming the holder. The lock is an
    advisory `flock`: the kernel releases it when its holder exits, however it exits."""
    folder = Path(folder)
    folder.mkdir(exist_ok=True)
    path = folder.absolute() / LOCK_FILE
    key = str(path)
    if key in _held:
        f, depth = _held[key]
        _held[key] = (f, depth + 1)
        try:
            yield path
        finally:
            f, depth = _held[key]
            _held[key] = (f, depth - 1)
        return
    while True:
        f = open(path, "a+")  # held open for the whole block: closing it releases the lock
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            owner = _owner(f)
            f.close()
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise TacMAEError(
                    f"{folder} is in use by {owner}; wait for it or use another folder"
                ) from None
            raise TacMAEError(f"could not lock {path}: {reason(e)}") from e
        try:  # the holder before us may have removed the file while we opened it
            if os.stat(path).st_ino == os.fstat(f.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        f.close()
    info = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": " ".join(Path(a).name if i == 0 else a for i, a in enumerate(sys.argv))[:200],
        "since": time.time(),
    }
    f.seek(0)
    f.truncate()
    f.write(json.dumps(info))
    f.flush()
    _held[key] = (f, 1)
    try:
        yield path
    finally:
        _held.pop(key)
        with contextlib.suppress(OSError):
            path.unlink()  # before unlocking: a waiter then sees a new file (checked above)
        f.close()  # releases the flock


@contextlib.contextmanager
def use_run_dir(
    path: str | Path, option: str = "--workdir", lock: bool = True, kind: str | None = None
) -> Iterator[Path]:
    """`check_run_dir` (missing parents are created; `kind` as there), create the folder, and
    hold its run lock for the block (`lock=False` for the other processes of a multi-process
    run: process 0 holds it for them). A folder created here and still empty at the end (the
    run was refused) is removed again."""
    path = check_run_dir(path, option, parents=True, kind=kind)
    if not lock:
        yield path
        return
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TacMAEError(f"{option} {path}: cannot be created ({reason(e)})") from e
    try:
        with run_lock(path):
            yield path
    finally:
        if created:
            with contextlib.suppress(OSError):
                path.rmdir()  # only if empty
