"""The paper's evaluation protocol on frozen models.

- Zero-shot transfer: a model trained on adequate contact, tested directly on partial-contact
  test frames with all patches visible. Models with a head (TacMAE, ViT, the CNNs) use it;
  plain MAE has none, so a linear classifier is fitted on its frozen adequate-contact
  features (train split, selected on adequate val) and tested on partial contact.
- Linear probe (`probe`; the paper's "fine-tuning" column): frozen features of the encoder
  restored from its export, a linear classifier trained on partial-contact train, selected on
  partial-contact val, reported on partial-contact test.
- In distribution: the zero-shot classifier (head, or MAE's adequate linear classifier) on
  adequate-contact test, so that "did not learn" and "did not transfer" can be told apart.

Each runs in both input modes (`evaluation.inputs`: every patch, or the detected contact
region only), on every split it reads; `eval.input` names the headline mode. Per-frame 0/1
correctness is kept for the bootstrap intervals (`evaluation.stats`).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tacmae_jax import fs
from tacmae_jax.config import ContactConfig, EvalConfig
from tacmae_jax.errors import TacMAEError
from tacmae_jax.evaluation import inputs, stats
from tacmae_jax.evaluation.features import extract_batched, extract_visible
from tacmae_jax.evaluation.linear import accuracy, confusion_matrix, fit_linear_probe
from tacmae_jax.models.tacmae import TacMAE, embed

Split = tuple[np.ndarray, np.ndarray]  # (images [n, H, W, C] float32, labels [n] int32)
SPLITS = ("adequate/train", "adequate/val", "partial/train", "partial/val", "partial/test")
IN_DISTRIBUTION = "adequate/test"  # optional: the in-distribution number needs it
# The test split each metric scores: zero-shot and the probe on partial contact, the model's
# own classifier on adequate contact (in distribution).
METRIC_SPLITS = {"zero_shot": "partial/test", "probe": "partial/test", "adequate": IN_DISTRIBUTION}


def split_presses(ds, name: str) -> np.ndarray:
    """The press id of each frame of the view `name` ("role/split"), in the order the
    protocol scores them (`ds.select(role, split)`): the clusters its intervals draw whole
    (`evaluation.stats`)."""
    role, split = name.split("/")
    return np.asarray(ds.select(role=role, split=split).event_ids)


def press_ids(ds) -> dict[str, np.ndarray]:
    """Each metric's test frames' press ids (`split_presses` of its `METRIC_SPLITS` view)."""
    views = {name: split_presses(ds, name) for name in set(METRIC_SPLITS.values())}
    return {metric: views[name] for metric, name in METRIC_SPLITS.items()}


def matching_presses(presses: dict | None, metric: str, n: int) -> np.ndarray | None:
    """`presses[metric]` (`press_ids`) where it holds one id for each of `n` scored frames,
    else None (results scored on other frames than this data set's: each frame is drawn on
    its own)."""
    ids = (presses or {}).get(metric)
    return ids if ids is not None and len(ids) == n else None


@dataclasses.dataclass
class EvalData:
    """The image arrays the protocol needs, normalised as the model was trained, with each
    frame's detected contact mask and no-contact background (for the `contact` mode)."""

    splits: dict[str, Split]
    num_classes: int
    class_names: list[str]
    image_shape: tuple[int, int, int]
    masks: dict[str, np.ndarray] | None = None  # bool [n, H, W] per split
    backgrounds: dict[str, np.ndarray] | None = None  # float32 [n, H, W, C] per split

    def __getitem__(self, name: str) -> Split:
        return self.splits[name]

    @property
    def modes(self) -> tuple[str, ...]:
        return inputs.MODES if self.masks is not None else ("all",)

    def model_inputs(self, mode: str, name: str, patch_size: int | None):
        """(images, keep or None) of split `name` in input `mode` (`inputs.model_inputs`)."""
        x = self.splits[name][0]
        if mode == "all":
            return x, None
        if self.masks is None:
            raise TacMAEError("this evaluation data has no contact masks (input mode 'contact')")
        return inputs.model_inputs(mode, x, self.masks[name], self.backgrounds[name], patch_size)


