"""CPU throughput benchmark (the logic lives in `tacmae_jax.benchmark`; `tacmae bench` is the
same): train-step and encoder images/s at mask ratios 0.1..0.9 and for the supervised ViT, in
float32 and bfloat16, with compile and init times, peak memory and matmul-peak shares.

    python bench/throughput.py --config configs/bench.py

`--against-torch` (needs `pip install -e '.[bench]'`) instead times the train step against
the float32 PyTorch reference of `bench/torch_reference.py`: rows interleaved torch, JAX,
torch, JAX ... per mask ratio (each in a fresh process; torch with `set_num_threads(cores)`,
JAX with its default thread pool), steady state after warm-up (`measure.settle`), and
writes this machine kind's table of JAX / torch ratios into bench/RESULTS.md. JAX runs
float32 unless `--dtypes` names more (`--dtypes float32 bfloat16`: each repeat then times
torch, JAX f32, JAX bf16):

    python bench/throughput.py --against-torch --ratios 0.1 0.7 0.9 --repeats 2
"""

import argparse
import dataclasses
import datetime
import json
import os
import subprocess
import sys
from pathlib import Path

from tacmae_jax import config as config_lib
from tacmae_jax.benchmark import machine, measure, report, runner
from tacmae_jax.errors import TacMAEError

HERE = Path(__file__).resolve().parent
NOTE = (
    "Config `{config}`, batch {batch}, torch float32, jax {dtypes}; rows interleaved torch, "
    "jax per mask ratio and repeat, each in a fresh process; images/s are steady state "
    "(compile, warm-up and heap-growing windows excluded), the median of timed windows; "
    "`other load` is the CPU share other processes took during them."
)


def torch_row(config: str, overrides: list[str], ratio: float, batch: int, timing) -> dict:
    job = {
        "config": config,
        "overrides": overrides,
        "mask_ratio": ratio,
        "batch_size": batch,
        "timing": dataclasses.asdict(timing),
    }
    proc = subprocess.run(
        [sys.executable, str(HERE / "torch_reference.py"), "--row", json.dumps(job)],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        raise TacMAEError(f"torch row at mask {ratio} failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def against_torch(args: argparse.Namespace) -> int:
    try:
        import torch
    except ImportError:
        print("throughput: --against-torch needs torch: pip install -e '.[bench]'", file=sys.stderr)
        return 2
    cd = config_lib.load_configdict(args.config)
    config_lib.apply_overrides(cd, args.overrides)
    cfg = config_lib.from_configdict(cd)
    batch = args.batch_size or cfg.train.batch_size
    timing = measure.Timing(
        args.steps, args.windows, args.warmup, args.max_windows, args.max_other_load
    )
    info = {**machine.machine_info(), "torch": torch.__version__}
    rows = []
    for rep in range(args.repeats):
        for ratio in args.ratios:
            t = torch_row(args.config, args.overrides, ratio, batch, timing)
            js = [
                measure.row_in_subprocess(
                    args.config,
                    args.overrides,
                    measure.RowSpec(cfg.model.variant, ratio, dtype, cfg.data.image_size[0], batch),
                    timing,
                    encode=False,
                )
                for dtype in args.dtypes
            ]
            for r in (t, *js):
                rows.append({**r, "repeat": rep})
                if not args.quiet:
                    print(
                        f"repeat {rep} mask {ratio:.1f} {r['framework']:5s} "
                        f"{r.get('compute_dtype', 'float32'):8s}: "
                        f"{r['train_images_per_s']:7.1f} img/s, other load "
                        f"{report.fmt_load(r['other_load'])}",
                        flush=True,
                    )
    env = [f"{k}={os.environ[k]}" for k in ("OMP_WAIT_POLICY",) if k in os.environ]
    command = args.record_command or " ".join([*env, "python bench/throughput.py", *sys.argv[1:]])
    table = report.torch_table(rows)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{datetime.date.today().isoformat()}-{info['host']}-against-torch"
    result = {
        "command": command,
        "machine": info,
        "timing": dataclasses.asdict(timing),
        "rows": rows,
    }
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    (out / f"{stem}.md").write_text(table)
    if args.results_md:
        note = NOTE.format(config=args.config, batch=batch, dtypes=" and ".join(args.dtypes))
        report.update_torch_results(Path(args.results_md), table, command, info, note)
    if not args.quiet:
        print("\n" + table + f"\nwrote {out / stem}.json, .md")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--against-torch" not in argv:
        return runner.main(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runner.add_arguments(p)
    p.add_argument("--against-torch", action="store_true", help="torch f32 vs JAX (--dtypes)")
    p.add_argument("--repeats", type=int, default=2, help="interleaved torch/JAX pairs per ratio")
    p.set_defaults(
        ratios=[0.1, 0.7, 0.9], dtypes=["float32"], steps=3, windows=3, warmup=2, max_windows=6
    )
    try:
        return against_torch(p.parse_args(argv))
    except TacMAEError as e:
        print(f"throughput: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
