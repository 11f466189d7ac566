"""The full protocol at the paper's scale, for a GPU: every mask ratio 10%-90%, 3 seeds.

    tacmae prepare --src GELFABRIC_DIR --out data/gelfabric --config configs/paper.py
    tacmae experiment --config configs/paper.py --workdir runs/paper --data data/gelfabric

The paper states no image, patch or model size; this uses the reference MAE's ViT-B/16 at
224 px with its 512-wide 8-block decoder. Without --data it simulates 118 fabric classes.
"""

from tacmae_jax.config import base_configdict


def get_config():
    c = base_configdict(__file__, "vit_base")
    c.name = "paper"
    # The paper's head ends in a ReLU after the logits too; measured here, that froze a 20-class
    # head (ce stuck at ln 20, zero gradient), so model.head_final_relu stays False. The paper's
    # head: --set model.head_final_relu=true.
    c.data.synth.num_classes = 118  # the fabric data set of Yuan et al. (CVPR 2017)
    c.data.synth.events_per_class = 40  # about 10 flat, 15 fold, 15 random presses per fabric
    c.train.steps = 20000
    c.baseline.widths = (64, 128, 256, 512)
    c.baseline.hidden = 512
    c.experiment.seeds = 3
    c.experiment.sweep_ratios = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
    c.experiment.sweep_seeds = 3
    c.eval.probe_epochs = 90
    return c
