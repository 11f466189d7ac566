"""`python -m tacmae_jax.benchmark`: the benchmark (and the child side of a fresh-process row)."""

import sys

from tacmae_jax.benchmark.runner import main

sys.exit(main())
