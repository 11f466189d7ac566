"""ViT-B/16 at 224 px with a 512-wide, 8-block decoder (the reference MAE sizes), for GPUs.

    tacmae pretrain --config configs/vit_base.py --workdir runs/vit_base --data DATA
"""

from tacmae_jax.config import base_configdict


def get_config():
    c = base_configdict(__file__, "default")
    c.name = "vit_base"
    c.model.patch_size = 16  # 224x224 -> 14x14 = 196 patches
    c.model.enc_dim = 768
    c.model.enc_depth = 12
    c.model.enc_heads = 12
    c.model.dec_dim = 512
    c.model.dec_depth = 8
    c.model.dec_heads = 16
    c.model.head_hidden = 512
    c.model.compute_dtype = "bfloat16"
    c.data.image_size = (224, 224)
    c.data.synth.render_hw = (240, 320)
    c.opt.warmup_steps = 2000
    c.opt.clip_norm = 10.0
    c.train.batch_size = 256
    c.train.steps = 40000
    c.train.log_every = 100
    c.train.ckpt_every = 2000
    return c