def load_eval_data(
    ds,
    normalize: str,
    source: str | Path = "the data set",
    contact: ContactConfig | None = None,
    workers: int = 1,
    names: tuple[str, ...] | None = None,
) -> EvalData:
    """Arrays of the protocol splits of a loaded `data.Dataset`, with contact masks
    (`inputs.dataset_masks`: those stored with the data set, else, for an older data set,
    detected on the stored frames with the detector settings `contact` in `workers`
    processes, 0: one per CPU core) and no-contact backgrounds. `names` (e.g. `("adequate/test",
    "partial/test")`) loads only those role/split views; by default the protocol's,
    `IN_DISTRIBUTION` if any."""
    if ds.num_classes < 2:
        raise TacMAEError(f"{source} holds one class: there is nothing to classify")
    splits, masks, backs = {}, {}, {}
    optional = () if names is not None else (IN_DISTRIBUTION,)
    for name in (*SPLITS, IN_DISTRIBUTION) if names is None else names:
        role, split = name.split("/")
        sub = ds.select(role=role, split=split)
        if len(sub) == 0:
            if name in optional:
                continue
            raise TacMAEError(f"{source} has no {role}-contact frames in its {split} split")
        splits[name] = (sub.arrays(normalize), np.asarray(sub.labels, np.int32))
        backs[name] = inputs.background(sub.references(), normalize)
    # The masks stored with the data set (the detection that chose the frames), else each
    # press against its own noise floor, measured over all its stored frames (a press's frames
    # share a split; its partial frames have the untouched field its full ones lack).
    for split in sorted({name.split("/")[1] for name in splits}):
        sub = ds.select(split=split)
        found = inputs.dataset_masks(sub, contact, workers)
        roles = np.asarray(sub.column("role")).astype(str)
        for role in ("adequate", "partial"):
            if f"{role}/{split}" in splits:
                masks[f"{role}/{split}"] = found[roles == role]
    return EvalData(
        splits, ds.num_classes, list(ds.class_names), tuple(ds.image_shape), masks, backs
    )


def check_compatible(
    image_shape: tuple, num_classes: int | None, data: EvalData, where: str
) -> None:
    """A model trained for other images (or, with a head: `num_classes` not None, other
    classes) cannot be evaluated on this data."""
    if tuple(image_shape) != tuple(data.image_shape):
        raise TacMAEError(
            f"{where} was trained on images of shape {tuple(image_shape)} but the data set holds "
            f"{tuple(data.image_shape)} (H, W, C); prepare the data at the model's size"
        )
    if num_classes is not None and num_classes != data.num_classes:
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


HEADLINE = (
    "zero_shot",
    "zero_shot_by",
    "probe",
    "probe_val",
    "probe_best_epoch",
    "adequate",
    "zero_shot_confusion",
)

# The linear probe's numbers were called "finetune*" until it was named for what it is (it
# trains a linear layer on frozen features; whole-model fine-tuning is `train.finetune`).
RENAMED = {
    "finetune": "probe",
    "finetune_val": "probe_val",
    "finetune_best_epoch": "probe_best_epoch",
    "finetune_correct": "probe_correct",
}


def upgrade(obj: Any) -> Any:
    """A stored result (result.json, results.json, probe.json) with today's key names: old
    "finetune*" keys, and a check's "metric": "finetune", read as "probe*"."""
    if isinstance(obj, list):
        return [upgrade(v) for v in obj]
    if not isinstance(obj, dict):
        return obj
    out = {RENAMED.get(k, k): upgrade(v) for k, v in obj.items()}
    if out.get("metric") in RENAMED:
        out["metric"] = RENAMED[out["metric"]]
    return out


def evaluate(
    embed_fn: Callable[..., tuple[np.ndarray, np.ndarray | None]],
    data: EvalData,
    ecfg: EvalConfig,
    seed: int = 0,
    patch_size: int | None = None,
) -> dict:
    """Zero-shot, linear-probe and in-distribution accuracy in every input mode.

    `embed_fn(images) -> (features, logits)` gives a model's pooled features and its own
    classifier's logits in one pass (logits None for a model without one, plain MAE); a patch
    model (`patch_size` given) is called in `contact` mode as `embed_fn(images, ids_keep,
    valid)` on the visible tokens only (`features.extract_visible`; `models.tacmae.embed`).
    Every split is run through the model once per mode. Returns `{"modes": {mode: ...},
    "input": mode}` and the headline mode's numbers at the top level (the keys of
    `HEADLINE`)."""
    if ecfg.input not in data.modes:
        raise TacMAEError(f"eval.input '{ecfg.input}' needs contact masks this data lacks")
    modes = {m: _evaluate_mode(m, embed_fn, data, ecfg, seed, patch_size) for m in data.modes}
    head = modes[ecfg.input]
    return {**{k: head[k] for k in HEADLINE}, "input": ecfg.input, "modes": modes}


