"""Orbax checkpoints: the full train state every K steps, and the exported encoder.

Layout of a workdir:
    config.json            the run's full config (a resumed run must match it)
    checkpoints/<step>/    orbax CheckpointManager: {"state": TrainState, "meta": JSON}
    export/                written when training ends: model.json and the encoder, head and
                           decoder params as separate orbax items (restore only what you use)

Orbax writes each checkpoint to a temporary folder and renames it when complete, so a run
killed mid-save leaves no checkpoint that restores as valid. The data position and the PRNG
position are both pure functions of the step (see `data.TrainLoader`, `train.step`), so the
step in `meta` is all a resumed run needs.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from tacmae_jax.config import Config, ModelConfig, build_group, from_configdict
from tacmae_jax.errors import TacMAEError
from tacmae_jax.models.tacmae import Params, TacMAE
from tacmae_jax.train.state import TrainState

CONFIG_FILE = "config.json"
EXPORT_DIR = "export"
MODEL_FILE = "model.json"


def manager(workdir: str | Path, keep: int = 3) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=True,
        enable_async_checkpointing=False,
        cleanup_tmp_directories=True,
    )
    return ocp.CheckpointManager(
        Path(workdir).absolute() / "checkpoints", options=options, item_names=("state", "meta")
    )


def save(mngr: ocp.CheckpointManager, state: TrainState, meta: dict[str, Any]) -> None:
    step = int(meta["step"])
    mngr.save(
        step,
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        force=True,
    )
    mngr.wait_until_finished()


def restore(
    mngr: ocp.CheckpointManager, abstract: TrainState, step: int | None = None
) -> tuple[TrainState, dict[str, Any]]:
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise TacMAEError(f"no finished checkpoint in {mngr.directory}")
    out = mngr.restore(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
        ),
    )
    return out["state"], dict(out["meta"])


def write_config(workdir: Path, cfg: Config) -> None:
    """Record the run's config, or check that an existing workdir holds the same one."""
    path = workdir / CONFIG_FILE
    if path.exists():
        old = json.loads(path.read_text())
        new = cfg.to_dict()
        if old != new:
            diff = _first_difference(old, new)
            raise TacMAEError(
                f"{path} holds a different config ({diff}); use a new --workdir or the same config"
            )
        return
    workdir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(cfg.to_json())
    tmp.replace(path)


def _first_difference(old: dict, new: dict, prefix: str = "") -> str:
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            d = _first_difference(a, b, f"{prefix}{key}.")
            if d:
                return d
        elif a != b:
            return f"{prefix}{key} was {a!r}, now {b!r}"
    return ""


def read_config(workdir: str | Path) -> Config:
    path = Path(workdir) / CONFIG_FILE
    if not path.is_file():
        raise TacMAEError(f"{workdir} is not a run folder: it has no {CONFIG_FILE}")
    return from_configdict(json.loads(path.read_text()))


# -- the exported model (encoder for probes, head for zero-shot) ---------------------------


def export_model(
    workdir: str | Path, model: TacMAE, params: Params, extra: dict | None = None
) -> Path:
    """Write `export/`: encoder, head and decoder (those the variant has) + `model.json`.

    Written into a temporary folder and renamed, so a half-written export never loads."""
    out = Path(workdir).absolute() / EXPORT_DIR
    main = jax.process_index() == 0
    if main:  # model.json marks a complete export: remove it first, write it last
        (out / MODEL_FILE).unlink(missing_ok=True)
        out.mkdir(parents=True, exist_ok=True)
    barrier("tacmae_export_start")
    ckptr = ocp.StandardCheckpointer()
    parts = {k: params[k] for k in ("encoder", "head", "decoder") if k in params}
    for name, tree in parts.items():
        ckptr.save(out / name, tree, force=True)  # orbax: temporary folder, then rename
    ckptr.wait_until_finished()
    barrier("tacmae_export_saved")
    meta = {
        "model": _model_dict(model.cfg),
        "image_shape": list(model.image_shape),
        "num_classes": model.num_classes,
        "parts": sorted(parts),
        **(extra or {}),
    }
    if main:
        tmp = out / (MODEL_FILE + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
        tmp.replace(out / MODEL_FILE)
    barrier("tacmae_export_done")
    return out


def barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _model_dict(cfg: ModelConfig) -> dict:
    return Config(model=cfg).to_dict()["model"]


def load_export(
    path: str | Path, parts: tuple[str, ...] = ("encoder",)
) -> tuple[TacMAE, Params, dict]:
    """Restore an export (a run folder or its `export/`): (model, {part: params}, meta)."""
    path = Path(path).absolute()
    if (path / EXPORT_DIR / MODEL_FILE).is_file():
        path = path / EXPORT_DIR
    meta_file = path / MODEL_FILE
    if not meta_file.is_file():
        raise TacMAEError(
            f"{path} holds no exported model (no {MODEL_FILE}); has training finished?"
        )
    meta = json.loads(meta_file.read_text())
    cfg = build_group(ModelConfig, meta["model"], "model")
    model = TacMAE.from_config(cfg, tuple(meta["image_shape"]), meta["num_classes"])
    missing = [p for p in parts if p not in meta["parts"]]
    if missing:
        raise TacMAEError(
            f"{path} has no '{missing[0]}' (the {cfg.variant} variant has {meta['parts']})"
        )
    abstract = jax.eval_shape(model.init, jax.random.key(0))
    ckptr = ocp.StandardCheckpointer()
    params = {p: ckptr.restore(path / p, abstract[p]) for p in parts}
    return model, params, meta
