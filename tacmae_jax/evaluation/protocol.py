"""The paper's evaluation protocol on frozen models.

- Zero-shot transfer: a model trained on adequate contact, tested directly on partial-contact
  test frames with all patches visible. Models with a head (TacMAE, ViT, the CNNs) use it;
  plain MAE has none, so a linear classifier is fitted on its frozen adequate-contact
  features (train split, selected on adequate val) and tested on partial contact.
- Fine-tuning (linear probe): frozen features of the encoder restored from its export, a
  linear classifier trained on partial-contact train, selected on partial-contact val,
  reported on partial-contact test.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from tacmae_jax.config import EvalConfig
from tacmae_jax.errors import TacMAEError
from tacmae_jax.evaluation.features import extract_batched
from tacmae_jax.evaluation.linear import accuracy, confusion_matrix, fit_linear_probe
from tacmae_jax.models.tacmae import TacMAE, encode_features, predict_logits

Split = tuple[np.ndarray, np.ndarray]  # (images [n, H, W, C] float32, labels [n] int32)
SPLITS = ("adequate/train", "adequate/val", "partial/train", "partial/val", "partial/test")


@dataclasses.dataclass
class EvalData:
    """The image arrays the protocol needs, normalised as the model was trained."""

    splits: dict[str, Split]
    num_classes: int
    class_names: list[str]
    image_shape: tuple[int, int, int]

    def __getitem__(self, name: str) -> Split:
        return self.splits[name]


def load_eval_data(ds, normalize: str, source: str | Path = "the data set") -> EvalData:
    """Arrays of the five protocol splits of a loaded `data.Dataset`."""
    splits = {}
    for name in SPLITS:
        role, split = name.split("/")
        sub = ds.select(role=role, split=split)
        if len(sub) == 0:
            raise TacMAEError(f"{source} has no {role}-contact frames in its {split} split")
        splits[name] = (sub.arrays(normalize), np.asarray(sub.labels, np.int32))
    return EvalData(splits, ds.num_classes, list(ds.class_names), tuple(ds.image_shape))


def check_compatible(image_shape: tuple, num_classes: int, data: EvalData, where: str) -> None:
    """A model trained for other images or classes cannot be evaluated on this data."""
    if tuple(image_shape) != tuple(data.image_shape):
        raise TacMAEError(
            f"{where} was trained on images of shape {tuple(image_shape)} but the data set holds "
            f"{tuple(data.image_shape)} (H, W, C); prepare the data at the model's size"
        )
    if num_classes != data.num_classes:
        raise TacMAEError(
            f"{where} has {num_classes} classes but the data set has {data.num_classes}"
        )


def probe(
    feats: dict[str, np.ndarray],
    data: EvalData,
    train: str,
    val: str,
    ecfg: EvalConfig,
    seed: int = 0,
):
    return fit_linear_probe(
        feats[train],
        data[train][1],
        feats[val],
        data[val][1],
        data.num_classes,
        epochs=ecfg.probe_epochs,
        lr=ecfg.probe_lr,
        weight_decay=ecfg.probe_weight_decay,
        seed=seed,
    )


def evaluate(
    feature_fn: Callable[[np.ndarray], jax.Array],
    logits_fn: Callable[[np.ndarray], jax.Array] | None,
    data: EvalData,
    ecfg: EvalConfig,
    seed: int = 0,
) -> dict:
    """Zero-shot and linear-probe accuracy on partial-contact test, plus predictions."""
    need = ["partial/train", "partial/val", "partial/test"]
    if logits_fn is None:
        need += ["adequate/train", "adequate/val"]
    feats = {k: extract_batched(feature_fn, data[k][0], ecfg.batch_size) for k in need}
    test_x, test_y = data["partial/test"]
    if logits_fn is not None:
        zs_pred = np.argmax(extract_batched(logits_fn, test_x, ecfg.batch_size), axis=-1)
        zs_how = "head"
    else:
        lin = probe(feats, data, "adequate/train", "adequate/val", ecfg, seed)
        zs_pred, zs_how = lin.predict(feats["partial/test"]), "linear on adequate features"
    ft = probe(feats, data, "partial/train", "partial/val", ecfg, seed)
    ft_pred = ft.predict(feats["partial/test"])
    return {
        "zero_shot": accuracy(zs_pred, test_y),
        "zero_shot_by": zs_how,
        "finetune": accuracy(ft_pred, test_y),
        "finetune_val": ft.val_accuracy,
        "finetune_best_epoch": ft.best_epoch,
        "zero_shot_confusion": confusion_matrix(zs_pred, test_y, data.num_classes).tolist(),
    }


def evaluate_tacmae(
    model: TacMAE,
    params: dict,
    data: EvalData,
    ecfg: EvalConfig,
    where: str = "the model",
    seed: int = 0,
) -> dict:
    """The protocol for a TacMAE / MAE / ViT model (`params` holds encoder and maybe head)."""
    check_compatible(model.image_shape, model.num_classes, data, where)
    feature_fn = functools.partial(encode_features, model, params["encoder"])
    logits_fn = functools.partial(predict_logits, model, params) if "head" in params else None
    return evaluate(feature_fn, logits_fn, data, ecfg, seed)


def evaluate_export(run_dir: str | Path, data: EvalData, ecfg: EvalConfig) -> dict:
    """Restore a run's exported encoder (and head) and run the protocol on it."""
    from tacmae_jax.train.checkpoint import load_export

    model, _, meta = load_export(run_dir, parts=())
    parts = tuple(p for p in ("encoder", "head") if p in meta["parts"])
    model, params, meta = load_export(run_dir, parts=parts)
    return evaluate_tacmae(model, params, data, ecfg, where=str(run_dir))


def probe_run(
    run_dir: str | Path, data_dir: str | None = None, ecfg: EvalConfig | None = None
) -> dict:
    """`tacmae probe`: zero-shot and linear probe of a finished run, written to probe.json."""
    import json

    from tacmae_jax import data as data_lib
    from tacmae_jax.train.checkpoint import load_export, read_config

    run_dir = Path(run_dir)
    _, _, meta = load_export(run_dir, parts=())
    path = data_dir or meta.get("data_dir")
    if not path:
        raise TacMAEError(f"{run_dir} does not say which data set it was trained on; pass --data")
    ecfg = ecfg or read_config(run_dir).eval
    ds = data_lib.load_dataset(path)
    evdata = load_eval_data(ds, meta.get("normalize", "raw"), source=path)
    result = evaluate_export(run_dir, evdata, ecfg)
    result["data_dir"] = str(path)
    (run_dir / "probe.json").write_text(json.dumps(result, indent=2))
    return result
