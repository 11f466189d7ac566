"""The machine meter: what CPU a benchmark ran on, and how busy other processes kept it.

- `cpu_info()`: the CPU model, its family and model numbers, and the ISA flags that decide
  the matmul paths (avx2, avx512f, avx512_bf16, amx_bf16), from /proc/cpuinfo (or `lscpu`);
  `machine_key` names a machine kind by them, so results of different kinds are never mixed
  in one table (both defined in `tacmae_jax.hardware`).
- `CpuMeter`: the CPU share other processes took during a timed window (from /proc/stat).
"""

from __future__ import annotations

import os
import platform
import socket
import time
from typing import Any

from tacmae_jax import hardware

# the CPU's kind, now in `hardware` (the experiment report names it too); kept importable here
from tacmae_jax.hardware import ISA_FLAGS as ISA_FLAGS
from tacmae_jax.hardware import cpu_generation as cpu_generation
from tacmae_jax.hardware import cpu_info as cpu_info
from tacmae_jax.hardware import isa_of as isa_of
from tacmae_jax.hardware import machine_key as machine_key
from tacmae_jax.hardware import parse_cpuinfo as parse_cpuinfo


def announce_cpu() -> dict[str, Any]:
    """`cpu_info()`, after printing its model, family and flags in two lines (the heading of
    a benchmark script's output)."""
    cpu = cpu_info()
    print(f"cpu: {cpu.get('cpu')} family {cpu.get('cpu_family')} model {cpu.get('cpu_model')}")
    print(f"isa: {', '.join(cpu.get('isa', [])) or '-'}", flush=True)
    return cpu


def machine_info() -> dict[str, Any]:
    """CPU model and flags, cores, memory, versions, host and load at the start of a run."""
    import jax

    mem_gb = None
    try:
        mem_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return {
        "host": socket.gethostname(),
        **cpu_info(),
        "cores": os.cpu_count(),
        "memory_gb": mem_gb,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
        "malloc": hardware.malloc_state(),  # $TACMAE_CPU_MALLOC: see hardware.reuse_freed_memory
    }


class CpuMeter:
    """CPU time taken by *other* processes between `start()` and `stop()`, as a share of all
    cores (0: the machine was ours, 1: every core busy with someone else). Linux only."""

    def __init__(self) -> None:
        self.hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        self.ncpu = os.cpu_count() or 1
        self._t0 = self._busy0 = self._self0 = None

    @staticmethod
    def _busy() -> int | None:
        try:
            with open("/proc/stat") as f:
                v = [int(x) for x in f.readline().split()[1:9]]
        except OSError:
            return None
        return sum(v) - v[3] - v[4]  # all but idle and iowait

    @staticmethod
    def _self() -> int | None:
        try:
            with open("/proc/self/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            return None
        return int(fields[11]) + int(fields[12])  # utime + stime of all threads

    def start(self) -> None:
        self._t0, self._busy0, self._self0 = time.perf_counter(), self._busy(), self._self()

    def stop(self) -> float | None:
        busy, mine, dt = self._busy(), self._self(), time.perf_counter() - self._t0
        if busy is None or mine is None or self._busy0 is None:
            return None
        others = (busy - self._busy0) - (mine - self._self0)
        # a share of at most 1; /proc/stat counts in jiffies, so a window far shorter than one
        # can read any multiple of it
        return min(1.0, max(0.0, others / (self.hz * self.ncpu * max(dt, 1e-9))))
