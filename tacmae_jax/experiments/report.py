"""Figures and the markdown report of an experiment (our numbers beside the paper's)."""

from __future__ import annotations

import platform
from pathlib import Path

import jax
import numpy as np

from tacmae_jax.config import Config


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
        (r["mask_ratio"], _ms(r, "zero_shot"), _ms(r, "finetune"))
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
        label="fine-tuning (linear probe)",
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
    fig.savefig(out)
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
    fig.savefig(out)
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
    fig.savefig(out)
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
    then for each ratio the masked input and the reconstruction (visible patches pasted)."""
    from tacmae_jax.evaluation.reconstruction import reconstruct_images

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
        masked, pasted, _ = reconstruct_images(model, params, imgs, jax.random.key(c), ratio)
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
    fig.savefig(out)
    return out


def make_figures(cfg: Config, workdir: Path, done: dict, ds, evdata) -> dict[str, str]:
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


def summarize(cfg: Config, done: dict, ds, data_path, timing: dict, seconds: float) -> dict:
    from tacmae_jax.experiments.experiment import paper_numbers

    rows = {}
    for name, r in done.items():
        zs, ft = _ms(r, "zero_shot"), _ms(r, "finetune")
        rows[name] = {
            "kind": r["kind"],
            "label": r["label"],
            "mask_ratio": r["mask_ratio"],
            "zero_shot": zs,
            "finetune": ft,
            "n_seeds": len(r["seeds"]),
            "train_seconds": r.get("train_seconds"),
            "images_per_s": r.get("images_per_s"),
        }
    counts = {
        f"{role}/{split}": len(ds.select(role=role, split=split))
        for role in ("adequate", "partial")
        for split in ("train", "val", "test")
    }
    return {
        "config": cfg.name,
        "data": str(data_path),
        "num_classes": ds.num_classes,
        "counts": counts,
        "rows": rows,
        "checks": orderings(rows),
        "paper": paper_numbers(),
        "seconds": seconds,
        "job_seconds": timing,
        "machine": f"{platform.machine()}, {_cores()} cores, jax {jax.__version__}",
        "settings": _settings(cfg),
    }


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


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


def orderings(rows: dict) -> list[dict]:
    """The paper's claims, checked on our numbers (mean over seeds)."""

    def zs(n):
        return rows[n]["zero_shot"][0] if n in rows else None

    def ft(n):
        return rows[n]["finetune"][0] if n in rows else None

    checks = []

    def add(text, a, b):
        if a is not None and b is not None:
            checks.append({"claim": text, "holds": bool(a > b), "values": [a, b]})

    add("TacMAE above the supervised ViT in zero-shot transfer", zs("tacmae"), zs("vit"))
    add("TacMAE above plain MAE in zero-shot transfer", zs("tacmae"), zs("mae"))
    add("ViT above plain MAE in zero-shot transfer", zs("vit"), zs("mae"))
    add("TacMAE above the supervised ViT after fine-tuning", ft("tacmae"), ft("vit"))
    add("TacMAE above plain MAE after fine-tuning", ft("tacmae"), ft("mae"))
    for b in ("yuan", "cao"):
        add(f"TacMAE above {b} in zero-shot transfer", zs("tacmae"), zs(b))
        add(f"TacMAE above {b} after fine-tuning", ft("tacmae"), ft(b))
    sweep = [r for r in rows.values() if r["kind"] == "sweep"]
    if len(sweep) >= 3:
        hi = max(r["finetune"][0] for r in sweep)
        lo = min(r["finetune"][0] for r in sweep)
        checks.append(
            {
                "claim": "the ratio curve is not flat (best - worst fine-tune > 2 points)",
                "holds": bool(hi - lo > 2.0),
                "values": [hi, lo],
            }
        )
    return checks


def _fmt(ms) -> str:
    return f"{ms[0]:.1f} ± {ms[1]:.1f}"


