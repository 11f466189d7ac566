"""What the machine can do: its usable cores, and what its matrix units can do, for
`model.compute_dtype = "auto"`."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import jax

BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of CPU bf16 matrix units


def parse_cpuinfo(text: str) -> tuple[str | None, set[str]]:
    """(model name, flags) of the first processor in a /proc/cpuinfo or `lscpu` text."""
    model, flags = None, set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "model name(s)") and model is None:
            model = value.strip() or None
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    return model, flags


@functools.cache
def usable_cores() -> int:
    """The cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def cpu_flags() -> frozenset[str]:
    """The flags of the first CPU in /proc/cpuinfo (empty where there is none)."""
    try:
        return frozenset(parse_cpuinfo(Path("/proc/cpuinfo").read_text())[1])
    except OSError:
        return frozenset()


def bf16_matmul_units() -> bool:
    """True where bf16 matmuls beat float32: any accelerator, or a CPU with AMX/AVX512-BF16."""
    if jax.default_backend() != "cpu":
        return True
    return any(f in cpu_flags() for f in BF16_FLAGS)


def resolve_compute_dtype(name: str) -> str:
    """`auto` -> bfloat16 where `bf16_matmul_units()`, else float32; other names unchanged."""
    if name != "auto":
        return name
    return "bfloat16" if bf16_matmul_units() else "float32"
