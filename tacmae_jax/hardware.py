"""What the machine can do: its usable cores, and what its matrix units can do, for
`model.compute_dtype = "auto"`; the CPU's kind as benchmark rows and experiment reports name
it (`cpu_info`, `machine_key`); and how the process's C allocator treats XLA:CPU's
per-execution buffers (`reuse_freed_memory`)."""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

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


@functools.cache
def cpu_flags() -> frozenset[str]:
    """The flags of the first CPU in /proc/cpuinfo (empty where there is none); read once
    (every bf16 dot asks at trace time)."""
    try:
        return frozenset(parse_cpuinfo(Path("/proc/cpuinfo").read_text())[1])
    except OSError:
        return frozenset()


def backend() -> str:
    """`jax.default_backend()` (one place for tests to patch)."""
    return jax.default_backend()


def bf16_matmul_units() -> bool:
    """True where the backend has bf16 matrix units: any accelerator, or a CPU with AMX or
    AVX512-BF16 (where XLA:CPU can run a bf16 x bf16 -> f32 dot at all)."""
    if backend() != "cpu":
        return True
    return any(f in cpu_flags() for f in BF16_FLAGS)


def bf16_dots_run(batched: bool = False) -> bool:
    """Whether the backend runs a dot of bf16 operands with an f32 result: any accelerator;
    on the CPU, a dot without batch axes where `bf16_matmul_units()` (XLA:CPU runs such
    dots only in its YNNPACK fusions, which on an AVX512-BF16 CPU did not take attention's
    batched key-gradient dot; see `models.ops`)."""
    if backend() != "cpu":
        return True
    return not batched and bf16_matmul_units()


def bf16_elementwise() -> bool:
    """Whether the backend does elementwise arithmetic in bf16: any accelerator; not XLA:CPU,
    which computes each bf16 elementwise op in f32 and rounds its result back to bf16 (two
    converts an op, and a rounding after each). The bf16 step keeps its activations in f32
    where this is False (`models.vit.activation_dtype`)."""
    return backend() != "cpu"


def resolve_compute_dtype(name: str) -> str:
    """`auto` -> bfloat16 where `bf16_matmul_units()` (an accelerator, a CPU with AMX or
    AVX512-BF16), else float32; other names unchanged.

    On AVX512-BF16 without AMX (AMD Zen 5, config B, batch 32) the bf16 step ran at 1.39x /
    1.20x / 1.23x of float32 at mask 0.1 / 0.7 / 0.9 (bench/bf16_step.py, one process, 10
    rounds, every interval above 1) and at 1.16x [0.98, 1.38] / 1.26x [1.15, 1.37] / 1.28x
    [1.06, 1.56] in the torch benchmark's fresh-process rows (bench/RESULTS.md, "JAX against
    the PyTorch reference"). Before its f32 activations and chunked weight gradients it ran
    at 0.88-0.92x there, and `auto` took AMX alone. The step on AMX is not measured."""
    if name != "auto":
        return name
    return "bfloat16" if bf16_matmul_units() else "float32"


# -- the CPU's kind (benchmark rows and the experiment report name it) ----------------------

ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_info(cpuinfo_path: str = "/proc/cpuinfo") -> dict[str, Any]:
    """{"cpu": model name, "isa": the ISA_FLAGS present, in that order, and "cpu_family",
    "cpu_model" where the text gives them}."""
    text = ""
    try:
        with open(cpuinfo_path) as f:
            text = f.read()
    except OSError:
        pass
    model, flags = parse_cpuinfo(text)
    generation = cpu_generation(text)
    if model is None or not flags:
        try:
            out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
            m2, f2 = parse_cpuinfo(out)
            model, flags = model or m2, flags or f2
            generation = generation or cpu_generation(out)
        except (OSError, subprocess.SubprocessError):
            pass
    return {"cpu": model or platform.processor() or "unknown", "isa": isa_of(flags), **generation}


