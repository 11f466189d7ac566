"""The JAX-only benchmark run behind `bench/throughput.py` and `tacmae bench`: the rows (each
in a fresh process), the matmul peaks before and after, the data side, then the report."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
from pathlib import Path
from typing import Any

from tacmae_jax.benchmark.machine import machine_info
from tacmae_jax.benchmark.measure import (
    DTYPES,
    RATIOS,
    Timing,
    add_peak_shares,
    data_throughput,
    matmul_peak,
    measure_row,
    row_in_subprocess,
    row_main,
    row_specs,
)
from tacmae_jax.benchmark.report import (
    data_markdown,
    fmt_load,
    markdown_table,
    plot_ratios,
    update_results_md,
)
from tacmae_jax.errors import TacMAEError


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The benchmark behind `bench/throughput.py` and `tacmae bench`."""
    from tacmae_jax import config as config_lib

    cd = config_lib.load_configdict(args.config)
    config_lib.apply_overrides(cd, args.overrides)
    cfg = config_lib.from_configdict(cd)
    if cfg.data.image_size[0] != cfg.data.image_size[1]:
        raise TacMAEError("the benchmark expects square images (data.image_size)")
    timing = Timing(args.steps, args.windows, args.warmup, args.max_windows, args.max_other_load)
    variant = cfg.model.variant if cfg.model.variant != "vit" else "tacmae"
    specs = row_specs(
        variant,
        tuple(args.ratios),
        tuple(args.dtypes),
        cfg.data.image_size[0],
        args.batch_size or cfg.train.batch_size,
        not args.no_vit,
        None if args.memory_size == 0 else args.memory_size,
    )
    machine = machine_info()
    peaks = {d: matmul_peak(d, args.peak_n)["gflops"] for d in DTYPES}
    rows = []
    for spec in specs:
        if args.in_process:
            row_cd = config_lib.load_configdict(args.config)
            config_lib.apply_overrides(row_cd, args.overrides)
            row = {**measure_row(row_cd, spec, timing), "cold_compile": False}
        else:
            row = row_in_subprocess(args.config, args.overrides, spec, timing)
        rows.append(row)
        if not args.quiet:
            print(
                f"{spec.variant:7s} {spec.image_size}px mask {spec.mask_ratio:.1f} "
                f"{spec.compute_dtype:8s}: train {row['train_images_per_s']:7.1f} img/s, "
                f"encode {row['encode_images_per_s']:7.1f} img/s, compile {row['compile_s']:.1f}s, "
                f"init {row['init_s']:.1f}s, peak {row['peak_rss_mb']:.0f} MB, "
                f"other load {fmt_load(row['other_load'])}",
                flush=True,
            )
    end_peaks = {d: matmul_peak(d, args.peak_n)["gflops"] for d in DTYPES}
    peaks = {d: max(peaks[d], end_peaks[d]) for d in DTYPES}
    add_peak_shares(rows, peaks)
    data = None if args.no_data else data_throughput(Path(args.data_script), args.config)
    return _write(args, rows, peaks, machine, data, timing)


def _write(args, rows, peaks, machine, data, timing) -> dict[str, Any]:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{datetime.date.today().isoformat()}-{machine['host']}"
    command = args.record_command or " ".join(["python bench/throughput.py", *sys.argv[1:]])
    table = markdown_table(rows, peaks, args.peak_n) + data_markdown(data)
    result = {
        "command": command,
        "machine": machine,
        "matmul_peak_gflops": peaks,
        "timing": dataclasses.asdict(timing),
        "rows": rows,
        "data_throughput": data,
    }
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    (out / f"{stem}.md").write_text(table)
    plot_ratios(rows, out / f"{stem}.png")
    if args.results_md:
        update_results_md(Path(args.results_md), table, command, machine)
    if not args.quiet:
        print()
        print(table)
        if data is not None:
            print("data throughput:", json.dumps(data))
        print(f"wrote {out / stem}.json, .md, .png")
    result["paths"] = {k: str(out / f"{stem}.{k}") for k in ("json", "md", "png")}
    return result


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="configs/bench.py", help="configs/<name>.py")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--ratios", type=float, nargs="*", default=list(RATIOS), help="mask ratios")
    p.add_argument("--dtypes", nargs="*", default=list(DTYPES), choices=DTYPES)
    p.add_argument("--batch-size", type=int, default=0, help="default: the config's")
    p.add_argument("--no-vit", action="store_true", help="skip the supervised ViT row")
    p.add_argument(
        "--memory-size", type=int, default=224, help="image size of the memory rows; 0: none"
    )
    p.add_argument("--steps", type=int, default=5, help="train steps per timed window")
    p.add_argument("--windows", type=int, default=5, help="clean timed windows per row")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps after compiling")
    p.add_argument("--max-windows", type=int, default=15, help="windows before giving up")
    p.add_argument("--max-other-load", type=float, default=0.15, help="clean-window threshold")
    p.add_argument("--peak-n", type=int, default=2048, help="size of the peak matmul")
    p.add_argument("--in-process", action="store_true", help="no subprocess per row (tests)")
    p.add_argument("--out", default="bench/results", help="folder for the json/md/png")
    p.add_argument("--results-md", default="bench/RESULTS.md", help="'' to leave it alone")
    p.add_argument("--data-script", default="bench/data_throughput.py")
    p.add_argument("--no-data", action="store_true", help="skip the data-side numbers")
    p.add_argument("--record-command", default=None, help=argparse.SUPPRESS)
    p.add_argument("--quiet", action="store_true")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--row"]:
        row_main(argv[1])
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(p)
    try:
        run(p.parse_args(argv))
    except TacMAEError as e:
        print(f"benchmark: error: {e}", file=sys.stderr)
        return 2
    return 0