def _evaluate_mode(mode, embed_fn, data, ecfg, seed, patch_size) -> dict:
    def run(name):
        x, keep = data.model_inputs(mode, name, patch_size)
        if keep is None:
            return extract_batched(embed_fn, x, ecfg.batch_size)
        return extract_visible(embed_fn, x, keep, ecfg.batch_size)

    ind = IN_DISTRIBUTION in data.splits
    need = ["partial/train", "partial/val", "partial/test"] + ([IN_DISTRIBUTION] if ind else [])
    out = {k: run(k) for k in need}
    has_head = out["partial/test"][1] is not None
    if not has_head:
        out.update({k: run(k) for k in ("adequate/train", "adequate/val")})
    feats = {k: f for k, (f, _) in out.items()}
    test_y = data["partial/test"][1]
    ind_pred = None
    if has_head:
        zs_pred = np.argmax(out["partial/test"][1], axis=-1)
        if ind:
            ind_pred = np.argmax(out[IN_DISTRIBUTION][1], axis=-1)
        zs_how = "head"
    else:
        lin = probe(feats, data, "adequate/train", "adequate/val", ecfg, seed)
        zs_pred, zs_how = lin.predict(feats["partial/test"]), "linear on adequate features"
        if ind:
            ind_pred = lin.predict(feats[IN_DISTRIBUTION])
    lp = probe(feats, data, "partial/train", "partial/val", ecfg, seed)
    lp_pred = lp.predict(feats["partial/test"])
    out = {
        "zero_shot": accuracy(zs_pred, test_y),
        "zero_shot_by": zs_how,
        "probe": accuracy(lp_pred, test_y),
        "probe_val": lp.val_accuracy,
        "probe_best_epoch": lp.best_epoch,
        "adequate": float("nan"),
        "zero_shot_confusion": confusion_matrix(zs_pred, test_y, data.num_classes).tolist(),
        # per-frame 0/1 (partial/test, adequate/test order) for the bootstrap intervals
        "zero_shot_correct": (zs_pred == test_y).astype(int).tolist(),
        "probe_correct": (lp_pred == test_y).astype(int).tolist(),
        "adequate_correct": [],
    }
    if ind_pred is not None:
        ind_y = data[IN_DISTRIBUTION][1]
        out["adequate"] = accuracy(ind_pred, ind_y)
        out["adequate_correct"] = (ind_pred == ind_y).astype(int).tolist()
    if mode == "contact":
        out["contact_share"] = float(data.masks["partial/test"].mean())
        if patch_size is not None:
            keep = data.model_inputs(mode, "partial/test", patch_size)[1]
            out["visible_share"] = float(keep.mean())
    return out


def evaluate_tacmae(
    model: TacMAE,
    params: dict,
    data: EvalData,
    ecfg: EvalConfig,
    where: str = "the model",
    seed: int = 0,
) -> dict:
    """The protocol for a TacMAE / MAE / ViT model (`params` holds encoder and maybe head)."""
    classes = model.num_classes if "head" in params else None  # a probe learns any classes
    check_compatible(model.image_shape, classes, data, where)
    return evaluate(functools.partial(embed, model, params), data, ecfg, seed, model.cfg.patch_size)


def evaluate_export(
    run_dir: str | Path, data: EvalData, ecfg: EvalConfig, head: bool = True
) -> dict:
    """Restore a run's exported encoder (and head, unless `head` is False: its zero-shot is
    then MAE's, a linear classifier on adequate features) and run the protocol on it."""
    model, params = load_for_eval(run_dir)
    if not head:
        params = {k: v for k, v in params.items() if k != "head"}
    return evaluate_loaded(model, params, data, ecfg, where=str(run_dir))