def markdown(res: dict) -> str:
    rows, paper = res["rows"], res["paper"]
    s = res["settings"]
    out = [f"# TacMAE experiment report ({res['config']})", ""]
    out += [
        f"Data: `{res['data']}`, {res['num_classes']} classes; frames per split: "
        + ", ".join(f"{k} {v}" for k, v in res["counts"].items())
        + ".",
        f"Model: {s['image_size'][0]}x{s['image_size'][1]} images, patch {s['patch_size']}, "
        f"encoder {s['encoder']}, decoder {s['decoder']}; {s['steps']} steps of batch "
        f"{s['batch_size']}; {s['seeds']} seeds (mean ± std); input `{s['normalize']}`.",
        f"Machine: {res['machine']}. Total time: {res['seconds'] / 60:.1f} min "
        f"(wall, over {res.get('invocations', 1)} invocation(s) of `tacmae experiment`).",
        "",
    ]
    out += [
        "## Table I: ablations (partial-contact test accuracy, %)",
        "",
        "| network | zero-shot (ours) | fine-tune (ours) | zero-shot (paper) | fine-tune (paper) |",
        "|---|---|---|---|---|",
    ]
    names = {
        "mae": "w/o classification head (MAE)",
        "vit": "w/o reconstruction (ViT)",
        "tacmae": "TacMAE",
    }
    for k in ("mae", "vit", "tacmae"):
        if k in rows:
            p = paper["table1"][k]
            out.append(
                f"| {names[k]} | {_fmt(rows[k]['zero_shot'])} | "
                f"{_fmt(rows[k]['finetune'])} | {p[0]} ± {p[1]} | {p[2]} ± {p[3]} |"
            )
    out += [
        "",
        "## Table II: against the CNN baselines (%)",
        "",
        "| method | zero-shot (ours) | fine-tune (ours) | zero-shot (paper) | fine-tune (paper) |",
        "|---|---|---|---|---|",
    ]
    bnames = {"yuan": "Yuan et al.", "cao": "Cao et al.", "tacmae": "TacMAE"}
    for k in ("yuan", "cao", "tacmae"):
        if k in rows:
            p = paper["table2"][k]
            out.append(
                f"| {bnames[k]} | {_fmt(rows[k]['zero_shot'])} | "
                f"{_fmt(rows[k]['finetune'])} | {p[0]} ± {p[1]} | {p[2]} ± {p[3]} |"
            )
    sweep = sorted(
        (r for r in rows.values() if r["kind"] == "sweep"), key=lambda r: r["mask_ratio"]
    )
    if sweep:
        out += [
            "",
            "## Mask-ratio sweep (TacMAE, %)",
            "",
            "| mask ratio | zero-shot | fine-tune | seeds |",
            "|---|---|---|---|",
        ]
        for r in sweep:
            out.append(
                f"| {r['mask_ratio']:.0%} | {_fmt(r['zero_shot'])} | "
                f"{_fmt(r['finetune'])} | {r['n_seeds']} |"
            )
        out.append("")
        out.append("Paper: 55.6 / 71.7 at 90%, 71.4 / 85.8 at 70% (the best).")
    out += ["", "## The paper's orderings on these numbers", ""]
    for c in res["checks"]:
        mark = "holds" if c["holds"] else "**does not hold**"
        vals = ", ".join(f"{v:.1f}" for v in c["values"])
        out.append(f"- {c['claim']}: {mark} ({vals})")
    if any(not c["holds"] for c in res["checks"]):
        n_test = res["counts"].get("partial/test", 0)
        out += [
            "",
            "Where an ordering does not hold, the numbers are reported as measured. Likely "
            "reasons, on a small CPU budget and simulated data: (1) training is short "
            f"({s['steps']} steps of batch {s['batch_size']}), far below the hundreds of epochs "
            "MAE pretraining normally gets, so reconstruction has not yet shaped the encoder; "
            "(2) in simulated partial-contact frames most of the signal is the fold or wrinkle "
            "geometry and the marker shifts, which all classes share, while the weave texture "
            "covers 10-40% of the field; (3) the partial-contact test split holds "
            f"{n_test} frames, so one frame moves an accuracy by {100 / max(n_test, 1):.1f} "
            "points and differences of a few points are noise.",
        ]
    out += ["", "## Figures", ""]
    for name, path in res.get("figures", {}).items():
        out.append(f"![{name}]({path})")
    out += ["", "## Time per job (s)", "", "| job | seconds | train images/s |", "|---|---|---|"]
    for name, r in rows.items():
        if r.get("train_seconds") is not None:
            sec = res["job_seconds"].get(name, r["train_seconds"])
            out.append(f"| {name} | {sec:.0f} | {r['images_per_s']:.0f} |")
    return "\n".join(out) + "\n"
