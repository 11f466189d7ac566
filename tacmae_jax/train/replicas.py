"""Several seeds of one model in one compiled program: the train step vmapped over stacked
states, each replica with its own init key, mask key and data order.

`run_replicas(init, step, seeds, loaders, steps)` works for any single-replica
`init(key) -> state` and `step(state, batch, key) -> (state, metrics)`; with one seed it is
the sequential path (the experiment runner uses either, by `experiment.vmap_seeds`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tacmae_jax.errors import TacMAEError


def stack_batches(batches: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([b[k] for b in batches]) for k in batches[0]}


def unstack(tree: Any, i: int) -> Any:
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def run_replicas(
    init: Callable[[jax.Array], Any],
    step: Callable[[Any, dict, jax.Array], tuple[Any, dict]],
    seeds: Sequence[int],
    loaders: Sequence[Any],
    steps: int,
    *,
    log_every: int = 20,
    progress: bool = True,
    desc: str = "train",
    states: Any = None,
) -> tuple[Any, list[list[dict[str, float]]], float]:
    """Train `len(seeds)` replicas for `steps` steps.

    Returns (stacked final state, per-replica metric rows every `log_every` steps and at the
    end, wall seconds of the step loop: the steps after the compiling first one, scaled to
    `steps`). The init key of replica i is `key(seeds[i])`, its mask
    key `fold_in(key(seeds[i]), 1)`, its data comes from `loaders[i]`. `states`, if given, is
    the stacked initial state (e.g. fine-tuning from pretrained params) instead of `init`'s.
    """
    from tqdm.auto import tqdm

    keys = jnp.stack([jax.random.key_data(jax.random.key(s)) for s in seeds])
    keys = jax.random.wrap_key_data(keys)
    mask_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    state = jax.jit(jax.vmap(init))(keys) if states is None else states
    vstep = jax.jit(jax.vmap(step), donate_argnums=0)
    history: list[list[dict[str, float]]] = [[] for _ in seeds]
    iters = [ld.iterate(0, steps) for ld in loaders]
    bar = tqdm(
        total=steps, disable=not progress, desc=desc, unit="step", dynamic_ncols=True, leave=False
    )
    pending = None
    t0 = time.perf_counter()
    for i in range(steps):
        batch = stack_batches([next(it)[1] for it in iters])
        state, metrics = vstep(state, batch, mask_keys)
        if i == 0 and steps > 1:  # the first step compiles: time the others
            jax.block_until_ready(state)
            t0 = time.perf_counter()
        if pending is not None:
            _record(history, *pending, log_every, steps)
        pending = (i + 1, metrics)
        bar.update(1)
    _record(history, *pending, log_every, steps)
    jax.block_until_ready(state)
    bar.close()
    # seconds of the step loop without the compiling first step, scaled to all `steps`
    seconds = (time.perf_counter() - t0) * (steps / (steps - 1) if steps > 1 else 1.0)
    return state, history, seconds


def _record(history, step: int, metrics: dict, log_every: int, last: int) -> None:
    values = jax.device_get(metrics)
    loss = np.asarray(values["loss"])
    if not np.all(np.isfinite(loss)):
        bad = int(np.flatnonzero(~np.isfinite(loss))[0])
        raise TacMAEError(f"training stopped: replica {bad} has loss {loss[bad]} at step {step}")
    if step % log_every and step not in (1, last):
        return
    for r, rows in enumerate(history):
        rows.append({"step": step, **{k: float(np.asarray(v)[r]) for k, v in values.items()}})


def train_groups(
    init: Callable[[jax.Array], Any] | None,
    step: Callable[[Any, dict, jax.Array], tuple[Any, dict]],
    seeds: Sequence[int],
    loaders: Sequence[Any],
    steps: int,
    *,
    vmap: bool,
    log_every: int = 20,
    progress: bool = True,
    desc: str = "train",
    initial: Callable[[list[int]], Any] | None = None,
) -> tuple[list[Any], list[list[dict[str, float]]], float]:
    """All seeds stacked in one program (`vmap`) or one after another; returns per-seed
    params (on the host), per-seed metric rows and the wall seconds of the step loops.
    `initial(indices)`, if given, builds the stacked initial state of those seeds."""
    groups = [list(range(len(seeds)))] if vmap else [[i] for i in range(len(seeds))]
    params, hist, seconds = [None] * len(seeds), [None] * len(seeds), 0.0
    for idx in groups:
        state, h, sec = run_replicas(
            init,
            step,
            [seeds[i] for i in idx],
            [loaders[i] for i in idx],
            steps,
            log_every=log_every,
            progress=progress,
            desc=desc,
            states=None if initial is None else initial(idx),
        )
        seconds += sec
        for j, i in enumerate(idx):
            params[i] = jax.device_get(unstack(state.params, j))
            hist[i] = h[j]
    return params, hist, seconds
