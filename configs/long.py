"""The default protocol with ten times the training: 3000 steps of batch 32 per model,
3 seeds of every main row, each job's learning rate chosen on its validation split.

    tacmae experiment --config long --workdir runs/long

Same data, models and evaluation as configs/default.py; what changes is the budget, the 10x
of the default's 300 steps that the benchmark issue asked for (within 90 minutes on 2 cores).
Each job first trains its first seed for 300 steps at 0.5x, 1x, 2.5x and 6.25x its configured
rate, scored on its own validation split (`experiments.tuning`), then trains its seeds with
the best. On a 2-vCPU AMD EPYC (Zen 3) it took 89.3 min wall on data already simulated, 82%
of it training, the two CNN baselines 39% (README, "The long run"); with the CNNs' runs side
by side on threads (`experiment.concurrent_runs`) those two jobs took 17.1 min instead of
35.2 on a second host of that kind.
"""

from tacmae_jax.config import base_configdict


def get_config():
    c = base_configdict(__file__, "default")
    c.name = "long"
    c.train.steps = 3000
    c.train.ckpt_every = 500
    c.experiment.seeds = 3
    c.experiment.tune_lr = (0.5, 1.0, 2.5, 6.25)
    c.experiment.tune_steps = 300
    return c
