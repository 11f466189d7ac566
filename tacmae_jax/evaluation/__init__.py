"""Frozen-feature evaluation: batched feature extraction, the linear probe, zero-shot,
masked reconstructions in pixel space; the input modes (`inputs`: every patch, or the
detected contact region only) and bootstrap intervals with ordering verdicts (`stats`)."""

from tacmae_jax.evaluation.features import extract_batched, extract_visible
from tacmae_jax.evaluation.linear import LinearProbe, accuracy, confusion_matrix, fit_linear_probe
from tacmae_jax.evaluation.reconstruction import reconstruct_images

__all__ = [
    "LinearProbe",
    "accuracy",
    "confusion_matrix",
    "extract_batched",
    "extract_visible",
    "fit_linear_probe",
    "reconstruct_images",
]
