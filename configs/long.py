"""The default protocol with about five times the training: 1500 steps of batch 32 per model,
3 seeds of every main row, each job's learning rate chosen on its validation split.

    tacmae experiment --config long --workdir runs/long

Same data, models and evaluation as configs/default.py; what changes is the budget. Each job
first trains its first seed for 300 steps at 0.5x, 1x, 2.5x and 6.25x its configured rate,
scored on its own validation split (`experiments.tuning`), then trains its seeds with the
best. The issue asked for 10x the default's budget within 90 minutes on 2 cores; measured
throughput on this project's 2-vCPU machines (bench/RESULTS.md: about 640 training images/s
for TacMAE, 420 for the ViT, 260-270 for the CNNs) put 10x with 3 seeds near 3 hours, so
this is 5x. Measured (README, "The long run"): 35.8 min wall on a 2-vCPU AMD EPYC (Zen 3)
on data already simulated (3344 s user, 33 s system CPU time; 57.0 min on a loaded host).
"""

import pathlib
import runpy

_default = runpy.run_path(str(pathlib.Path(__file__).with_name("default.py")))["get_config"]


def get_config():
    c = _default()
    c.name = "long"
    c.train.steps = 1500
    c.train.ckpt_every = 250
    c.experiment.seeds = 3
    c.experiment.tune_lr = (0.5, 1.0, 2.5, 6.25)
    c.experiment.tune_steps = 300
    return c
