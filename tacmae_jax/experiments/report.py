"""Figures and the markdown report of an experiment (our numbers beside the paper's)."""

from __future__ import annotations

import platform
from pathlib import Path

import jax
import numpy as np

from tacmae_jax import fs, hardware
from tacmae_jax.config import Config
from tacmae_jax.evaluation import inputs, protocol, stats
from tacmae_jax.evaluation.protocol import upgrade


def _subplots(*grid, figsize, dpi, **kw):
    """A figure and its axes without pyplot: no global backend switch (an inline notebook
    backend keeps working), nothing left open (`savefig` renders with Agg)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    return fig, fig.subplots(*grid, **kw)


def _ms(result: dict, key: str) -> tuple[float, float]:
    vals = np.asarray([s[key] for s in result["seeds"]], np.float64) * 100
    return float(vals.mean()), float(vals.std())


# -- figures --------------------------------------------------------------------------------


def ratio_figure(done: dict, out: Path) -> Path | None:
    pts = sorted(
        (r["mask_ratio"], _ms(r, "zero_shot"), _ms(r, "probe"))
        for r in done.values()
        if r["kind"] == "sweep"
    )
    if not pts:
        return None
    x = [p[0] * 100 for p in pts]
    fig, ax = _subplots(figsize=(4.8, 3.2), dpi=110)
    ax.errorbar(
        x,
        [p[2][0] for p in pts],
        [p[2][1] for p in pts],
        color="tab:red",
        marker="o",
        capsize=3,
        label="linear probe",
    )
    ax.errorbar(
        x,
        [p[1][0] for p in pts],
        [p[1][1] for p in pts],
        color="tab:blue",
        marker="s",
        capsize=3,
        label="zero-shot transfer",
    )
    ax.set_xlabel("masking ratio (%)")
    ax.set_ylabel("partial-contact accuracy (%)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fs.write_figure(fig, out)
    return out


def training_curves(done: dict, out: Path) -> Path | None:
    from tacmae_jax.train.loop import read_metrics

    fig, axes = _subplots(1, 2, figsize=(8, 3), dpi=100)
    drawn = False
    for name, r in done.items():
        if r["kind"] == "sweep" or not r["seeds"]:
            continue
        rows = read_metrics(r["seeds"][0]["run_dir"])
        steps = [row["step"] for row in rows]
        if r["kind"] != "baseline" and any(row.get("rec") for row in rows):
            axes[0].plot(steps, [row["rec"] for row in rows], label=name)
        if any(row.get("ce") for row in rows):
            axes[1].plot(steps, [row["ce"] for row in rows], label=name)
        drawn = True
    if not drawn:
        return None
    axes[0].set_title("reconstruction loss (masked patches)")
    axes[1].set_title("cross-entropy (adequate train)")
    for ax in axes:
        ax.set_xlabel("step")
        ax.set_yscale("log")
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    fs.write_figure(fig, out)
    return out


def confusion_figure(cm: list[list[int]], class_names: list[str], out: Path) -> Path:
    cm = np.asarray(cm, np.float64)
    norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    k = len(class_names)
    size = min(2.5 + 0.28 * k, 9)
    fig, ax = _subplots(figsize=(size, size), dpi=100)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(k), class_names, rotation=90, fontsize=6)
    ax.set_yticks(range(k), class_names, fontsize=6)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title("TacMAE zero-shot, partial contact", fontsize=9)
    fig.tight_layout()
    fs.write_figure(fig, out)
    return out


def _recon_model(done: dict, ratio: float):
    """The run trained at `ratio` (a sweep point) if any, else the main TacMAE run."""
    from tacmae_jax.train.checkpoint import load_export

    for r in done.values():
        if (
            r["kind"] in ("sweep", "variant")
            and r["label"].startswith("tacmae")
            and r["mask_ratio"] is not None
            and abs(r["mask_ratio"] - ratio) < 1e-9
        ):
            run = r["seeds"][0]["run_dir"]
            break
    else:
        run = done["tacmae"]["seeds"][0]["run_dir"] if "tacmae" in done else None
    if run is None:
        return None, None
    model, params, _ = load_export(run, parts=("encoder", "decoder"))
    return model, params


def reconstruction_figure(cfg: Config, done: dict, ds, out: Path) -> Path | None:
    """Rows: a flat, a fold and a random adequate-contact test frame. Columns: the frame,
    then for each ratio the masked input and the reconstruction (visible patches pasted).
    None (no figure) where `experiment.recon_ratios` is empty: the frames alone are no
    reconstruction figure."""
    from tacmae_jax.evaluation.reconstruction import reconstruct_images

    if not cfg.experiment.recon_ratios:
        return None

    sub = ds.select(role="adequate", split="test")
    if len(sub) == 0:
        sub = ds.select(role="adequate", split="train")
    places = list(sub.placements)
    rows = []
    for want in ("flat", "fold", "random"):
        idx = [i for i, p in enumerate(places) if p == want]
        rows.append((want, idx[0] if idx else None))
    if all(i is None for _, i in rows):
        rows = [("sample", i) for i in range(min(3, len(sub)))]
    rows = [(n, i) for n, i in rows if i is not None]
    imgs = sub.arrays(cfg.data.normalize)[[i for _, i in rows]]
    ratios = list(cfg.experiment.recon_ratios)
    fig, axes = _subplots(
        len(rows),
        1 + 2 * len(ratios),
        figsize=(1.3 * (1 + 2 * len(ratios)), 1.4 * len(rows)),
        dpi=110,
        squeeze=False,
    )
    for c, ratio in enumerate(ratios):
        model, params = _recon_model(done, ratio)
        if model is None:
            return None
        masked, pasted, _ = reconstruct_images(
            model, params, imgs, jax.random.key(c), ratio, batch_size=cfg.eval.batch_size
        )  # the program the job's reconstruction loss compiled
        for r in range(len(rows)):
            axes[r, 1 + 2 * c].imshow(np.clip(masked[r], 0, 1))
            axes[r, 2 + 2 * c].imshow(np.clip(pasted[r], 0, 1))
        axes[0, 1 + 2 * c].set_title(f"masked {ratio:.0%}", fontsize=7)
        axes[0, 2 + 2 * c].set_title(f"recon. {ratio:.0%}", fontsize=7)
    for r, (name, _) in enumerate(rows):
        axes[r, 0].imshow(np.clip(imgs[r], 0, 1))
        axes[r, 0].set_ylabel(name, fontsize=8)
    axes[0, 0].set_title("frame", fontsize=7)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fs.write_figure(fig, out)
    return out


def make_figures(cfg: Config, workdir: Path, done: dict, ds, evdata) -> dict[str, str]:
    done = upgrade(done)
    figs = {}
    for name, fn in (
        ("ratio", lambda p: ratio_figure(done, p)),
        ("training", lambda p: training_curves(done, p)),
        ("reconstructions", lambda p: reconstruction_figure(cfg, done, ds, p)),
    ):
        path = fn(workdir / f"{name}.png")
        if path is not None:
            figs[name] = path.name
    if "tacmae" in done:
        cm = done["tacmae"]["seeds"][0]["zero_shot_confusion"]
        figs["confusion"] = confusion_figure(cm, evdata.class_names, workdir / "confusion.png").name
    return figs


# -- numbers --------------------------------------------------------------------------------

METRICS = tuple(protocol.METRIC_SPLITS)  # partial test twice, then adequate test
MODES = ("all", "contact")


def _mode_evals(result: dict, mode: str) -> list[dict] | None:
    """Each seed's numbers in input `mode`; a result from before the input modes counts as
    `all` (every patch was what it evaluated). None when the mode was not evaluated."""
    evals = []
    for s in result["seeds"]:
        m = s.get("modes", {}).get(mode)
        if m is None and mode == "all" and "modes" not in s:
            m = s
        if m is None:
            return None
        evals.append(m)
    return evals


def _cell_stats(evals: list[dict], key: str, presses: dict | None = None) -> dict | None:
    """Mean and std over seeds (%), and the bootstrap interval when every seed kept its
    per-frame results (`lo`, `hi` None otherwise), the frames drawn by press."""
    vals = [e.get(key) for e in evals]
    if not vals or any(v is None or not np.isfinite(v) for v in vals):
        return None
    arr = np.asarray(vals, np.float64) * 100
    out = {"mean": float(arr.mean()), "std": float(arr.std()), "lo": None, "hi": None}
    correct = _correct(evals, key)
    if correct is not None:
        ids = protocol.matching_presses(presses, key, len(correct[0]))
        ci = stats.accuracy_interval(correct, ids)
        out.update(lo=ci["lo"], hi=ci["hi"])
    return out


def _correct(evals: list[dict] | None, key: str) -> list | None:
    """The per-seed 0/1 lists of `key`, if every seed has them (same length)."""
    if not evals:
        return None
    lists = [e.get(f"{key}_correct") for e in evals]
    if any(not c for c in lists) or len({len(c) for c in lists}) != 1:
        return None
    return lists


REC_KEYS = ("rec", "rec_touched", "rec_untouched", "untouched_share", "train_untouched_share")


def _reconstruction(result: dict) -> dict | None:
    """Mean over seeds of each seed's `reconstruction` (protocol.reconstruction_by_contact)."""
    recs = [e["reconstruction"] for e in result.get("seeds", []) if e.get("reconstruction")]
    if not recs:
        return None
    out = {}
    for k in REC_KEYS:  # NaN: no such hidden patch (none at all at mask ratio 0)
        vals = [r[k] for r in recs if r.get(k) is not None and np.isfinite(r[k])]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out


