"""Legal-looking settings of `configs/tiny.py` that passed validation and then crashed,
trained nothing or reported something meaningless: each is now a one-line error naming the
option, or handled. Validation-level and unit tests only (fast)."""

from __future__ import annotations

import pytest

from tacmae_jax.config import load_config
from tacmae_jax.errors import TacMAEError


def tiny(*overrides: str):
    return load_config("tiny", list(overrides))


@pytest.mark.parametrize(
    "overrides, option",
    [
        (("model.variant=mae", "model.mask_ratio=0.0"), "model.mask_ratio"),
        (("model.variant=mae", "model.lambda_rec=0"), "model.lambda_rec"),
        (("model.variant=vit", "model.lambda_ce=0"), "model.lambda_ce"),
        (("model.lambda_ce=0", "model.lambda_rec=0"), "model.lambda_ce"),
        (("model.lambda_ce=0", "model.mask_ratio=0.0"), "model.lambda_ce"),
    ],
)
def test_a_model_with_no_loss_left_is_refused(overrides, option):
    # before: mae at mask 0 trained 30 steps with loss 0, grad_norm 0 and exit 0
    with pytest.raises(TacMAEError, match=option) as e:
        tiny(*overrides)
    assert "\n" not in str(e.value) and "no loss" in str(e.value)


@pytest.mark.parametrize(
    "overrides",
    [
        ("model.mask_ratio=0.0",),  # tacmae: the head's ce is left (a ViT with a decoder)
        ("model.variant=vit", "model.lambda_rec=0"),  # no decoder: lambda_rec unused
        ("model.variant=mae", "model.mask_ratio=0.05"),  # hides one patch of 16
        ("model.variant=mae", "model.lambda_ce=0"),
    ],
)
def test_a_model_with_a_loss_left_is_accepted(overrides):
    tiny(*overrides)
