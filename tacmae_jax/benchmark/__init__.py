"""CPU throughput benchmark, cut by concern:

- `measure`: one row's steady-state train / encoder images/s (compile and warm-up excluded),
  compile and init seconds, peak memory, FLOPs; the matmul peak; fresh-process rows;
- `machine`: the CPU model and ISA flags (`cpu_info`, `machine_key`) and the meter of other
  processes' CPU load (`CpuMeter`);
- `report`: markdown tables, the ratio plot and `bench/RESULTS.md`'s per-machine blocks;
- `runner`: the JAX-only run behind `bench/throughput.py` and `tacmae bench`;
- `script`: what the bench scripts share: bad input refused in one line, exit 2.

    python bench/throughput.py --config configs/bench.py   # results in bench/results/ only
    python bench/throughput.py --results-md bench/RESULTS.md   # + this machine kind's block
    python bench/throughput.py --against-torch          # needs pip install -e '.[bench]'
    tacmae bench --config configs/bench.py --ratios 0.7 --dtypes bfloat16
"""

from tacmae_jax.benchmark.machine import (
    ISA_FLAGS,
    CpuMeter,
    cpu_info,
    machine_info,
    machine_key,
    parse_cpuinfo,
)
from tacmae_jax.benchmark.measure import (
    DTYPES,
    RATIOS,
    RowSpec,
    Timing,
    add_peak_shares,
    matmul_peak,
    measure_row,
    row_in_subprocess,
    row_specs,
    timed_windows,
)
from tacmae_jax.benchmark.report import (
    RESULTS_BEGIN,
    RESULTS_END,
    markdown_table,
    plot_ratios,
    torch_table,
    update_results_md,
    update_torch_results,
)
from tacmae_jax.benchmark.runner import add_arguments, main, run

__all__ = [
    "DTYPES",
    "ISA_FLAGS",
    "RATIOS",
    "RESULTS_BEGIN",
    "RESULTS_END",
    "CpuMeter",
    "RowSpec",
    "Timing",
    "add_arguments",
    "add_peak_shares",
    "cpu_info",
    "machine_info",
    "machine_key",
    "main",
    "markdown_table",
    "matmul_peak",
    "measure_row",
    "parse_cpuinfo",
    "plot_ratios",
    "row_in_subprocess",
    "row_specs",
    "run",
    "timed_windows",
    "torch_table",
    "update_results_md",
    "update_torch_results",
]
