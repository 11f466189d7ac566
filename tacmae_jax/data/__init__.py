"""Tactile data: taxim-simulated fabric presses, contact area, selection, splits, loaders.

from tacmae_jax import data
path = data.ensure_dataset(cfg, workdir)          # synthesize once, or a given folder
ds = data.load_dataset(path)
train = ds.select(role="adequate", split="train")
loader = data.TrainLoader(train, 64, seed=0, normalize="raw", augment=True, prefetch=2)
"""

from tacmae_jax.data.contact import contact_contours, contact_fraction, contact_mask, mask_iou
from tacmae_jax.data.dataset import (
    COLUMNS,
    ROLES,
    SPLITS,
    Dataset,
    TrainLoader,
    load_dataset,
    normalize_images,
)
from tacmae_jax.data.ingest import prepare
from tacmae_jax.data.pipeline import describe, ensure_dataset, synthesize
from tacmae_jax.data.preview import write_preview
from tacmae_jax.data.select import assign_splits, select_frames

__all__ = [
    "COLUMNS",
    "ROLES",
    "SPLITS",
    "Dataset",
    "TrainLoader",
    "assign_splits",
    "contact_contours",
    "contact_fraction",
    "contact_mask",
    "describe",
    "ensure_dataset",
    "load_dataset",
    "mask_iou",
    "normalize_images",
    "prepare",
    "select_frames",
    "synthesize",
    "write_preview",
]
