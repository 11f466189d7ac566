"""The CPU default: simulated fabrics, a small TacMAE, sized so that the whole protocol
(`tacmae experiment`) finishes in about 15-30 minutes on 2 CPU cores, by the machine (4-8 of
them simulate the data; learning rates are chosen per job on validation, x1 or x2.5, or
x0.4 and x0.16 below them where both leave a job at chance, and the chosen run is the job's
first seed).

    tacmae experiment --config default --workdir runs/default
    tacmae pretrain --config configs/default.py --workdir runs/pretrain

Every field is at its default in `tacmae_jax/config.py` (the dataclasses carry the defaults
and a comment per field; this file changes none of them, and a test holds the two equal).
Cut against the paper's scale (configs/paper.py): 20 simulated classes instead of 118 real
fabrics, 64x64 images, a 3-block 96-wide encoder, 300 steps of batch 32, 3 seeds per
job, 4 sweep ratios with one seed each, lighter CNN baselines (one conv per block).
"""

import ml_collections

from tacmae_jax.config import default_configdict


def get_config() -> ml_collections.ConfigDict:
    c = default_configdict()
    c.name = "default"
    return c