def cpu_generation(text: str) -> dict[str, int]:
    """{"cpu_family", "cpu_model"} of the first processor in a /proc/cpuinfo or `lscpu` text,
    where both are given: a virtual machine's model name can be as vague as "AMD EPYC", which
    covers Zen 1 to Zen 4, and the step's speed against torch differs between them."""
    out: dict[str, int] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        name = {"cpu family": "cpu_family", "model": "cpu_model"}.get(key.strip().lower())
        if name and name not in out and value.strip().isdigit():
            out[name] = int(value)
    return out if len(out) == 2 else {}


def isa_of(flags: set[str]) -> list[str]:
    return [f for f in ISA_FLAGS if f in flags]


def machine_key(machine: dict[str, Any]) -> str:
    """The machine kind a results table is kept for: CPU model (with its family and model
    numbers where they were recorded) + relevant flags."""
    isa = "+".join(machine.get("isa") or []) or "no-avx2"
    gen = ""
    if "cpu_family" in machine and "cpu_model" in machine:
        gen = f" (family {machine['cpu_family']} model {machine['cpu_model']})"
    return f"{machine.get('cpu', 'unknown')}{gen} [{isa}]"


# -- the C allocator ------------------------------------------------------------------------
# XLA:CPU allocates each execution's temporaries as one buffer (498 MB for a train step of
# configs/bench.py at mask 0.1) with posix_memalign from the worker thread that runs it.
# glibc serves a request that large from a fresh mmap in a thread's arena, whatever
# M_MMAP_THRESHOLD says, and unmaps it on free, so every step page-faults its temporaries
# in again: 140k minor faults and about 0.2 s of system time per step on 2 cores
# (bench/RESULTS.md, "The allocator"). One arena (M_ARENA_MAX 1) without mmap
# (M_MMAP_MAX 0) and a high trim threshold keeps freed memory in the heap for the next step
# (the heap grows over the first few executions, then they fault nothing).
# A thread picks its arena at its first allocation, so this must run before JAX starts its
# CPU client's threads: `import tacmae_jax` does it.

MALLOC_ENV = "TACMAE_CPU_MALLOC"  # reuse (default) | stock: leave glibc's malloc as it is
_M_TRIM_THRESHOLD, _M_MMAP_MAX, _M_ARENA_MAX = -1, -4, -8  # glibc's mallopt parameters
_MALLOC = {"state": None}


def reuse_freed_memory() -> str:
    """Make glibc keep freed memory for reuse instead of unmapping it (see above); once per
    process, before JAX starts. Returns the state: "reuse" (set), "stock" (`$TACMAE_CPU_MALLOC`
    said so), "late" (JAX had started: it cannot help now), "unsupported" (not glibc).

    The cost: memory the process has freed is not given back to the OS, so its resident size
    stays at its peak until it exits."""
    if _MALLOC["state"] is not None:
        return _MALLOC["state"]
    mode = os.environ.get(MALLOC_ENV, "reuse")
    if mode not in ("reuse", "stock"):
        from tacmae_jax.errors import TacMAEError

        raise TacMAEError(f"${MALLOC_ENV}: '{mode}' is not one of reuse, stock")
    if mode == "stock":
        state = "stock"
    elif not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        state = "unsupported"
    elif _jax_started():
        state = "late"
    else:
        try:
            libc = ctypes.CDLL(None)
            ok = all(
                libc.mallopt(param, value) == 1
                for param, value in (
                    (_M_ARENA_MAX, 1),
                    (_M_MMAP_MAX, 0),
                    (_M_TRIM_THRESHOLD, 2**31 - 1),
                )
            )
        except (OSError, AttributeError):
            ok = False
        state = "reuse" if ok else "unsupported"
    _MALLOC["state"] = state
    return state


def _jax_started() -> bool:
    """Whether JAX has started a backend (and its threads); True when it cannot tell."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a JAX without this private helper: stay safe
        return True


def malloc_state() -> str:
    """What `reuse_freed_memory` did in this process ("not set" before it ran)."""
    return _MALLOC["state"] or "not set"
