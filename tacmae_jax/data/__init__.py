"""Tactile data sets: the on-disk format and loader, contact area, selection, splits, the atomic
writer, and readers for real recordings. The simulator that writes data sets is `tacmae_jax.sim`.

from tacmae_jax import data, sim
path = sim.ensure_dataset(cfg, workdir)           # a given folder, or the simulated default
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
    describe,
    fingerprint,
    load_dataset,
    normalize_images,
)
from tacmae_jax.data.ingest import prepare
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
    "fingerprint",
    "load_dataset",
    "mask_iou",
    "normalize_images",
    "prepare",
    "select_frames",
    "write_preview",
]
