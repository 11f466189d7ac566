"""Config "B" of the CPU throughput benchmark (issue 5): 128 px images, patch 16, a 12-block
192-wide encoder and a 4-block 128-wide decoder, batch 32. The 224 px variant (196 patches,
used for the peak-memory figure) is `--set data.image_size=[224,224]`; the benchmark adds it.

    python bench/throughput.py --config configs/bench.py
    tacmae bench --config configs/bench.py
"""

from tacmae_jax.config import base_configdict


def get_config():
    c = base_configdict(__file__, "default")
    c.name = "bench"
    c.model.variant = "tacmae"  # the benchmark also times "vit" (no masking) itself
    c.model.patch_size = 16  # 128x128 -> 8x8 = 64 patches (224x224 -> 14x14 = 196)
    c.model.enc_dim = 192  # encoder width (ViT-Ti)
    c.model.enc_depth = 12  # encoder blocks
    c.model.enc_heads = 3  # encoder attention heads (head dim 64)
    c.model.dec_dim = 128  # decoder width
    c.model.dec_depth = 4  # decoder blocks
    c.model.dec_heads = 4  # decoder attention heads (head dim 32)
    c.model.mlp_ratio = 4.0  # MLP hidden width / model width
    c.model.mask_ratio = 0.7  # the headline ratio; the benchmark sweeps 0.1..0.9
    c.model.compute_dtype = "float32"  # the benchmark runs float32 and bfloat16 itself
    c.data.image_size = (128, 128)  # (H, W); 224x224 for the memory figure
    c.data.channels = 3  # RGB
    c.train.batch_size = 32  # images per train step
    return c
