"""What the machine's matrix units can do, for `model.compute_dtype = "auto"`."""

from __future__ import annotations

import functools
from pathlib import Path

import jax

BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of CPU bf16 matrix units


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The flags of the first CPU in /proc/cpuinfo (empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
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
