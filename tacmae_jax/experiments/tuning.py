"""Per-job learning-rate selection on the validation split, the same way for every model.

With `experiment.tune_lr` set (multipliers of a job's configured learning rate: `opt.base_lr`
for TacMAE, MAE, ViT and the oracle, `baseline.lr` for the CNNs), each job first trains its
first seed once per multiplier for `experiment.tune_steps` steps (0: the job's own budget),
scores each on the validation split of the contact it trains on (adequate;
the oracle: partial), and trains its seeds with the best. The score is the model's own
classifier on every patch: the head (TacMAE, ViT, the CNNs), or for MAE, which has none, a
linear probe fitted on its adequate-train features. Ties go to the first listed. Where every
multiplier leaves the job at chance on validation (no better than its commonest class, within
two standard errors of its share over the split's presses, whose frames share a class: a rate
too high for the budget collapses a model to one class),
the search goes on below the smallest (`next_scale`; at most `experiment.tune_extend` more). Each
multiplier's score is kept in the job folder, so a resumed job does not train it again. The
test splits and the partial-contact numbers of adequate-trained models are never read.

The rates are data of one compiled program (the peak learning rate lives in the optimizer
state, `train.optim`): the ViT family trains them side by side as the replicas of one vmapped
step, the same program that then trains the job's other seeds (with `experiment.vmap_seeds`;
else one after another, as the CNNs always do).

With `tune_steps = 0` a tuning run is exactly the first seed's run at that rate (same config,
seed, data order and steps; side by side, up to the vmap's float rounding, as the other seeds
are), so the chosen one is kept and becomes that seed's run
(`experiment.run_job`); the job then trains only its other seeds. Every job's first seed is
thus the run its validation score picked, the same rule for every model; the test split is
still unseen. (A resumed job whose chosen run folder is gone trains every seed.)
The mask-ratio sweep's points take the main TacMAE job's choice (`experiment.run_job`), so
that the ratio is the only thing that changes along the sweep.
"""

from __future__ import annotations

import functools
import shutil
from pathlib import Path

import numpy as np

from tacmae_jax import config as config_lib
from tacmae_jax import fs
from tacmae_jax.config import Config
from tacmae_jax.evaluation import protocol, stats
from tacmae_jax.evaluation.features import extract_batched
from tacmae_jax.experiments import groups
from tacmae_jax.models.tacmae import TacMAE, embed

TUNE_DIR = "tuning"  # under the job folder while it tunes; removed with the job's checkpoints


def scaled(cfg: Config, kind: str, scale: float) -> Config:
    """`cfg` with the learning rate of a job of `kind` multiplied by `scale`."""
    if kind == "baseline":
        return config_lib.replace(cfg, baseline={"lr": cfg.baseline.lr * scale})
    return config_lib.replace(cfg, opt={"base_lr": cfg.opt.base_lr * scale})


def learning_rate(cfg: Config, kind: str) -> float:
    """The configured peak learning rate of a job of `kind` (per step, after batch scaling)."""
    if kind == "baseline":
        return cfg.baseline.lr
    return cfg.opt.base_lr * cfg.train.batch_size / 256


def _val_split(kind: str) -> str:
    return f"{groups.train_role(kind)}/val"


def _head_accuracy(embed_fn, data: protocol.EvalData, split: str, batch: int) -> float:
    x, y = data[split]
    logits = extract_batched(embed_fn, x, batch)[1]
    return float(np.mean(np.argmax(logits, -1) == y))


def score_tacmae(model: TacMAE, params: dict, data: protocol.EvalData, kind: str, ecfg) -> float:
    """Validation accuracy of a ViT-family model: its head, or a linear probe for MAE."""
    split = _val_split(kind)
    fn = functools.partial(embed, model, params)  # the programs evaluation uses
    if "head" in params:
        return _head_accuracy(fn, data, split, ecfg.batch_size)
    train = split.replace("val", "train")
    feats = {s: extract_batched(fn, data[s][0], ecfg.batch_size)[0] for s in (train, split)}
    return protocol.probe(feats, data, train, split, ecfg).val_accuracy


def score_baseline(name: str, cfg: Config, ds, params: dict, data: protocol.EvalData) -> float:
    """Validation accuracy of a CNN baseline's own classifier."""
    fn = groups.baseline_embed(name, cfg, ds, params)
    return _head_accuracy(fn, data, _val_split("baseline"), cfg.eval.batch_size)


def at_chance(accuracy: float, labels: np.ndarray, presses: np.ndarray | None = None) -> bool:
    """Whether a validation accuracy is no better than predicting the split's commonest
    class, within two standard errors of that class's share (the failure of a collapsed
    model). Without `presses` the error is the binomial one, every frame a draw of its own.
    With each frame's press id it is the press-clustered one: a press's frames share its class,
    so a model that predicts one class gets them right or wrong together, and the share's
    error is sqrt(sum over presses of (its frames of that class - share x its frames)^2) / n,
    the binomial error exactly when every press has one frame (as `evaluation.stats` draws
    whole presses for the intervals)."""
    labels = np.asarray(labels)
    n = len(labels)
    counts = np.bincount(labels)
    top = int(np.argmax(counts))
    p = float(counts[top]) / n
    if presses is None:
        se = np.sqrt(p * (1.0 - p) / n)
    else:
        press = stats.press_index(presses, n)
        frames = np.bincount(press)
        hits = np.bincount(press, weights=(labels == top).astype(np.float64))
        se = np.sqrt(np.sum((hits - p * frames) ** 2)) / n
    return accuracy <= p + 2.0 * se


