"""Seeds in one vmapped program vs one after another, for the protocol's replicas.

    python bench/seeds.py --config configs/default.py --seeds 2 --steps 40

Prints images/s (all replicas together; a first pass compiles into a persistent cache, the
second pass is timed) of
`run_replicas` with every seed stacked and with one seed at a time, for a TacMAE variant and
a CNN baseline, on in-memory random images of the configured size.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from tacmae_jax import config as config_lib
from tacmae_jax.models.cnn import Baseline
from tacmae_jax.models.tacmae import TacMAE
from tacmae_jax.train import replicas, supervised
from tacmae_jax.train import state as state_lib
from tacmae_jax.train import step as step_lib


class RandomLoader:
    def __init__(self, shape, batch, classes, seed):
        rng = np.random.default_rng(seed)
        self.batch = {
            "image": rng.random((batch, *shape), dtype=np.float32),
            "label": rng.integers(0, classes, batch).astype(np.int32),
        }

    def iterate(self, start=0, num=None):
        for s in range(start, start + num):
            yield s, self.batch


def _time(init, step, seeds, shape, batch, steps, classes, vmap):
    groups = [list(seeds)] if vmap else [[s] for s in seeds]
    total = 0.0
    for _ in range(2):  # pass 1 compiles, pass 2 is timed
        total = 0.0
        for g in groups:
            loaders = [RandomLoader(shape, batch, classes, s) for s in g]
            t = time.perf_counter()
            replicas.run_replicas(init, step, g, loaders, steps, progress=False)
            total += time.perf_counter() - t
    return len(seeds) * steps * batch / total


def main() -> None:
    import tempfile

    # pass 2 must not pay for compilation: reuse pass 1's executables from a persistent cache
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="seeds-bench-"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/default.py")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=40)
    args = ap.parse_args()
    cfg = config_lib.load_config(args.config)
    shape, b, k = (*cfg.data.image_size, cfg.data.channels), cfg.train.batch_size, 20
    seeds = list(range(args.seeds))
    model = TacMAE.from_config(cfg.model, shape, k)
    tx = state_lib.make_optimizer(cfg.opt, cfg.train)
    cnn = Baseline("yuan", cfg.baseline, shape, k)
    ctx = supervised.baseline_optimizer(cfg.baseline, args.steps)
    cases = {
        f"tacmae@{cfg.model.mask_ratio}": (
            lambda key: state_lib.create_state(model, tx, key),
            lambda s, bt, key: step_lib.train_step(model, tx, s, bt, key),
        ),
        "yuan cnn": (
            lambda key: supervised.init_state(cnn, ctx, key),
            lambda s, bt, key: supervised.train_step(cnn, ctx, s, bt, key),
        ),
    }
    print(f"{jax.device_count()} device(s), batch {b}, {args.seeds} seeds, {args.steps} steps")
    print("| model | vmapped seeds, img/s | sequential seeds, img/s |\n|---|---|---|")
    for name, (init, step) in cases.items():
        v = _time(init, step, seeds, shape, b, args.steps, k, True)
        s = _time(init, step, seeds, shape, b, args.steps, k, False)
        print(f"| {name} | {v:.0f} | {s:.0f} |")


if __name__ == "__main__":
    main()
