"""Train one group of seeds (a TacMAE variant or a CNN baseline) into run folders.

Each seed gets a folder like the one `tacmae pretrain` writes: `config.json`, `metrics.jsonl`,
`loss.png` and `export/` (TacMAE variants) or `params/` (baselines), so that
`tacmae probe --workdir` and the evaluators restore them the same way.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tacmae_jax import config as config_lib
from tacmae_jax import fs, hardware
from tacmae_jax.config import Config
from tacmae_jax.models.cnn import Baseline
from tacmae_jax.models.cnn import embed as cnn_embed
from tacmae_jax.models.tacmae import TacMAE
from tacmae_jax.train import checkpoint, loop, replicas, supervised
from tacmae_jax.train import state as state_lib
from tacmae_jax.train import step as step_lib


@dataclasses.dataclass
class GroupRun:
    seeds: list[int]
    run_dirs: list[Path]
    params: list[dict]  # per seed
    train_seconds: float
    images_per_s: float  # steady state: run_replicas times the steps after the compiling one


def _loaders(cfg: Config, train_sub, seeds, batch_size: int, job: str):
    from tacmae_jax import data
    from tacmae_jax.data.dataset import require_batch

    require_batch(train_sub, batch_size, f"job {job!r}: the train split it trains on")
    return [
        data.TrainLoader(
            train_sub,
            batch_size,
            seed=s,
            normalize=cfg.data.normalize,
            augment=cfg.data.augment,
            prefetch=cfg.data.prefetch,
        )
        for s in seeds
    ]


def train_role(kind: str) -> str:
    """The contact a job of `kind` trains (and chooses its learning rate) on: the oracle
    partial, every other job adequate."""
    return "partial" if kind == "oracle" else "adequate"


def baseline_embed(name: str, cfg: Config, ds, params: dict):
    """`images -> (features, logits)` of a trained CNN baseline (`models.cnn.embed`: jitted,
    one pass, compiled once per architecture)."""
    model = Baseline(name, cfg.baseline, tuple(ds.image_shape), ds.num_classes)
    return functools.partial(cnn_embed, model, params)


def restore_baseline_params(name: str, cfg: Config, ds, run_dir: Path) -> dict:
    """The parameters a baseline group saved in `run_dir/params`."""
    import jax

    model = Baseline(name, cfg.baseline, tuple(ds.image_shape), ds.num_classes)
    abstract = jax.eval_shape(model.init, jax.random.key(0))
    return checkpoint.restore_params(run_dir / "params", abstract)


def complete_run(run_dir: Path) -> bool:
    """Whether a seed folder of a group holds a finished run (its last file is written)."""
    return (run_dir / "baseline.json").is_file() or (
        run_dir / checkpoint.EXPORT_DIR / checkpoint.MODEL_FILE
    ).is_file()


CHECKPOINTS = "checkpoints"  # under the job folder while it trains; removed once it is done

# The init and step functions of each model and optimizer setting, the newest last. The peak
# learning rate is data of the optimizer state (`train.optim`), and every group passes its
# runs' rates (`peaks`, which replace the one an init was built with), so the rates of a
# learning-rate search, a job's seeds and two jobs of one model (the ViT and the oracle) get
# the same functions, whose programs `replicas.run_replicas` then traces and compiles once.
_FUNCTIONS: collections.OrderedDict = collections.OrderedDict()
_FUNCTIONS_KEPT = 16


def _functions(key: tuple, build: Callable[[], tuple[Callable, Callable]]):
    return replicas.keep_newest(_FUNCTIONS, key, build, _FUNCTIONS_KEPT)


def pretrain_functions(model: TacMAE, cfg: Config) -> tuple[Callable, Callable]:
    """New (init(key) -> state, step(state, batch, key)) of pretraining `model` with `cfg.opt`
    / `cfg.train`'s optimizer: the pair `replicas.run_replicas` takes (traced anew)."""
    tx = state_lib.make_optimizer(cfg.opt, cfg.train)

    def init(key):
        return state_lib.create_state(model, tx, key)

    def step(state, batch, key):
        return step_lib.train_step(model, tx, state, batch, key, cfg.train.microbatches)

    return init, step


