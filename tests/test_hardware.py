"""The process's C allocator (`hardware.reuse_freed_memory`, set by `import tacmae_jax`):
XLA:CPU's per-execution temporaries are kept for the next execution instead of being unmapped
and page-faulted in again. Each case runs in a fresh interpreter, since the setting must come
before JAX starts its threads."""

import os
import platform
import subprocess
import sys

import pytest

glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="the allocator setting is glibc's",
)

# one execution with 64 MB temporaries (a cumulative sum that feeds a reduction), repeated;
# the faults of each call. With `reuse` the heap grows for the first calls (the kernel maps
# its new pages once) and settles at its steady size, after which calls fault nothing.
FAULTS = """
import resource
import tacmae_jax
import jax, jax.numpy as jnp
from tacmae_jax import hardware
x = jnp.ones((4096, 4096), jnp.float32)
f = jax.jit(lambda x: jnp.sum(jnp.cumsum(x, axis=0) * x))
faults = []
for _ in range(20):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    f(x).block_until_ready()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
print(hardware.malloc_state(), *faults)
"""


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    # XLA's own optimisation level, not the suite's -O0 (tests/conftest.py): the case is one
    # large program's run time
    flags = os.environ.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "")
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "XLA_FLAGS": flags.strip(), **env},
    )


@glibc
def test_freed_temporaries_are_reused_not_faulted_in_again():
    reuse = _python(FAULTS, TACMAE_CPU_MALLOC="reuse")
    stock = _python(FAULTS, TACMAE_CPU_MALLOC="stock")
    assert reuse.returncode == 0 and stock.returncode == 0, reuse.stderr[-2000:] + stock.stderr
    state, *faults = reuse.stdout.split("\n")[-2].split()
    stock_state, *stock_faults = stock.stdout.split("\n")[-2].split()
    assert (state, stock_state) == ("reuse", "stock")
    pages = 64 * 2**20 // 4096
    assert min(map(int, stock_faults)) > pages / 2  # glibc maps the temporaries afresh each call
    assert min(map(int, faults[10:])) < pages / 20  # kept in the heap once it has settled


@glibc
def test_too_late_once_jax_has_started_and_bad_values_named():
    late = _python(
        "import jax; jax.numpy.ones(1).block_until_ready()\n"
        "import tacmae_jax; print(tacmae_jax.hardware.malloc_state())",
        TACMAE_CPU_MALLOC="reuse",
    )
    assert late.returncode == 0 and late.stdout.split()[-1] == "late"
    bad = _python("import tacmae_jax", TACMAE_CPU_MALLOC="fast")
    assert bad.returncode != 0
    assert "$TACMAE_CPU_MALLOC: 'fast' is not one of reuse, stock" in bad.stderr
