"""The one jit helper of the training paths, with the CPU compiler options.

`jit(fun, ...)` is `jax.jit` plus `compiler_options()`. On CPUs the default is LLVM -O1
(`train.cpu_compile = "o1"`): the train step has many small kernels, and -O1 compiles them
faster at the same steady-state speed (bench/RESULTS.md). `"o0"` (LLVM -O0) halves the
compile again but runs the step about 2x slower: for toy configs whose runs are mostly
compilation (`configs/tiny.py`, the tests). `"stock"` leaves XLA's defaults.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import jax

CPU_COMPILE = ("o1", "o0", "stock")
_LEVEL = {"o1": 1, "o0": 0}
_setting = {"cpu_compile": "o1"}


def set_cpu_compile(name: str) -> None:
    """Choose the compiler options of every later `jit` (the `train.cpu_compile` switch)."""
    if name not in CPU_COMPILE:
        raise ValueError(f"cpu_compile: '{name}' is not one of {', '.join(CPU_COMPILE)}")
    _setting["cpu_compile"] = name


@contextlib.contextmanager
def cpu_compile(name: str) -> Iterator[None]:
    """`set_cpu_compile(name)` for the duration of a run, then the previous setting again."""
    previous = _setting["cpu_compile"]
    set_cpu_compile(name)
    try:
        yield
    finally:
        _setting["cpu_compile"] = previous


def compiler_options(cpu_compile: str | None = None) -> dict[str, Any] | None:
    """XLA options for the training programs under the `cpu_compile` setting."""
    name = _setting["cpu_compile"] if cpu_compile is None else cpu_compile
    if name in _LEVEL and jax.default_backend() == "cpu":
        return {"xla_backend_optimization_level": _LEVEL[name]}
    return None


def jit(fun: Any, **kwargs: Any) -> Any:
    """`jax.jit(fun, **kwargs)` with the training compiler options."""
    return jax.jit(fun, compiler_options=compiler_options(), **kwargs)


def per_setting(fun: Any, **kwargs: Any) -> Any:
    """`fun` jitted (`jit(fun, **kwargs)`) once per compiler setting and kept: for a
    module-level function called eagerly again and again (a state's or a layer's init), which
    a fresh `jit` per call would trace and compile each time."""
    programs: dict[str, Any] = {}

    def call(*args: Any) -> Any:
        setting = repr(compiler_options())
        if setting not in programs:
            programs[setting] = jit(fun, **kwargs)
        return programs[setting](*args)

    return call
