"""The persistent compilation cache writes each entry whole: no reader sees part of one, and
an interrupted write leaves neither an entry nor a scrap."""

import os
import subprocess
import sys
import textwrap

import pytest

from tacmae_jax import xla_cache

lru_cache = pytest.importorskip("jax._src.lru_cache")


@pytest.fixture
def cache(tmp_path):
    assert xla_cache.whole_file_writes()
    return lru_cache.LRUCache(str(tmp_path), max_size=-1)


def _names(folder) -> list[str]:
    return sorted(os.listdir(folder))


def test_an_entry_appears_only_when_whole(cache, tmp_path, monkeypatch):
    value = os.urandom(1 << 16)
    seen = {}
    replace = os.replace

    def watching_replace(src, dst):  # the moment before the entry gets its name
        seen["entry"] = cache.get("k1")
        seen["names"] = _names(tmp_path)
        seen["part"] = open(src, "rb").read()
        replace(src, dst)

    monkeypatch.setattr(os, "replace", watching_replace)
    cache.put("k1", value)
    assert seen["entry"] is None  # a reader finds no entry, not a part of one
    assert len(seen["names"]) == 1 and seen["names"][0].endswith(".part")
    assert seen["part"] == value
    assert _names(tmp_path) == ["k1-cache"] and cache.get("k1") == value
    cache.put("k1", b"other")  # JAX writes a key after compiling it: it found none it could read
    assert cache.get("k1") == b"other" and _names(tmp_path) == ["k1-cache"]
    long_key = "jit_" + "x" * 200 + "-" + "0" * 40  # 251 bytes with its suffix: fits
    cache.put(long_key, b"long")
    assert cache.get(long_key) == b"long"


FULL_DISK = """
import os, resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
from tacmae_jax import xla_cache
if sys.argv[2] == "whole":
    xla_cache.whole_file_writes()
from jax._src import lru_cache
cache = lru_cache.LRUCache(sys.argv[1], max_size=-1)
resource.setrlimit(resource.RLIMIT_FSIZE, (8192, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
try:
    cache.put("k2", os.urandom(1 << 16))  # 8 KiB of it written, then the disk is "full"
except OSError as e:
    print("failed", e.errno)
print(sorted(os.listdir(sys.argv[1])))
"""


