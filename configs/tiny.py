"""Toy size for tests and smoke runs: seconds on a laptop CPU.

    tacmae pretrain --config configs/tiny.py --workdir runs/tiny
"""

from tacmae_jax.config import base_configdict


def get_config():
    c = base_configdict(__file__, "default")
    c.name = "tiny"
    c.model.patch_size = 8  # 32x32 -> 16 patches
    c.model.enc_dim = 32
    c.model.enc_depth = 2
    c.model.enc_heads = 2
    c.model.dec_dim = 32
    c.model.dec_depth = 1
    c.model.dec_heads = 2
    c.model.head_hidden = 32
    c.data.image_size = (32, 32)
    c.data.prefetch = 1
    c.data.workers = 1  # a few presses: spawning workers would cost more than it saves
    c.data.synth.num_classes = 4
    c.data.synth.events_per_class = 6
    c.data.synth.frames_per_event = 8
    c.data.synth.render_hw = (48, 64)
    c.opt.base_lr = 1e-3
    c.opt.warmup_steps = 5
    c.train.batch_size = 16
    c.train.steps = 30
    c.train.log_every = 5
    c.train.ckpt_every = 10
    c.train.cpu_compile = "o0"  # runs of this size are all compilation: -O0 halves it
    c.eval.batch_size = 64
    c.eval.probe_epochs = 30
    c.baseline.widths = (8, 16)
    c.baseline.hidden = 32
    c.experiment.seeds = 2
    c.experiment.sweep_ratios = (0.5, 0.7)  # 0.7 reuses the main TacMAE run
    c.experiment.tune_lr = ()  # the configured rates (tests/test_tuning.py runs the tuning)
    c.experiment.tune_extend = 0  # tiny runs sit near chance: keep a given grid as given
    c.transfer.events_per_object = 4
    c.transfer.frames_per_event = 6
    c.transfer.attempts = 3
    c.transfer.steps = 20
    c.transfer.batch_size = 16
    c.transfer.warmup_steps = 5
    return c