def load_for_eval(run_dir: str | Path) -> tuple[TacMAE, dict]:
    """A run's exported model and the parts the protocol uses (encoder, head, decoder)."""
    from tacmae_jax.train.checkpoint import load_export

    model, _, meta = load_export(run_dir, parts=())
    parts = tuple(p for p in ("encoder", "head", "decoder") if p in meta["parts"])
    model, params, _ = load_export(run_dir, parts=parts)
    return model, params


def evaluate_loaded(
    model: TacMAE, params: dict, data: EvalData, ecfg: EvalConfig, where: str = "the model"
) -> dict:
    """`evaluate_export` of a model already restored (`load_for_eval`): the protocol, and
    the reconstruction loss by contact where the model has a decoder."""
    out = evaluate_tacmae(model, params, data, ecfg, where=where)
    if "decoder" in params and data.masks is not None and IN_DISTRIBUTION in data.splits:
        out["reconstruction"] = reconstruction_by_contact(model, params, data, ecfg)
    return out


def reconstruction_by_contact(model: TacMAE, params: dict, data: EvalData, ecfg) -> dict:
    """The norm_pix reconstruction loss at the model's mask ratio on adequate-contact test,
    on touched and untouched patches (`evaluation.reconstruction.loss_by_contact`), and the
    untouched share of the adequate-train patches the pretraining sees."""
    from tacmae_jax.evaluation.reconstruction import loss_by_contact

    p = model.cfg.patch_size
    touched = inputs.patch_coverage(data.masks[IN_DISTRIBUTION], p) >= inputs.COVERAGE
    out = loss_by_contact(
        model, params, data[IN_DISTRIBUTION][0], touched, model.cfg.mask_ratio, ecfg.batch_size
    )
    train = inputs.patch_coverage(data.masks["adequate/train"], p) >= inputs.COVERAGE
    out["train_untouched_share"] = float(1.0 - train.mean())
    return out


def probe_intervals(modes: dict, presses: dict) -> dict:
    """Each input mode's metrics' intervals (%, 95%, the test presses drawn whole; one run:
    no seed spread), each with the number of presses it drew (`presses`): from one, a
    bootstrap redraws that press alone and its [lo, hi] is the score itself."""
    return {
        mode: {
            m: {
                **stats.accuracy_interval(r[f"{m}_correct"], presses[m]),
                "presses": len(np.unique(presses[m])),
            }
            for m in METRIC_SPLITS
            if r.get(f"{m}_correct")
        }
        for mode, r in modes.items()
    }


def probe_run(
    run_dir: str | Path, data_dir: str | None = None, ecfg: EvalConfig | None = None
) -> dict:
    """`tacmae probe`: zero-shot and linear probe of a finished run, written to probe.json."""

    from tacmae_jax import data as data_lib
    from tacmae_jax.train.checkpoint import load_export, read_config

    run_dir = Path(run_dir)
    _, _, meta = load_export(run_dir, parts=())
    path = data_dir or meta.get("data_dir")
    if not path:
        raise TacMAEError(f"{run_dir} does not say which data set it was trained on; pass --data")
    ecfg = ecfg or read_config(run_dir).eval
    ds = data_lib.load_dataset(path)
    contact = read_config(run_dir).data.contact
    # a head scores the classes it was trained on, by index: on a data set of other classes
    # (or the same in another order) its zero-shot would score one class as another
    trained_on = meta.get("class_names")
    head = "head" in meta.get("parts", ())
    if head and trained_on is not None and list(trained_on) != list(ds.class_names):
        head = False
        print(
            f"tacmae: note: {run_dir}'s head classifies {list(trained_on)}, {path} holds "
            f"{list(ds.class_names)}: zero-shot is by a linear classifier on adequate-contact "
            "features (as MAE's), not by the head",
            file=sys.stderr,
        )
    evdata = load_eval_data(
        ds, meta.get("normalize", "raw"), source=path, contact=contact, workers=0
    )
    result = evaluate_export(run_dir, evdata, ecfg, head=head)
    result["data_dir"] = str(path)
    presses = press_ids(ds)
    result["intervals"] = probe_intervals(result["modes"], presses)
    fs.write_json(run_dir / "probe.json", result)
    return result
