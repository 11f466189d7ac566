"""tacmae_jax: tactile representation learning with masked autoencoders, in JAX/Flax.

    import tacmae_jax as tm
    cfg = tm.load_config("tiny")
    model = tm.TacMAE.from_config(cfg.model, image_shape=(32, 32, 3), num_classes=4)
    params = model.init(jax.random.key(0))
    feats = tm.encode_features(model, params["encoder"], images)   # [B, dim]
    clf = tm.Classifier.load("runs/transfer/models/tacmae/seed0")  # on a robot:
    pred = clf.predict(frame, reference)                         # .label .name .probs
"""

from tacmae_jax import hardware as _hardware
from tacmae_jax.config import Config, load_config
from tacmae_jax.errors import TacMAEError
from tacmae_jax.inference import Classifier, Prediction, save_classifier
from tacmae_jax.models.tacmae import TacMAE, encode_features, predict_logits, reconstruct
from tacmae_jax.patches import (
    Mask,
    batch_masking,
    patchify,
    random_masking,
    sincos_pos_embed_2d,
    unpatchify,
)

__version__ = "0.1.0"

_hardware.reuse_freed_memory()  # before JAX starts its CPU threads: see tacmae_jax.hardware

__all__ = [
    "Classifier",
    "Config",
    "Mask",
    "Prediction",
    "TacMAE",
    "TacMAEError",
    "__version__",
    "batch_masking",
    "encode_features",
    "load_config",
    "patchify",
    "predict_logits",
    "random_masking",
    "reconstruct",
    "save_classifier",
    "sincos_pos_embed_2d",
    "unpatchify",
]