def next_scale(scales: list[float]) -> float:
    """The multiplier below the smallest tried, by the ratio of the two smallest (x1, x2.5:
    x0.4; a grid of one multiplier steps down by 2.5)."""
    lo = sorted(set(scales))
    return float(f"{lo[0] * (lo[0] / lo[1] if len(lo) > 1 else 0.4):.6g}")


def tune(
    job, ds, data: protocol.EvalData, out: Path, *, progress: bool, data_dir: str, vmap: bool
) -> dict:
    """Train `job`'s first seed at each multiplier of `experiment.tune_lr`; return
    `{"scales", "val", "chosen", "lr", "steps", "split", "run", "run_seconds", "extended"}`
    (`chosen`: the best multiplier; `run`: its first-seed run folder, kept when `tune_steps`
    is 0; `extended`: how many multipliers `experiment.tune_extend` added below the grid
    because every one before left the job at chance on validation).

    The rates train as the replicas of one program (the rate is in the optimizer state), side
    by side for the ViT family when `vmap` (as its seeds do), one after another for the CNNs;
    their step-loop seconds are shared equally among them."""
    ex = job.cfg.experiment
    seed = job.seeds[0]
    keep = not ex.tune_steps  # a tuning run is the first seed's own run at that rate
    where = out / TUNE_DIR

    def record(s: float) -> Path:
        return where / f"x{s:g}.json"

    def recorded(s: float) -> dict | None:  # a damaged record is moved aside, the rate redone
        return fs.read_cached_json(record(s), f"training x{s:g} again")

    def train(scales: list[float]) -> None:
        todo = [s for s in scales if recorded(s) is None]
        if not todo:
            return
        cfgs = [scaled(job.cfg, job.kind, s) for s in todo]
        if ex.tune_steps:
            cfgs = [
                config_lib.replace(
                    c, train={"steps": ex.tune_steps}, baseline={"steps": ex.tune_steps}
                )
                for c in cfgs
            ]
        kw = dict(
            progress=progress,
            desc=f"{job.label} lr " + ", ".join(f"x{s:g}" for s in todo),
            run_cfgs=cfgs,
            run_dirs=[where / f"x{s:g}" / f"seed{seed}" for s in todo],
        )
        seeds = [seed] * len(todo)
        if job.kind == "baseline":
            g = groups.train_baseline_group(job.name, cfgs[0], ds, where, seeds, **kw)
            vals = [score_baseline(job.name, cfgs[0], ds, p, data) for p in g.params]
        else:
            role = groups.train_role(job.kind)
            g = groups.train_tacmae_group(
                cfgs[0], ds, where, seeds, vmap=vmap, data_dir=data_dir, role=role, **kw
            )
            model = TacMAE.from_config(cfgs[0].model, tuple(ds.image_shape), ds.num_classes)
            vals = [score_tacmae(model, p, data, job.kind, cfgs[0].eval) for p in g.params]
        for s, v in zip(todo, vals):
            rec = {"scale": s, "val": v, "train_seconds": g.train_seconds / len(todo)}
            fs.write_json(record(s), rec)
        shutil.rmtree(where / groups.CHECKPOINTS, ignore_errors=True)

    def read(scales: list[float]) -> list[dict]:
        return [recorded(s) for s in scales]

    scales = list(ex.tune_lr)
    train(scales)
    recs = read(scales)
    labels = data[_val_split(job.kind)][1]
    presses = protocol.split_presses(ds, _val_split(job.kind))
    extended = 0
    while extended < ex.tune_extend and all(
        at_chance(float(r["val"]), labels, presses) for r in recs
    ):
        scales.append(next_scale(scales))
        extended += 1
        train(scales)
        recs += read(scales[-1:])
    vals = [float(r["val"]) for r in recs]
    secs = [float(r.get("train_seconds", 0.0)) for r in recs]
    best = int(np.argmax(vals))  # the first listed of equal scores (the grid before additions)
    chosen = scales[best]
    run = None
    for scale in scales:
        if not keep or scale != chosen:
            shutil.rmtree(where / f"x{scale:g}", ignore_errors=True)
    if keep:
        kept = where / f"x{chosen:g}" / f"seed{seed}"
        run = str(kept) if groups.complete_run(kept) else None
    return {
        "scales": scales,
        "val": vals,
        "chosen": chosen,
        "lr": learning_rate(scaled(job.cfg, job.kind, chosen), job.kind),
        "steps": ex.tune_steps or None,
        "split": _val_split(job.kind),
        "run": run,  # the chosen rate's run of the first seed, kept for it (or None)
        "run_seconds": secs[best] if run else None,
        "extended": extended,
    }
