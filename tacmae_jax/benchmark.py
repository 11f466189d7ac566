"""CPU throughput benchmark: train-step and encoder images/s across mask ratios and dtypes.

For each row (a variant, a mask ratio, a compute dtype, an image size) it measures, in a
fresh process so that compile, init and peak memory are cold and independent:

- `train_images_per_s`: median over timed windows of the jitted train step (after warm-up);
- `encode_images_per_s`: the encoder alone on full (unmasked) images, jitted;
- `compile_s` (trace + XLA compile of the train step, with JAX's persistent compilation
  cache off), `init_s` (`create_state`, compile included), `peak_rss_mb` (the process's peak
  resident memory, compile included);
- `flops_per_step` from XLA's cost analysis, hence the achieved GFLOP/s and its share of the
  float32 / bfloat16 matmul peaks measured by the same run (`matmul_peak_share` is the share
  of the row's own dtype).

The machine is shared: every timed window records the CPU share other processes took during
it (from /proc/stat), and the medians use only the windows where that share was below
`--max-other-load` when there are enough of them (`clean_windows` says how many).

    python bench/throughput.py --config configs/bench.py
    tacmae bench --config configs/bench.py --ratios 0.7 --dtypes bfloat16
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tacmae_jax.errors import TacMAEError

RATIOS = (0.1, 0.3, 0.5, 0.7, 0.9)
DTYPES = ("float32", "bfloat16")
RESULTS_BEGIN, RESULTS_END = "<!-- bench:begin -->", "<!-- bench:end -->"


@dataclasses.dataclass(frozen=True)
class RowSpec:
    """One measurement: a model variant at a mask ratio, dtype and image size."""

    variant: str  # the config's MAE variant (tacmae | mae) or "vit" (supervised, no masking)
    mask_ratio: float
    compute_dtype: str
    image_size: int
    batch_size: int


@dataclasses.dataclass(frozen=True)
class Timing:
    """How long to time: `windows` clean windows of `steps` steps after `warmup` steps."""

    steps: int = 5
    windows: int = 5
    warmup: int = 3
    max_windows: int = 15  # give up waiting for a quiet machine after this many
    max_other_load: float = 0.15  # a window is clean if other processes used less CPU


# -- load of other processes ---------------------------------------------------------------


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


def timed_windows(run, timing: Timing) -> dict[str, Any]:
    """Call `run()` (one window of work, returns items done) until `timing.windows` clean
    windows were seen or `max_windows` ran; the median uses the clean ones if there are at
    least half the windows asked, else all of them."""
    meter, rates, loads = CpuMeter(), [], []
    clean: list[int] = []
    while len(rates) < timing.max_windows and len(clean) < timing.windows:
        meter.start()
        t0 = time.perf_counter()
        items = run()
        rates.append(items / (time.perf_counter() - t0))
        loads.append(meter.stop())
        if loads[-1] is None or loads[-1] < timing.max_other_load:
            clean.append(len(rates) - 1)
    used = clean if len(clean) >= max(2, timing.windows // 2) else list(range(len(rates)))
    used_loads = [loads[i] for i in used if loads[i] is not None]
    return {
        "median": statistics.median(rates[i] for i in used),
        "windows": [round(r, 2) for r in rates],
        "other_load": [None if ld is None else round(ld, 3) for ld in loads],
        "clean_windows": len(clean),
        "used_other_load": round(statistics.median(used_loads), 3) if used_loads else None,
    }


# -- matmul peak ---------------------------------------------------------------------------


def matmul_peak(dtype: str, n: int = 2048, timing: Timing = Timing(steps=2)) -> dict[str, Any]:
    """GFLOP/s of one jitted n x n x n matmul in `dtype` (median of clean windows)."""
    import jax
    import jax.numpy as jnp

    a = jnp.ones((n, n), dtype)
    f = jax.jit(lambda x, y: x @ y)
    f(a, a).block_until_ready()

    def window() -> float:
        for _ in range(timing.steps):
            out = f(a, a)
        out.block_until_ready()
        return timing.steps * 2.0 * n**3 / 1e9

    res = timed_windows(window, timing)
    return {"dtype": dtype, "n": n, "gflops": round(res["median"], 1), **res}


# -- one row -------------------------------------------------------------------------------


def _model_and_tx(cd, spec: RowSpec):
    """The typed config, model and optimizer of a row (the config dict is changed in place)."""
    from tacmae_jax import config as config_lib
    from tacmae_jax.models.tacmae import TacMAE
    from tacmae_jax.train.state import lr_schedule, make_optimizer

    cd.model.compute_dtype = spec.compute_dtype
    cd.model.variant = spec.variant
    if spec.variant != "vit":
        cd.model.mask_ratio = spec.mask_ratio
    cd.data.image_size = (spec.image_size, spec.image_size)
    cd.train.batch_size = spec.batch_size
    cfg = config_lib.from_configdict(cd)
    shape = (spec.image_size, spec.image_size, cfg.data.channels)
    model = TacMAE.from_config(cfg.model, shape, cfg.data.synth.num_classes)
    return cfg, model, make_optimizer(cfg.opt, cfg.train), lr_schedule(cfg.opt, cfg.train)


def _peak_rss_mb() -> float:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform != "darwin" else rss / 2**20


def measure_row(cd, spec: RowSpec, timing: Timing) -> dict[str, Any]:
    """Measure one row in this process (see the module docstring for the fields)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tacmae_jax.models.tacmae import encode_features
    from tacmae_jax.train.state import create_state
    from tacmae_jax.train.step import make_train_step

    cfg, model, tx, schedule = _model_and_tx(cd, spec)
    rng = np.random.default_rng(0)
    b = spec.batch_size
    batch = {
        "image": jnp.asarray(rng.random((b, *model.image_shape), dtype=np.float32)),
        "label": jnp.asarray(rng.integers(0, model.num_classes, b), jnp.int32),
    }
    t0 = time.perf_counter()
    state = jax.block_until_ready(create_state(model, tx, jax.random.key(0)))
    init_s = time.perf_counter() - t0

    step = make_train_step(model, tx, schedule)
    key = jax.random.key(1)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan")))

    for _ in range(timing.warmup):
        state, metrics = compiled(state, batch, key)
    jax.block_until_ready(state)

    def train_window() -> int:
        nonlocal state
        for _ in range(timing.steps):
            state, _ = compiled(state, batch, key)
        jax.block_until_ready(state)
        return timing.steps * b

    train = timed_windows(train_window, timing)
    loss = float(jax.device_get(metrics["loss"]))

    enc_params = state.params["encoder"]
    encode_features(model, enc_params, batch["image"]).block_until_ready()

    def encode_window() -> int:
        for _ in range(timing.steps):
            out = encode_features(model, enc_params, batch["image"])
        out.block_until_ready()
        return timing.steps * b

    encode = timed_windows(encode_window, timing)
    return {
        **dataclasses.asdict(spec),
        "num_patches": model.num_patches,
        "train_images_per_s": round(train["median"], 2),
        "encode_images_per_s": round(encode["median"], 2),
        "compile_s": round(compile_s, 2),
        "init_s": round(init_s, 2),
        "peak_rss_mb": round(_peak_rss_mb(), 1),
        "flops_per_step": flops,
        "train_gflops": round(flops * train["median"] / b / 1e9, 2),
        "loss_after_warmup": loss,
        "train_windows": train["windows"],
        "train_other_load": train["other_load"],
        "clean_windows": train["clean_windows"],
        "other_load": train["used_other_load"],
        "encode_windows": encode["windows"],
    }