def tacmae_functions(model: TacMAE, cfg: Config) -> tuple[Callable, Callable]:
    """`pretrain_functions` of `model`, the same functions for every peak learning rate."""
    opt = state_lib.optimizer_key(cfg.opt, cfg.train)
    key = ("tacmae", model, opt, cfg.train.microbatches)
    return _functions(key, lambda: pretrain_functions(model, cfg))


def baseline_functions(model: Baseline, steps: int) -> tuple[Callable, Callable]:
    """(init, step) of training the CNN `model` for `steps` steps, the same functions for every
    `baseline.lr` (its peak learning rate)."""

    def build():
        tx = supervised.baseline_optimizer(model.cfg, steps)

        def init(key):
            return supervised.init_state(model, tx, key)

        def step(state, batch, key):
            return supervised.train_step(model, tx, state, batch, key)

        return init, step

    rateless = dataclasses.replace(model, cfg=dataclasses.replace(model.cfg, lr=0.0))
    return _functions(("baseline", rateless, steps), build)


def _runs(cfg: Config, out: Path, seeds, run_cfgs, run_dirs) -> tuple[list, list, list[str]]:
    """Each run's config (with its seed), folder and checkpoint tag (its seed, or its folder
    under `out` where folders are given)."""
    run_cfgs = [cfg] * len(seeds) if run_cfgs is None else list(run_cfgs)
    tags = [str(s) for s in seeds]
    if run_dirs is None:
        run_dirs = [out / f"seed{s}" for s in seeds]
    else:
        run_dirs = [Path(d) for d in run_dirs]
        tags = [d.relative_to(out).as_posix().replace("/", "_") for d in run_dirs]
    if not len(run_cfgs) == len(run_dirs) == len(seeds):
        raise ValueError("one config and one folder per seed")
    cfgs = [config_lib.replace(c, train={"seed": s}) for c, s in zip(run_cfgs, seeds)]
    return cfgs, run_dirs, tags


def _train(
    init,
    step,
    cfg: Config,
    train_sub,
    seeds,
    steps,
    vmap: bool,
    progress: bool,
    desc: str,
    out,
    peaks=None,
    tags=None,
):
    """Stacked (vmap) or one-by-one training, `concurrent_runs(cfg)` of those at once;
    returns (per-seed params, histories, seconds). Preemption checkpoints go to
    `out/checkpoints/` (see `replicas.run_replicas`)."""
    loaders = _loaders(cfg, train_sub, seeds, cfg.train.batch_size, desc)
    return replicas.train_groups(
        init,
        step,
        seeds,
        loaders,
        steps,
        vmap=vmap,
        log_every=cfg.train.log_every,
        progress=progress,
        desc=desc,
        checkpoint_dir=out / CHECKPOINTS,
        peaks=peaks,
        tags=tags,
        in_flight=cfg.train.in_flight,
        concurrent=concurrent_runs(cfg),
    )


def concurrent_runs(cfg: Config) -> int:
    """How many runs that would train one after another train at once
    (`experiment.concurrent_runs`; 0: all of a call's runs, at most two per usable CPU core).
    Two CNN runs keep 2 cores busy; three at once instead of two and then one alone took
    14.4 s instead of 16.5 (bench/RESULTS.md, "Side by side on threads")."""
    return cfg.experiment.concurrent_runs or 2 * hardware.usable_cores()


def concurrent_evaluations(cfg: Config) -> int:
    """How many of a job's runs are evaluated at once: one per usable CPU core (one run's
    evaluation keeps 1.65 of 2 cores busy, two side by side 1.84-1.95: bench/RESULTS.md), or
    one at a time with `experiment.concurrent_runs` 1 (and in a multi-process run, as its
    training: `replicas.wave_width`)."""
    return 1 if cfg.experiment.concurrent_runs == 1 else hardware.usable_cores()


def side_by_side(fn: Callable[[int], Any], n: int, width: int) -> list:
    """`[fn(i) for i in range(n)]`, the first alone (it compiles the programs the others
    reuse), the rest `width` at a time on threads (`replicas.in_waves`: a signal stops each
    after its current batch); the same results as one after another."""
    if n == 0:
        return []
    first = fn(0)
    rest = replicas.in_waves(fn, list(range(1, n)), width)[1]
    return [first, *(r for wave in rest for r in wave)]