def _rec_cell(v: float) -> str:
    """A reconstruction loss in the report's table; '-' where no hidden patch of that kind
    was there to score (a NaN: at mask ratio 0 the model hides none)."""
    return f"{v:.3f}" if v is not None and np.isfinite(v) else "-"


# A head has left chance where its train-batch cross-entropy, averaged over `CURVE_WINDOW`
# logged steps around it (the batches are small), falls below `CHANCE_SHARE` x ln(classes).
CHANCE_SHARE = 0.9
CURVE_WINDOW = 3
SLOW_START = 0.5  # the report names a job whose seeds spent more than this share at chance


def chance_bar(num_classes: int, share: float = CHANCE_SHARE) -> float:
    """The cross-entropy below which a head has left chance: `share` x ln(`num_classes`)."""
    return share * float(np.log(num_classes))


def left_chance(
    metrics: list[dict], num_classes: int, share: float = CHANCE_SHARE, window: int = CURVE_WINDOW
) -> int | None:
    """The first logged step whose train-batch cross-entropy, averaged over the `window` logs
    centred on it, lies below `share` x ln(`num_classes`) (a head at chance reads ln C), or
    None if none does (or the run logs no cross-entropy: a model without a head)."""
    logged = [(m["step"], m["ce"]) for m in metrics if m.get("ce") is not None]
    if not any(ce > 0 for _, ce in logged):
        return None
    bar = chance_bar(num_classes, share)
    for lo in range(len(logged) - window + 1):
        if np.mean([ce for _, ce in logged[lo : lo + window]]) < bar:
            return int(logged[lo + window // 2][0])
    return None


def training_curve(metrics: list[dict], num_classes: int) -> dict | None:
    """One run's head from its logged train batches: the step it left chance (`left_chance`),
    its last step, and its cross-entropy and accuracy at the end (mean of the last
    `CURVE_WINDOW` logs). None for a run without a head's cross-entropy, and for one that
    logged fewer batches than the window (`train.log_every` near `train.steps`: the first
    and the last step): no window is there to leave chance in, and 'never' would be a claim
    the logs cannot make."""
    logged = [m for m in metrics if m.get("ce") is not None and m.get("acc") is not None]
    if not any(m["ce"] > 0 for m in logged) or len(logged) < CURVE_WINDOW:
        return None
    tail = logged[-CURVE_WINDOW:]
    return {
        "left_chance": left_chance(metrics, num_classes),
        "steps": int(logged[-1]["step"]),
        "final_ce": float(np.mean([m["ce"] for m in tail])),
        "final_acc": float(np.mean([m["acc"] for m in tail])),
    }


def _curves(name: str, r: dict, num_classes: int, workdir: Path | None) -> list[dict] | None:
    """`training_curve` of each seed of job `name` whose metrics can be read (the run folder
    as recorded, or under `workdir/runs/<job>/` where the experiment folder has moved)."""
    from tacmae_jax.train.loop import read_metrics

    if r["kind"] == "sweep":
        return None
    out = []
    for seed in r["seeds"]:
        run = Path(seed.get("run_dir", ""))
        if not (run / "metrics.jsonl").is_file() and workdir is not None:
            run = Path(workdir) / "runs" / name / run.name
        try:
            curve = training_curve(read_metrics(run), num_classes)
        except (OSError, ValueError, KeyError, TypeError):
            return None
        if curve is None:
            return None
        out.append(curve)
    return out or None


def at_chance_share(curve: dict) -> float:
    """The share of a run's steps spent at chance (`training_curve`): all of them where it
    never left it."""
    left = curve["left_chance"]
    return (left if left is not None else curve["steps"]) / curve["steps"]


def summarize(
    cfg: Config,
    done: dict,
    ds,
    data_path,
    timing: dict,
    seconds: float,
    workdir: Path | None = None,
    machines: list[str] | None = None,
) -> dict:
    """results.json's content from the finished jobs `done` (their `result.json`); `workdir`
    (the experiment folder) finds each seed's metrics where the folder has moved; `machines`
    the `machine_line` of each invocation that ran jobs or the transfer study, stopped ones
    included (this host's where none is recorded)."""
    from tacmae_jax.experiments.paper import paper_numbers

    done = upgrade(done)  # jobs' result.json from before the probe's rename too
    presses = protocol.press_ids(ds)
    rows, correct = {}, {}
    for name, r in done.items():
        modes, correct[name] = {}, {}
        for mode in MODES:
            evals = _mode_evals(r, mode)
            if evals is None:
                continue
            modes[mode] = {k: _cell_stats(evals, k, presses) for k in METRICS}
            correct[name][mode] = {k: _correct(evals, k) for k in METRICS}
            shares = [e.get("visible_share") for e in evals]
            if all(v is not None for v in shares):
                modes[mode]["visible_share"] = float(np.mean(shares))
        wall, train = r.get("wall_seconds"), r.get("train_seconds")
        rows[name] = {
            "kind": r["kind"],
            "label": r["label"],
            "mask_ratio": r["mask_ratio"],
            "zero_shot": _ms(r, "zero_shot"),  # the headline mode (eval.input), mean, std
            "probe": _ms(r, "probe"),
            "modes": modes,
            "n_seeds": len(r["seeds"]),
            "train_seconds": train,
            "wall_seconds": wall,
            "train_share": train / wall if train is not None and wall else None,
            "images_per_s": r.get("images_per_s"),
            "lr": r.get("lr"),
            "tuning": r.get("tuning"),
            "reconstruction": _reconstruction(r),
            "curves": _curves(name, r, ds.num_classes, workdir),
        }
    counts = {
        f"{role}/{split}": len(ds.select(role=role, split=split))
        for role in ("adequate", "partial")
        for split in ("train", "val", "test")
    }
    trained = sum(r.get("train_seconds") or 0.0 for k, r in done.items() if k in timing)
    contact = [
        e["contact_share"]
        for r in done.values()
        for e in (_mode_evals(r, "contact") or [])
        if "contact_share" in e
    ]
    return {
        "config": cfg.name,
        "data": str(data_path),
        "num_classes": ds.num_classes,
        "counts": counts,
        "rows": rows,
        "input": cfg.eval.input,
        "checks": orderings(rows, correct, cfg.eval.input, presses),
        "checks_by_mode": {m: orderings(rows, correct, m, presses) for m in MODES},
        "stats": {
            "resampled": "presses",  # whole presses with replacement (before: single frames)
            "test_presses": {k: int(len(np.unique(v))) for k, v in presses.items()},
            "resamples": stats.RESAMPLES,
            "rng_seed": stats.RNG_SEED,
            "level": stats.LEVEL,
            "coverage": inputs.COVERAGE,
        },
        "contact_share_partial_test": float(contact[0]) if contact else None,
        "paper": paper_numbers(),
        "seconds": seconds,
        "job_seconds": timing,
        "train_share": trained / seconds if seconds else None,
        "machine": "; ".join(dict.fromkeys(machines)) if machines else machine_line(cfg),
        "settings": _settings(cfg),
    }


def machine_line(cfg: Config) -> str:
    """This host as the report names it: the CPU kind (model name, family and model numbers,
    matmul flags, `hardware.machine_key`), usable cores, jax, and the compute dtype
    `model.compute_dtype` resolves to here (`auto` follows the CPU). Accuracies differ in
    their last digits between CPU kinds, so a run says which one it ran on."""
    dtype = hardware.resolve_compute_dtype(cfg.model.compute_dtype)
    return (
        f"{platform.machine()} {hardware.machine_key(hardware.cpu_info())}, "
        f"{hardware.usable_cores()} cores, "
        f"jax {jax.__version__}, compute {dtype}"
    )


def _settings(cfg: Config) -> dict:
    m, d, t = cfg.model, cfg.data, cfg.train
    return {
        "image_size": list(d.image_size),
        "patch_size": m.patch_size,
        "encoder": f"{m.enc_depth}x{m.enc_dim} ({m.enc_heads} heads)",
        "decoder": f"{m.dec_depth}x{m.dec_dim} ({m.dec_heads} heads)",
        "steps": t.steps,
        "batch_size": t.batch_size,
        "mask_ratio": m.mask_ratio,
        "seeds": cfg.experiment.seeds,
        "sweep_ratios": list(cfg.experiment.sweep_ratios),
        "normalize": d.normalize,
    }


PAPER_BEST_RATIO = 0.7  # the paper's ratio figure peaks here


def orderings(rows: dict, correct: dict, mode: str, presses: dict | None = None) -> list[dict]:
    """The paper's claims on our numbers in input `mode`: the paired difference (same test
    frames, same seed indices) with its 95% bootstrap interval and a verdict (`stats`), the
    frames drawn by press where `presses` (`protocol.press_ids`) gives them."""
    checks = []

    def add(text, a, b, metric):
        if a not in rows or b not in rows or mode not in rows[a]["modes"]:
            return
        if mode not in rows[b]["modes"]:
            return
        ca = correct.get(a, {}).get(mode, {}).get(metric)
        cb = correct.get(b, {}).get(mode, {}).get(metric)
        ma, mb = rows[a]["modes"][mode][metric], rows[b]["modes"][mode][metric]
        if ma is None or mb is None:
            return
        check = {"claim": text, "mode": mode, "metric": metric, "values": [ma["mean"], mb["mean"]]}
        if ca is not None and cb is not None and len(ca[0]) == len(cb[0]):
            ids = protocol.matching_presses(presses, metric, len(ca[0]))
            check.update(stats.paired_difference(ca, cb, ids))
        else:  # an old result without per-frame predictions: no interval, no verdict
            check.update(diff=ma["mean"] - mb["mean"], lo=None, hi=None, verdict="unresolved")
        checks.append(check)

    zs, lp = "zero-shot transfer", "the linear probe"
    add(f"TacMAE above the supervised ViT in {zs}", "tacmae", "vit", "zero_shot")
    add(f"TacMAE above plain MAE in {zs}", "tacmae", "mae", "zero_shot")
    add(f"ViT above plain MAE in {zs}", "vit", "mae", "zero_shot")
    add(f"TacMAE above the supervised ViT with {lp}", "tacmae", "vit", "probe")
    add(f"TacMAE above plain MAE with {lp}", "tacmae", "mae", "probe")
    for b in ("yuan", "cao"):
        add(f"TacMAE above {b} in {zs}", "tacmae", b, "zero_shot")
        add(f"TacMAE above {b} with {lp}", "tacmae", b, "probe")
    sweep = {r["mask_ratio"]: k for k, r in rows.items() if r["kind"] == "sweep"}
    best = next((k for r, k in sweep.items() if abs(r - PAPER_BEST_RATIO) < 1e-9), None)
    for r, k in sorted(sweep.items()):
        if best is not None and k != best:
            add(f"masking {PAPER_BEST_RATIO:.0%} above {r:.0%} with {lp}", best, k, "probe")
    return checks


def _ci(cell: dict | None) -> str:
    """`mean [lo, hi]` (the 95% interval), or `mean ± std` for an old result without it."""
    if cell is None:
        return "–"
    if cell.get("lo") is None:
        return f"{cell['mean']:.1f} ± {cell['std']:.1f}"
    return f"{cell['mean']:.1f} [{cell['lo']:.1f}, {cell['hi']:.1f}]"


def _row_cells(row: dict, mode: str) -> list[str] | None:
    m = row.get("modes", {}).get(mode)
    if m is None:
        if mode != "all":
            return None
        m = {  # a results.json from before the input modes: mean ± std of every patch
            "zero_shot": {"mean": row["zero_shot"][0], "std": row["zero_shot"][1]},
            "probe": {"mean": row["probe"][0], "std": row["probe"][1]},
            "adequate": None,
        }
    return [_ci(m.get(k)) for k in METRICS]


def _table(rows: dict, keys: list[str], names: dict, paper: dict, modes) -> list[str]:
    out = [
        "| network | input | zero-shot | linear probe | adequate test | zero-shot (paper) "
        "| fine-tune (paper) |",
        "|---|---|---|---|---|---|---|",
    ]
    for k in keys:
        if k not in rows:
            continue
        for mode in modes:
            cells = _row_cells(rows[k], mode)
            if cells is None:
                continue
            p = paper.get(k)
            ref = [f"{p[0]} ± {p[1]}", f"{p[2]} ± {p[3]}"] if p and mode == "all" else ["", ""]
            out.append(f"| {names[k]} | {mode} | " + " | ".join(cells + ref) + " |")
    missing = [names[k] for k in keys if k not in rows]
    if missing:  # a folder run with --only, or a config that leaves a job out
        out += ["", f"Not in this folder's finished jobs: {', '.join(missing)}."]
    return out


ORACLE = "oracle"
ORACLE_NAME = "ceiling: ViT trained on partial contact"


def _verdict_text(c: dict) -> str:
    if "verdict" not in c:  # an old results.json: a comparison of means, not a verdict
        return f"unresolved (no interval in this old result; means {c['values'][0]:.1f}, " + (
            f"{c['values'][1]:.1f})"
        )
    mark = c["verdict"] if c["verdict"] == "holds" else f"**{c['verdict']}**"
    if c.get("lo") is None:
        return f"{mark} (means {c['values'][0]:.1f} vs {c['values'][1]:.1f}; no interval)"
    return (
        f"{mark}: {c['diff']:+.1f} points [{c['lo']:+.1f}, {c['hi']:+.1f}] "
        f"({c['values'][0]:.1f} vs {c['values'][1]:.1f})"
    )


def load_results(path: str | Path) -> dict:
    """An experiment's results.json, older ones included (their keys renamed: `upgrade`)."""
    import json

    return upgrade(json.loads(Path(path).read_text()))


_VARIANT_NAMES = {"mae": "MAE", "vit": "the supervised ViT", "tacmae": "TacMAE"}


def _ceiling_note(rows: dict, mode: str) -> str:
    """A sentence when a model of the ceiling's own family (the ViT variants, trained on
    adequate contact) transfers to partial contact better than the ceiling learns it (input
    `mode`): then the ceiling bounds nothing at this budget. Empty otherwise. (A CNN above it
    says something about the architectures, not about the ceiling's training.)"""

    def zero_shot(name: str) -> float | None:
        cell = rows.get(name, {}).get("modes", {}).get(mode, {}).get("zero_shot")
        return None if cell is None else cell["mean"]

    ceiling = zero_shot(ORACLE)
    if ceiling is None:
        return ""
    above = [
        (v, k)
        for k, r in rows.items()
        if r["kind"] == "variant" and (v := zero_shot(k)) is not None and v > ceiling
    ]
    if not above:
        return ""
    v, k = max(above)
    return (
        f" Here it reads below the zero-shot transfer of {_VARIANT_NAMES.get(k, k)} trained on "
        f"adequate contact ({ceiling:.1f}% against {v:.1f}%, input `{mode}`): at this budget "
        "it has not learnt partial contact from its own frames, so it bounds nothing."
    )


def _resampled_unit(st: dict) -> str:
    """What one interval draws: whole presses (their frames together), or, in a report from
    before, single frames."""
    if st.get("resampled") != "presses":
        return "frames"
    n = st.get("test_presses", {})
    return (
        f"presses, each with all its frames: {n.get('zero_shot', '?')} partial-contact and "
        f"{n.get('adequate', '?')} adequate-contact test presses"
    )


def _curves_section(rows: dict, num_classes: int, batch: int, mode: str) -> list[str]:
    """The report's training-curves table (the rows with `curves`), or nothing."""
    rows = {k: r for k, r in rows.items() if r.get("curves")}
    if not rows:
        return []
    bar = chance_bar(num_classes)
    out = [
        "",
        "## Training curves",
        "",
        f"From each seed's logged train batches (`metrics.jsonl`, batches of {batch}): the "
        "step at which its classifier left chance (the mean cross-entropy of the "
        f"{CURVE_WINDOW} logs around it below {CHANCE_SHARE:g} x ln {num_classes} = "
        f"{bar:.2f}), and its cross-entropy and accuracy on its last {CURVE_WINDOW} logged "
        "batches, beside the test accuracy of its own classifier on the contact it trained on "
        f"(adequate; the ceiling: partial), input `{mode}`. A job that left chance late spent "
        "that share of its budget at chance; one that classifies its train batches far better "
        "than its test frames has fitted its training frames.",
        "",
        "| job | left chance at step (each seed) | steps at chance | train ce at the end "
        "| train-batch accuracy at the end | test accuracy, its own contact |",
        "|---|---|---|---|---|---|",
    ]
    slow = []
    for name, r in rows.items():
        cs = r["curves"]
        at = [c["left_chance"] if c["left_chance"] is not None else "never" for c in cs]
        share = float(np.mean([at_chance_share(c) for c in cs]))
        if share > SLOW_START:
            slow.append(f"{name} ({share:.0%})")
        key = "zero_shot" if r["kind"] == "oracle" else "adequate"
        test = r.get("modes", {}).get(mode, {}).get(key)
        out.append(
            f"| {name} | {', '.join(map(str, at))} of {cs[0]['steps']} | {share:.0%} | "
            f"{np.mean([c['final_ce'] for c in cs]):.2f} | "
            f"{100 * np.mean([c['final_acc'] for c in cs]):.1f}% | "
            f"{_ci(test) if test else '-'} |"
        )
    if slow:
        out += [
            "",
            "Spent more than half of their steps at chance: "
            + ", ".join(slow)
            + ". Their numbers measure how soon they start to learn more than what they learn; "
            "more steps (`train.steps`) would change them.",
        ]
    return out


def markdown(res: dict) -> str:
    res = upgrade(res)
    rows, paper = res["rows"], res["paper"]
    s = res["settings"]
    headline = res.get("input", "all")
    modes = [m for m in MODES if any(m in r.get("modes", {"all": 0}) for r in rows.values())]
    st = res.get("stats")
    out = [f"# TacMAE experiment report ({res['config']})", ""]
    out += [
        f"Data: `{res['data']}`, {res['num_classes']} classes; frames per split: "
        + ", ".join(f"{k} {v}" for k, v in res["counts"].items())
        + ".",
        f"Model: {s['image_size'][0]}x{s['image_size'][1]} images, patch {s['patch_size']}, "
        f"encoder {s['encoder']}, decoder {s['decoder']}; {s['steps']} steps of batch "
        f"{s['batch_size']}; {s['seeds']} seed{'s' * (s['seeds'] != 1)}; input "
        f"`{s['normalize']}`.",
        f"Machine: {res['machine']}. Total time: {res['seconds'] / 60:.1f} min "
        f"(wall, over {res.get('invocations', 1)} invocation(s) of `tacmae experiment`).",
        "",
    ]
    if st:
        share = res.get("contact_share_partial_test")
        out += [
            (
                "Accuracies are the mean over seeds with a 95% bootstrap interval `[lo, hi]` "
                f"({st['resamples']} resamples of seeds and of test "
                if s["seeds"] != 1
                else "Accuracies are of one seed (`experiment.seeds`; a sweep row: of its "
                "seeds column's), with a 95% bootstrap interval `[lo, hi]` over the test "
                "presses only: one seed says nothing of the spread between seeds "
                f"({st['resamples']} resamples of test "
            )
            + _resampled_unit(st)
            + f", RNG seed {st['rng_seed']}); *adequate test* is the zero-shot classifier on "
            "adequate-contact test frames (in distribution). Input `all`: every patch, as the "
            'paper ("uncorrupted images"); `contact`: the detected contact region only (ViT '
            f"models see the patches at least {st['coverage']:.0%} covered by the detected "
            "mask, the CNNs the frame with untouched pixels set to the no-contact "
            "background)"
            + (
                f"; the detector finds {100 * share:.1f}% of the field touched on partial test"
                if share is not None
                else ""
            )
            + f". Headline mode (`eval.input`): `{headline}`.",
            "",
        ]
    names = {
        "mae": "w/o classification head (MAE)",
        "vit": "w/o reconstruction (ViT)",
        "tacmae": "TacMAE",
        ORACLE: ORACLE_NAME,
    }
    out += ["## Table I: ablations (partial-contact test accuracy, %)", ""]
    out += _table(rows, ["mae", "vit", "tacmae", ORACLE], names, paper["table1"], modes)
    out += ["", "## Table II: against the CNN baselines (%)", ""]
    bnames = {"yuan": "Yuan et al.", "cao": "Cao et al.", "tacmae": "TacMAE", ORACLE: ORACLE_NAME}
    out += _table(rows, ["yuan", "cao", "tacmae", ORACLE], bnames, paper["table2"], modes)
    if ORACLE in rows:
        out += [
            "",
            "The ceiling row is the same ViT trained on partial-contact train: its zero-shot "
            "column is its own head on partial-contact test (in distribution for it), its "
            "adequate-test column the reverse transfer." + _ceiling_note(rows, headline),
        ]
    sweep = sorted(
        (r for r in rows.values() if r["kind"] == "sweep"), key=lambda r: r["mask_ratio"]
    )
    if sweep:
        out += [
            "",
            "## Mask-ratio sweep (TacMAE, %)",
            "",
            "| mask ratio | input | zero-shot | linear probe | adequate test | seeds |",
            "|---|---|---|---|---|---|",
        ]
        for r in sweep:
            for mode in modes:
                cells = _row_cells(r, mode)
                if cells is not None:
                    out.append(
                        f"| {r['mask_ratio']:.0%} | {mode} | "
                        + " | ".join(cells)
                        + f" | {r['n_seeds']} |"
                    )
        out.append("")
        out.append("Paper: 55.6 / 71.7 at 90%, 71.4 / 85.8 at 70% (the best).")
    out += [
        "",
        "## The paper's orderings on these numbers",
        "",
        "Each claim is the paired difference (same test frames, same seeds) of the first "
        "model's accuracy minus the second's, in points, with its 95% bootstrap interval: "
        "it *holds* when the interval lies above 0, is *reversed* when it lies below 0, and "
        "is *unresolved* otherwise, or when it rests on fewer than 8 test presses.",
        "",
    ]
    by_mode = res.get("checks_by_mode") or {headline: res["checks"]}
    if not any(by_mode.values()):
        out += [
            "None here: each compares two jobs, and this folder has not finished both jobs of "
            "any of them.",
            "",
        ]
    for mode in [headline] + [m for m in by_mode if m != headline]:
        checks = by_mode.get(mode) or []
        if not checks:
            continue
        tag = " (headline)" if mode == headline else ""
        out += [f"Input `{mode}`{tag}:", ""]
        out += [f"- {c['claim']}: {_verdict_text(c)}" for c in checks]
        out.append("")
    if any(c.get("verdict", "unresolved") != "holds" for c in res["checks"]):
        n_test = res["counts"].get("partial/test", 0)
        out += [
            "Where an ordering is unresolved or reversed, the numbers are reported as "
            "measured. Things to read beside it: the adequate-test column (a model that is "
            "weak in distribution did not learn; one that is strong there but weak on partial "
            "contact did not transfer); the ceiling row; the training budget "
            f"({s['steps']} steps of batch {s['batch_size']}); and the partial-contact test "
            f"split of {n_test} frames (one frame is {100 / max(n_test, 1):.1f} points).",
            "",
        ]
    out += ["## Figures", ""]
    for name, path in res.get("figures", {}).items():
        out.append(f"![{name}]({path})")
    out += [
        "",
        "## Time per job",
        "",
        "Training is the step loops (the first, compiling step excluded and the loop time "
        "scaled to all steps); the rest of a job is compilation, evaluation in both input "
        "modes and writing its runs.",
        "",
        "| job | wall (s) | training (s) | training share | train images/s |",
        "|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        if r.get("train_seconds") is None or name not in res["job_seconds"]:
            continue
        sec = res["job_seconds"][name]
        share = r["train_seconds"] / sec if sec else float("nan")
        out.append(
            f"| {name} | {sec:.0f} | {r['train_seconds']:.1f} | {share:.0%} | "
            f"{r['images_per_s']:.0f} |"
        )
    out += _curves_section(rows, res["num_classes"], s["batch_size"], headline)
    recs = {k: r for k, r in rows.items() if r.get("reconstruction")}
    if recs:
        out += [
            "",
            "## Reconstruction loss by contact",
            "",
            "norm_pix loss on the hidden patches of adequate-contact test frames at each model's "
            "mask ratio (mean over seeds), on the patches the sensor touched (at least "
            f"{inputs.COVERAGE:.0%} covered by the detected contact) and on the untouched ones, "
            "whose target is what is left of the markers, the gel's faint bend and its noise, "
            "at unit variance (`bench/rec_floor.py`: noise alone costs about 0.27 there and 0.015 "
            "on touched patches); - where no hidden patch of that kind was there to score "
            "(a mask ratio of 0 hides none).",
            "",
            "| job | mask | all hidden | touched | untouched | untouched share (hidden, test) "
            "| untouched share (adequate-train patches) |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, r in recs.items():
            c = r["reconstruction"]
            ratio = "" if r.get("mask_ratio") is None else f"{r['mask_ratio']:.2f}"
            out.append(
                f"| {name} | {ratio} | {_rec_cell(c['rec'])} | {_rec_cell(c['rec_touched'])} | "
                f"{_rec_cell(c['rec_untouched'])} | {c['untouched_share']:.0%} | "
                f"{c['train_untouched_share']:.0%} |"
            )
    tuned = {k: r for k, r in rows.items() if r.get("tuning")}
    if tuned:
        # one grid per experiment, but a job whose grid left it at chance tried more below
        scales = sorted({v for r in tuned.values() for v in r["tuning"]["scales"]})
        out += [
            "",
            "## Learning rates",
            "",
            "Chosen per job on its validation split (`experiments.tuning`): the first seed "
            "trained once per multiplier of the configured rate, scored by the model's own "
            "classifier on every patch; a job that stayed at chance at every multiplier tried "
            "more below them (`experiment.tune_extend`).",
            "",
            "| job | split | " + " | ".join(f"x{v:g}" for v in scales) + " | chosen | lr |",
            "|---|---|" + "---|" * len(scales) + "---|---|",
        ]
        for name, r in tuned.items():
            t = r["tuning"]
            got = dict(zip(t["scales"], t["val"], strict=True))
            vals = " | ".join(f"{100 * got[v]:.1f}" if v in got else "-" for v in scales)
            split = f"{t['reused_from']}'s" if t.get("reused_from") else t["split"]
            out.append(f"| {name} | {split} | {vals} | x{t['chosen']:g} | {t['lr']:.2e} |")
    if res.get("train_share") is not None:
        out += [
            "",
            f"Training took {res['train_share']:.0%} of the experiment's "
            f"{res['seconds'] / 60:.1f} min wall time (the rest: making or loading the data, "
            "compiling, evaluating, the figures and, where the config runs it, the transfer "
            "study).",
        ]
    return "\n".join(out) + "\n"