def _row_in_subprocess(config: str, overrides: list[str], spec: RowSpec, timing: Timing) -> dict:
    """`measure_row` in a fresh Python process: cold compile, own peak memory."""
    payload = json.dumps(
        {
            "config": config,
            "overrides": overrides,
            "spec": dataclasses.asdict(spec),
            "timing": dataclasses.asdict(timing),
        }
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"  # compile times are cold, never cached
    proc = subprocess.run(
        [sys.executable, "-m", "tacmae_jax.benchmark", "--row", payload],
        capture_output=True,
        text=True,
        env=env,
    )
    if proc.returncode != 0:
        raise TacMAEError(f"benchmark row {spec} failed:\n{proc.stderr[-2000:]}")
    return {**json.loads(proc.stdout.strip().splitlines()[-1]), "cold_compile": True}


def _row_main(payload: str) -> None:
    from tacmae_jax import config as config_lib

    p = json.loads(payload)
    cd = config_lib.load_configdict(p["config"])
    config_lib.apply_overrides(cd, p["overrides"])
    row = measure_row(cd, RowSpec(**p["spec"]), Timing(**p["timing"]))
    print(json.dumps(row))


# -- the whole run -------------------------------------------------------------------------


def machine_info() -> dict[str, Any]:
    import jax

    model, flags = platform.processor(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    isa = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    mem_gb = None
    try:
        mem_gb = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        pass
    return {
        "host": socket.gethostname(),
        "cpu": model,
        "cores": os.cpu_count(),
        "isa": isa,
        "memory_gb": mem_gb,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }


def row_specs(
    base_variant: str,
    ratios: tuple[float, ...],
    dtypes: tuple[str, ...],
    image_size: int,
    batch_size: int,
    with_vit: bool,
    memory_size: int | None,
) -> list[RowSpec]:
    """The rows of a run: every ratio and the ViT variant per dtype, then the memory rows
    (the headline ratio 0.7, or the largest ratio asked, at `memory_size` px)."""
    specs = []
    for dtype in dtypes:
        specs += [RowSpec(base_variant, r, dtype, image_size, batch_size) for r in ratios]
        if with_vit:
            specs.append(RowSpec("vit", 0.0, dtype, image_size, batch_size))
    if memory_size:
        ratio = 0.7 if 0.7 in ratios or not ratios else max(ratios)
        specs += [RowSpec(base_variant, ratio, d, memory_size, batch_size) for d in dtypes]
    return specs


def add_peak_shares(rows: list[dict], peaks: dict[str, float]) -> None:
    for row in rows:
        for dtype, gflops in peaks.items():
            row[f"{dtype}_peak_share"] = round(row["train_gflops"] / gflops, 3)
        row["matmul_peak_share"] = row[f"{row['compute_dtype']}_peak_share"]


def markdown_table(rows: list[dict], peaks: dict[str, float], peak_n: int = 2048) -> str:
    head = (
        "| variant | px | mask | dtype | train img/s | encode img/s | GFLOP/step | GFLOP/s "
        "| peak share | compile s | init s | peak RSS MB | other load |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {r['variant']} | {r['image_size']} | {r['mask_ratio']:.1f} | {r['compute_dtype']} "
        f"| {r['train_images_per_s']:.1f} | {r['encode_images_per_s']:.1f} "
        f"| {r['flops_per_step'] / 1e9:.2f} | {r['train_gflops']:.1f} "
        f"| {100 * r['matmul_peak_share']:.0f}% | {r['compile_s']:.1f} | {r['init_s']:.1f} "
        f"| {r['peak_rss_mb']:.0f} | {_fmt_load(r['other_load'])} |"
        for r in rows
    ]
    peak = ", ".join(f"{d} {g:.1f} GFLOP/s" for d, g in peaks.items())
    return head + "\n".join(lines) + f"\n\nMatmul peak ({peak_n}^3, same run): {peak}.\n"


def _fmt_load(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def data_markdown(data: dict | None) -> str:
    """The data side in two lines (taxim rendering, TrainLoader), when it was measured."""
    if not data or "taxim" not in data:
        return "" if not data else f"\nData side: failed ({data.get('error', '')[-200:]}).\n"
    t = data["taxim"][0]
    text = (
        f"\nData side (`bench/data_throughput.py`): taxim {t['frames_per_s']:.1f} frames/s at "
        f"{t['render_hw'][0]}x{t['render_hw'][1]}, batch {t['batch']}"
    )
    if data.get("synth"):
        text += f"; whole synthesis {data['synth'][0]['events_per_s']:.2f} events/s"
    loader = ", ".join(
        f"{r['normalize']}{'+aug' if r['augment'] else ''} {r['batches_per_s']:.0f}"
        for r in data.get("loader", [])
    )
    return text + f"; TrainLoader batches/s (batch {data['loader'][0]['batch']}): {loader}.\n"


def plot_ratios(rows: list[dict], out_png: Path) -> Path:
    """Train images/s against mask ratio, one line per dtype (ViT as a marker at 0)."""
    from matplotlib.figure import Figure  # not pyplot: no global backend switch

    fig = Figure(figsize=(4.8, 3.2), dpi=80)
    ax = fig.subplots()
    size = rows[0]["image_size"] if rows else 0
    for dtype in DTYPES:
        pts = sorted(
            (r["mask_ratio"], r["train_images_per_s"])
            for r in rows
            if r["compute_dtype"] == dtype and r["variant"] != "vit" and r["image_size"] == size
        )
        if pts:
            ax.plot(*zip(*pts), marker="o", label=f"{dtype} train step")
        vit = [r for r in rows if r["compute_dtype"] == dtype and r["variant"] == "vit"]
        if vit:
            ax.scatter([0.0], [vit[0]["train_images_per_s"]], marker="x", label=f"{dtype} ViT")
    ax.set_xlabel("mask ratio")
    ax.set_ylabel("images / s")
    ax.set_title(f"train step, {size} px")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png)
    return out_png


def update_results_md(path: Path, table: str, command: str, machine: dict) -> None:
    """Replace the generated block of `path` (between the markers), keeping the rest."""
    block = (
        f"{RESULTS_BEGIN}\n"
        f"Latest run ({datetime.date.today().isoformat()}), `{command}`\n\n"
        f"Machine: {machine['cpu']}, {machine['cores']} cores, ISA {machine['isa']}, "
        f"{machine['memory_gb']} GB, jax {machine['jax']}, "
        f"1-min load average at start {machine['load_avg_1m']}.\n\n"
        f"{table}{RESULTS_END}"
    )
    text = path.read_text() if path.exists() else "# Benchmark results\n\n"
    if RESULTS_BEGIN in text and RESULTS_END in text:
        pre, rest = text.split(RESULTS_BEGIN, 1)
        text = pre + block + rest.split(RESULTS_END, 1)[1]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)


def data_throughput(script: Path, config: str) -> dict | None:
    """The data side (taxim frames/s, synthesis events/s, loader batches/s) from the data
    engineer's `bench/data_throughput.py`, run as is with `--out` into a temporary file."""
    if not script.is_file():
        return None
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "data.json"
        proc = subprocess.run(
            [sys.executable, str(script), "--config", config, "--out", str(out)],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0 or not out.is_file():
            return {"returncode": proc.returncode, "error": proc.stderr[-2000:]}
        return json.loads(out.read_text())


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
            row = _row_in_subprocess(args.config, args.overrides, spec, timing)
        rows.append(row)
        if not args.quiet:
            print(
                f"{spec.variant:7s} {spec.image_size}px mask {spec.mask_ratio:.1f} "
                f"{spec.compute_dtype:8s}: train {row['train_images_per_s']:7.1f} img/s, "
                f"encode {row['encode_images_per_s']:7.1f} img/s, compile {row['compile_s']:.1f}s, "
                f"init {row['init_s']:.1f}s, peak {row['peak_rss_mb']:.0f} MB, "
                f"other load {_fmt_load(row['other_load'])}",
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
        _row_main(argv[1])
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(p)
    try:
        run(p.parse_args(argv))
    except TacMAEError as e:
        print(f"benchmark: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
