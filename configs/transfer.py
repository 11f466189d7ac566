"""The object-transfer study (the paper's YCB table) at the CPU default's scale.

    tacmae transfer --encoder runs/default --config configs/transfer.py --workdir runs/transfer

Only the `transfer` group is read from this file: the objects are rendered with the encoder
run's own sensor and image settings. Six simulated objects, 12 full-contact presses each for
fine-tuning, 12 partial touches each (about 11.5% of the field) to recognise; TacMAE with the
reference MAE's layer-wise lr decay, both CNN baselines from their fabric pretraining.
"""

from tacmae_jax.config import base_configdict


def get_config():
    c = base_configdict(__file__, "default")
    c.name = "transfer"
    c.transfer.seeds = 2  # as many as the default experiment's TacMAE seeds
    c.transfer.steps = 200
    return c
