"""JAX's persistent compilation cache, as the CLI and its worker processes use it.

JAX (0.10) writes a cache entry in place: `Path.write_bytes` straight to `KEY-cache`. Two
processes that compile the same program at once (the synth workers, which all compile
taxim's setup at start) can then read each other's half-written entry, which JAX reports as
"Error reading persistent compilation cache entry ... incomplete or truncated stream"; and a
process killed or out of disk space while writing leaves a truncated entry for good (JAX
never writes a key again once its file exists), which then warns and recompiles on every
run. `enable` turns the cache on with whole-file writes: each entry is written to a hidden
temporary file beside it and renamed over its name, so a reader sees no entry or the whole
of it, and an interrupted write leaves no entry. A key JAX writes replaces the file of that
name (JAX writes one only after compiling, when it found none or could not read it), so an
entry cut short before this (by JAX's own writes, a cache folder from an older install) is
healed the first time it fails to load.
"""

from __future__ import annotations

import os
import secrets
import threading

import jax


def enable(path: str | None, min_compile_time_s: float) -> str | None:
    """Cache every compilation that takes at least `min_compile_time_s` in `path` (None: the
    directory JAX already has, e.g. from JAX_COMPILATION_CACHE_DIR, at JAX's own minimum),
    written whole. Returns None, or why the folder cannot hold the cache (a file in its way,
    no permission): the cache then stays off, where JAX would warn at each compilation that
    it cannot read it."""
    whole_file_writes()
    jax_own = path is None
    if jax_own:
        path = jax.config.jax_compilation_cache_dir
        if not jax.config.jax_enable_compilation_cache or not path or "://" in path:
            return None  # off, none, or a remote store that JAX opens itself
    why = _unusable(path)
    if why:  # else JAX would try the folder at every compilation (its own one too)
        jax.config.update("jax_enable_compilation_cache", False)
        return why
    if not jax_own:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_time_s)
    return None


def _unusable(path: str) -> str | None:
    """Why the folder `path` (made if missing) cannot hold the cache, or None."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        return f"{e.filename or path}: {e.strerror or e}"
    if not os.access(path, os.W_OK | os.X_OK):
        return f"{path}: not writable"
    return None


def whole_file_writes() -> bool:
    """Make JAX's file cache write each entry whole (temporary file, then rename). Returns
    whether it does: False where this JAX has no such cache class to adjust, and then JAX's
    own writes stand. A size-capped cache (`jax_compilation_cache_max_size`, whose writes
    hold a lock and evict) and one on a remote file system keep JAX's own writes too."""
    try:
        from jax._src import lru_cache
    except ImportError:
        return False
    cls = getattr(lru_cache, "LRUCache", None)
    suffix = getattr(lru_cache, "_CACHE_SUFFIX", None)
    if cls is None or not isinstance(suffix, str) or not callable(getattr(cls, "put", None)):
        return False
    if getattr(cls.put, "whole_file", False):
        return True
    jax_put = cls.put

    def put(self, key: str, value: bytes) -> None:
        folder = str(getattr(self, "path", ""))
        if not key or getattr(self, "eviction_enabled", True) or "://" in folder:
            return jax_put(self, key, value)
        # JAX writes a key only after it compiled the program: the entry was missing, or it
        # could not read it (cut short by an older JAX's in-place write). Replacing it heals
        # the latter; two processes that compiled the same program leave one whole copy.
        final = os.path.join(folder, f"{key}{suffix}")
        # a short name of its own (a key near the 255-byte limit still fits), not an entry's
        part = os.path.join(
            folder, f".{os.getpid()}-{threading.get_ident()}-{secrets.token_hex(4)}.part"
        )
        try:
            with open(part, "xb") as f:
                f.write(value)
            os.replace(part, final)
        finally:
            if os.path.exists(part):  # the write failed (a full disk): no entry, no scrap
                os.unlink(part)
        return None

    put.whole_file = True
    put.__doc__ = jax_put.__doc__
    cls.put = put
    return True
