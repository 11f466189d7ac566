"""The taxim simulator: fabric textures, presses, markers, sensor noise and true contact masks
(`synth`, `textures`), the transfer study's objects (`objects`), written through the data-set
writer of `tacmae_jax.data` (`pipeline`). It sits above `data`, which knows no simulator.

from tacmae_jax import sim
path = sim.synthesize(cfg, "runs/fabrics")        # the configured fabric presses, once
path = sim.ensure_dataset(cfg, workdir)           # a given folder, or <workdir>/data simulated
"""

from tacmae_jax.sim.pipeline import ensure_dataset, synthesize

__all__ = ["ensure_dataset", "synthesize"]