def _write_run(run_dir: Path, cfg: Config, history: list[dict]) -> None:
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    checkpoint.write_config(run_dir, cfg)
    fs.write_text(run_dir / loop.METRICS_FILE, "".join(json.dumps(r) + "\n" for r in history))
    loop.plot_losses(run_dir / loop.METRICS_FILE, run_dir / loop.LOSS_PLOT)


def train_tacmae_group(
    cfg: Config,
    ds,
    out: Path,
    seeds: list[int],
    *,
    vmap: bool,
    progress: bool,
    desc: str,
    data_dir: str,
    role: str = "adequate",
    run_cfgs: list[Config] | None = None,
    run_dirs: list[Path] | None = None,
) -> GroupRun:
    """Pretrain `cfg.model` on the train split of `role` contact (adequate; partial for the
    oracle) for each seed; export every encoder into `out/seed<seed>`.

    `run_cfgs` / `run_dirs` (one per seed) give each run its own config, which may differ from
    `cfg` in the learning rate only (the rates of a learning-rate search: one program trains
    them all, see `optim`), and its own folder."""
    train_sub = ds.select(role=role, split="train")
    model = TacMAE.from_config(cfg.model, tuple(ds.image_shape), ds.num_classes)
    init, step = tacmae_functions(model, cfg)
    cfgs, dirs, tags = _runs(cfg, out, seeds, run_cfgs, run_dirs)
    peaks = [state_lib.peak_lr(c.opt, c.train.batch_size) for c in cfgs]
    params, hist, sec = _train(
        init, step, cfg, train_sub, seeds, cfg.train.steps, vmap, progress, desc, out, peaks, tags
    )
    extra = {
        "data_dir": data_dir,
        "normalize": cfg.data.normalize,
        "class_names": list(ds.class_names),
        **ds.preprocessing,
    }
    for run_cfg, run_dir, p, h in zip(cfgs, dirs, params, hist):
        _write_run(run_dir, run_cfg, h)
        checkpoint.export_model(run_dir, model, p, extra)
    ips = len(seeds) * cfg.train.steps * cfg.train.batch_size / max(sec, 1e-9)
    return GroupRun(list(seeds), dirs, params, sec, ips)


def baseline_steps(cfg: Config) -> int:
    return cfg.baseline.steps or cfg.train.steps


def train_baseline_group(
    name: str,
    cfg: Config,
    ds,
    out: Path,
    seeds: list[int],
    *,
    progress: bool,
    desc: str,
    run_cfgs: list[Config] | None = None,
    run_dirs: list[Path] | None = None,
) -> GroupRun:
    """Supervised training of a CNN baseline on adequate-contact train, for each seed, into
    `out/seed<seed>` (`run_cfgs` / `run_dirs`: as `train_tacmae_group`'s, `baseline.lr`)."""
    train_sub = ds.select(role="adequate", split="train")
    model = Baseline(name, cfg.baseline, tuple(ds.image_shape), ds.num_classes)
    steps = baseline_steps(cfg)
    init, step = baseline_functions(model, steps)
    # Convolutions vmapped over seeds lower to grouped convolutions, which XLA:CPU runs 3-7x
    # slower than the seeds one after another (bench/RESULTS.md, "Seeds"), so the baselines
    # never vmap their seeds: they train them side by side on threads (`concurrent_runs`).
    cfgs, dirs, tags = _runs(cfg, out, seeds, run_cfgs, run_dirs)
    peaks = [c.baseline.lr for c in cfgs]
    params, hist, sec = _train(
        init, step, cfg, train_sub, seeds, steps, False, progress, desc, out, peaks, tags
    )
    for run_dir, run_cfg, p, h in zip(dirs, cfgs, params, hist):
        _write_run(run_dir, run_cfg, h)
        checkpoint.save_params(run_dir / "params", p)
        fs.write_text(
            run_dir / "baseline.json",
            json.dumps(
                {
                    "name": name,
                    "image_shape": list(ds.image_shape),
                    "num_classes": ds.num_classes,
                    "class_names": list(ds.class_names),
                    "normalize": cfg.data.normalize,
                    **ds.preprocessing,
                },
                indent=2,
            ),
        )
    ips = len(seeds) * steps * cfg.train.batch_size / max(sec, 1e-9)
    return GroupRun(list(seeds), dirs, params, sec, ips)