def test_a_write_cut_short_leaves_no_entry_and_no_scrap(tmp_path):
    """The file-size limit cuts the write off after 8 KiB, as a full disk does: JAX's own
    write leaves `k2-cache` holding those 8 KiB (read back on every later run as a damaged
    entry); written whole, nothing is left and the next run can store it."""
    out = subprocess.run(
        [sys.executable, "-c", FULL_DISK, str(tmp_path), "whole"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["failed 27", "[]"], out.stdout  # EFBIG, no file
    cache = lru_cache.LRUCache(str(tmp_path), max_size=-1)
    cache.put("k2", b"whole")
    assert cache.get("k2") == b"whole"


def test_enable_once_and_jax_writes_through_it(tmp_path):
    """In a fresh process (JAX sets its cache up once): compiled programs land whole."""
    folder = tmp_path / "xla"
    code = textwrap.dedent(
        f"""
        import jax, jax.numpy as jnp
        from tacmae_jax import xla_cache
        xla_cache.enable({str(folder)!r}, 0.0)
        xla_cache.enable({str(folder)!r}, 0.0)  # twice: one adjustment
        from jax._src import lru_cache
        assert lru_cache.LRUCache.put.whole_file
        print(float(jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.float32(1.0))))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
        env={k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"},
    )
    assert out.returncode == 0, out.stderr
    assert abs(float(out.stdout.split()[-1]) - 1.682942) < 1e-5
    names = _names(folder)
    assert any(n.endswith("-cache") for n in names), names
    assert not [n for n in names if n.endswith(".part")]


def test_a_folder_that_cannot_hold_the_cache_leaves_it_off(tmp_path):
    import jax

    (tmp_path / "file").write_text("not a folder")
    before = jax.config.jax_compilation_cache_dir
    try:
        why = xla_cache.enable(str(tmp_path / "file" / "xla"), 1.0)
        assert why and "Not a directory" in why and str(tmp_path / "file") in why
        assert jax.config.jax_compilation_cache_dir == before
        assert not jax.config.jax_enable_compilation_cache
    finally:  # the rest of this process's tests keep the session's cache
        jax.config.update("jax_enable_compilation_cache", True)


def test_a_cache_folder_named_by_the_environment_that_cannot_be_used_is_one_note(tmp_path):
    # JAX_COMPILATION_CACHE_DIR under a file: one note, the cache off, no warning per compile
    (tmp_path / "file").write_text("not a folder")
    code = (
        "from tacmae_jax import cli; cli._enable_compilation_cache(); "
        "import jax, jax.numpy as jnp; print(float(jax.jit(lambda x: 2 * x)(jnp.ones(()))))"
    )
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "file" / "xla")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env
    )
    assert out.returncode == 0 and out.stdout.split() == ["2.0"], out.stderr
    note = (
        f"tacmae: note: compiled programs are not cached ({tmp_path / 'file' / 'xla'}: "
        "Not a directory)"
    )
    assert out.stderr.strip().splitlines() == [note], out.stderr
    # the synth workers, which take the parent's cache folder, keep it off too
    out = subprocess.run(
        [sys.executable, "-m", "tacmae_jax.cli", "synth", "--config", "tiny", "--workers", "2",
         "--out", str(tmp_path / "ds"), "--quiet"],
        capture_output=True, text=True, timeout=300, env=env,
    )
    assert out.returncode == 0 and out.stderr.strip().splitlines() == [note], out.stderr


def test_cli_says_so_in_one_line_and_runs(tmp_path):
    (tmp_path / ".cache").write_text("a file where ~/.cache should be")
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(HOME=str(tmp_path), MPLCONFIGDIR=str(tmp_path / "mpl"))
    out = subprocess.run(
        [sys.executable, "-m", "tacmae_jax.cli", "config", "--config", "tiny"],
        capture_output=True, text=True, timeout=120, env=env,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("tacmae: note: compiled programs are not cached")
    assert f"({tmp_path / '.cache'}" in lines[0] and lines[0].endswith(": Not a directory)")


HEAL = """
import warnings, jax, jax.numpy as jnp
from tacmae_jax import xla_cache
xla_cache.enable({folder!r}, 0.0)
with warnings.catch_warnings(record=True) as seen:
    warnings.simplefilter("always")
    print(float(jax.jit(lambda x: jnp.cos(x) * 3.0)(jnp.float32(1.0))))
print("damaged" if any("Error reading persistent" in str(w.message) for w in seen) else "read")
"""


def test_an_entry_cut_short_before_is_healed_by_the_next_compile(tmp_path):
    """A truncated entry (an older JAX's in-place write, killed): the next run warns once,
    compiles, and writes the entry whole over it; the run after it reads it."""
    folder = tmp_path / "xla"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}

    def run() -> list[str]:
        out = subprocess.run(
            [sys.executable, "-c", HEAL.format(folder=str(folder))],
            capture_output=True, text=True, timeout=120, env=env,
        )
        assert out.returncode == 0, out.stderr
        return out.stdout.split()

    assert run()[-1] == "read"  # compiled and written
    entries = [folder / n for n in _names(folder) if n.endswith("-cache")]
    assert entries
    whole = {p: p.read_bytes() for p in entries}
    for p, data in whole.items():
        p.write_bytes(data[: len(data) // 2])  # cut short
    first = run()
    assert abs(float(first[0]) - 3.0 * 0.5403023) < 1e-5 and first[-1] == "damaged"
    assert all(len(p.read_bytes()) > len(data) // 2 for p, data in whole.items())  # rewritten
    assert run()[-1] == "read"
