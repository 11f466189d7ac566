"""CPU throughput benchmark (the logic lives in `tacmae_jax.benchmark`; `tacmae bench` is the
same): train-step and encoder images/s at mask ratios 0.1..0.9 and for the supervised ViT, in
float32 and bfloat16, with compile and init times, peak memory and matmul-peak shares.

    python bench/throughput.py --config configs/bench.py
"""

import sys

from tacmae_jax.benchmark import main

if __name__ == "__main__":
    sys.exit(main())
