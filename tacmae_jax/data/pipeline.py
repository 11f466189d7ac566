"""From a config to a data set on disk: `synthesize` (taxim) and `ensure_dataset`."""

from __future__ import annotations

import json
from pathlib import Path

from tqdm import tqdm

from tacmae_jax.config import Config
from tacmae_jax.data import synth, textures
from tacmae_jax.data.contact import contact_fraction
from tacmae_jax.data.dataset import load_dataset, read_info
from tacmae_jax.data.writer import DatasetWriter, data_settings, field_window
from tacmae_jax.errors import TacMAEError


def _write_event(w: DatasetWriter, ev: synth.SimEvent, cfg: Config, window) -> int:
    """Crop one rendered press to the field, measure contact, select and store its frames."""
    frames = ev.frames[(slice(None), *window)]
    masks = ev.true_masks[(slice(None), *window)]
    ref = ev.reference[window]
    fractions = [contact_fraction(f, ref, cfg.data.contact) for f in frames]
    return w.add_event(
        ev.spec.name,
        ev.spec.label,
        ev.spec.placement,
        ref,
        frames,
        fractions,
        true_fractions=masks.mean(axis=(1, 2)).tolist(),
        true_masks=masks,
        group="full" if ev.spec.reach == "full" else "partial",
    )


def synthesize(
    cfg: Config,
    out_dir: str | Path,
    *,
    progress: bool = True,
    workers: int = 1,
    overwrite: bool = False,
) -> Path:
    """Simulate `cfg.data.synth` with taxim and write the data set atomically to `out_dir`.

    If `out_dir` already holds a complete data set made with the same settings it is kept
    as is (unless `overwrite`); any other existing content needs `overwrite`. `workers` is
    accepted for the interface; rendering is batched in one process (events are seeded one
    by one, so results never depend on batching).
    """
    del workers
    out = Path(out_dir)
    if not overwrite and _matches(out, cfg, "synth"):
        return out
    s = cfg.data.synth
    specs = synth.event_specs(s)
    names = [c.name for c in textures.fabric_classes(s.num_classes)]
    renderer = synth.Renderer(s)
    window = field_window(renderer.hw, cfg.data.image_size, cfg.data.fit)
    extra = {"calibration": s.calibration, "px_mm": renderer.px_mm}
    with DatasetWriter(
        out, cfg, source="synth", class_names=names, overwrite=overwrite, extra=extra
    ) as w:
        bar = tqdm(total=len(specs), desc="synth", unit="event", disable=not progress)
        for ev in synth.simulate(cfg, specs, renderer):
            _write_event(w, ev, cfg, window)
            bar.update(1)
        bar.close()
        return w.commit()


def _matches(out: Path, cfg: Config, source: str) -> bool:
    """Is `out` a complete data set made with the settings `cfg` would use?"""
    try:
        info = read_info(out)
    except TacMAEError:
        return False
    want = json.loads(json.dumps(data_settings(cfg, source)))
    return info.get("settings") == want


def check_compatible(path: Path, cfg: Config) -> None:
    """The data set's image size and channels must be what the model is configured for."""
    info = read_info(path)
    size, ch = list(info["image_size"]), info["channels"]
    if size != list(cfg.data.image_size) or ch != cfg.data.channels:
        raise TacMAEError(
            f"{path}: images are {size[0]}x{size[1]}x{ch}, the config wants "
            f"{cfg.data.image_size[0]}x{cfg.data.image_size[1]}x{cfg.data.channels} "
            "(re-run tacmae synth/prepare with this config)"
        )


def ensure_dataset(
    cfg: Config, workdir: str | Path, data_dir: str | None = None, progress: bool = True
) -> Path:
    """The data set to train on: `data_dir` or `cfg.data.dir` if given (must be complete and
    match the configured image size), else `<workdir>/data`, synthesized once and reused
    while the synth settings are unchanged (re-synthesized when they change)."""
    given = data_dir or cfg.data.dir
    if given:
        path = Path(given)
        load_dataset(path)  # validates summary and manifest
        check_compatible(path, cfg)
        return path
    path = Path(workdir) / "data"
    if not _matches(path, cfg, "synth"):
        synthesize(cfg, path, progress=progress, overwrite=True)
    return path


def describe(path: str | Path) -> str:
    """One line: images per role and split, classes, events."""
    info = read_info(Path(path))
    c = info["counts"]
    parts = [
        f"{role} " + "/".join(str(c["by_role_split"][role][s]) for s in ("train", "val", "test"))
        for role in ("adequate", "partial")
    ]
    return (
        f"{path}: {c['images']} images from {c['events']} events, "
        f"{len(info['class_names'])} classes; train/val/test {', '.join(parts)}"
        + (f"; skipped {len(info['skipped'])} bad inputs" if info.get("skipped") else "")
    )
