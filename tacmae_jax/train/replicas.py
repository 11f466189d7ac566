"""Several seeds of one model in one compiled program: the train step vmapped over stacked
states, each replica with its own init key, mask key and data order.

`run_replicas(init, step, seeds, loaders, steps)` works for any single-replica
`init(key) -> state` and `step(state, batch, key) -> (state, metrics)`; with one seed it is
the sequential path (the experiment runner uses either, by `experiment.vmap_seeds`).
With a `checkpoint_dir`, SIGTERM / SIGINT save the stacked state after the current step and
raise `Preempted`; called again with the same arguments, it continues from there to the same
result, bit for bit (the data order and the mask keys are pure functions of the step).

`train_groups` trains groups of seeds one after another, or (`concurrent`) several groups
at once, each on a thread of its own: a small model's step does not keep every core busy
(the CNN baselines' ran at 1.4 of 2 cores), and two such streams fill the gaps. Each run is
the same computation either way, so the results are the same bit for bit.
"""

from __future__ import annotations

import collections
import contextlib
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from tacmae_jax import waiting
from tacmae_jax.errors import Preempted, TacMAEError
from tacmae_jax.train import checkpoint, dispatch, optim, preemption
from tacmae_jax.train.jit import compiler_options, jit

# Jitted, vmapped programs of the init and step functions `run_replicas` was given, newest
# last: a caller that passes the same function again (`experiments.groups` does, for every
# group of one model and optimizer setting) reuses its traced and compiled program.
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()
PROGRAMS_KEPT = 8
_STORE_LOCK = threading.RLock()  # concurrent runs look up their programs at the same time


def keep_newest(store: collections.OrderedDict, key, build: Callable[[], Any], kept: int) -> Any:
    """`store[key]`, built by `build()` if missing, moved to the newest end; the oldest
    entries beyond `kept` are dropped. Thread-safe: one `build()` per missing key."""
    with _STORE_LOCK:
        value = store.pop(key) if key in store else build()
        store[key] = value
        while len(store) > kept:
            store.popitem(last=False)
        return value


def replica_program(fun: Callable, donate: bool = False) -> Any:
    """`fun` vmapped over stacked replicas and jitted (state donated if `donate`), one
    program per function object and compiler setting, the last `PROGRAMS_KEPT` kept."""

    def build():
        return jit(jax.vmap(fun), donate_argnums=0) if donate else jit(jax.vmap(fun))

    return keep_newest(_PROGRAMS, (fun, donate, repr(compiler_options())), build, PROGRAMS_KEPT)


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
    checkpoint_dir: str | Path | None = None,
    peaks: Sequence[float] | None = None,
    in_flight: int = 1,
) -> tuple[Any, list[list[dict[str, float]]], float]:
    """Train `len(seeds)` replicas for `steps` steps.

    Returns (stacked final state, per-replica metric rows every `log_every` steps and at the
    end, wall seconds of the step loop: the steps after the compiling first one, scaled to
    `steps`). The init key of replica i is `key(seeds[i])`, its mask
    key `fold_in(key(seeds[i]), 1)`, its data comes from `loaders[i]`. `states`, if given, is
    the stacked initial state (e.g. fine-tuning from pretrained params) instead of `init`'s.
    `peaks`, if given, is each replica's peak learning rate (`optim.with_peak`: the replicas
    of one program may train at different rates), else the optimizer's own. The programs of
    `init` and `step` are kept per function (`replica_program`): pass the same functions again
    and they are not traced or compiled again. `in_flight`: steps dispatched and not yet
    done, at most (`train.in_flight`, `dispatch.InFlight`).
    `checkpoint_dir` (see the module docstring) also keeps the final state, so that a group
    already done is not trained again; the caller removes it when it no longer needs it.
    """
    from tqdm.auto import tqdm

    keys = jnp.stack([jax.random.key_data(jax.random.key(s)) for s in seeds])
    keys = jax.random.wrap_key_data(keys)
    mask_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    mngr, restored = None, None
    if checkpoint_dir is not None:
        mngr = checkpoint.manager(checkpoint_dir, keep=1)
        abstract = replica_program(init).eval_shape(keys) if states is None else states
        abstract = jax.tree_util.tree_map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), abstract
        )
        # `tacmae experiment` / `transfer` have no --fresh: the same command trains these
        # seeds again from step 0 (the damaged checkpoints moved aside, none is left)
        restored = checkpoint.restore_latest(
            mngr, abstract, checkpoint_dir,
            again="the same command trains these seeds again from step 0",
        )
    if restored is not None:
        state, meta = restored
        start, history, prior = int(meta["step"]), meta["history"], float(meta["seconds"])
    else:
        state = replica_program(init)(keys) if states is None else states
        if peaks is not None:
            if len(peaks) != len(seeds):
                raise ValueError("run_replicas: one peak learning rate per replica")
            opt_state = optim.with_peak(state.opt_state, jnp.asarray(peaks, jnp.float32))
            state = state.replace(opt_state=opt_state)
        start, history, prior = 0, [[] for _ in seeds], 0.0
    vstep = replica_program(step, donate=True)
    iters = [ld.iterate(start, steps - start) for ld in loaders]
    bar = tqdm(
        total=steps,
        initial=start,
        disable=not progress,
        desc=desc,
        unit="step",
        dynamic_ncols=True,
        leave=False,
    )
    pending = None
    waiting_for = dispatch.InFlight(in_flight)
    todo = steps - start
    t0 = time.perf_counter()

    def seconds_so_far(done: int) -> float:
        # the step loop without its compiling first step, scaled to the steps done here
        return prior + (time.perf_counter() - t0) * (done / (done - 1) if done > 1 else 1.0)

    def save(done: int) -> None:
        meta = {"step": done, "history": history, "seconds": seconds_so_far(done - start)}
        checkpoint.save(mngr, state, meta)

    with contextlib.ExitStack() as stack:
        if mngr is not None:
            stack.enter_context(preemption.steps())
        for it in iters:  # closed first on the way out, still inside steps()
            stack.enter_context(preemption.closing(it))
        for i in range(start, steps):
            batch = stack_batches([next(it)[1] for it in iters])
            state, metrics = vstep(state, batch, mask_keys)
            waiting_for.push(metrics)
            if i == start and todo > 1:  # the first step compiles: time the others
                jax.block_until_ready(state)
                t0 = time.perf_counter()
            if pending is not None:
                _record(history, *pending, log_every, steps)
            pending = (i + 1, metrics)
            bar.update(1)
            if mngr is not None and i + 1 < steps and preemption.requested(i + 1):
                _record(history, *pending, log_every, steps)
                save(i + 1)
                bar.close()
                raise preemption.saved(i + 1, mngr.directory, desc)
            if mngr is None:  # on a thread of `train_groups`, a signal flags: stop now
                preemption.check()
    if pending is not None:
        _record(history, *pending, log_every, steps)
    jax.block_until_ready(state)
    bar.close()
    seconds = seconds_so_far(todo) if todo else prior
    if mngr is not None and todo:
        save(steps)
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
    checkpoint_dir: str | Path | None = None,
    peaks: Sequence[float] | None = None,
    tags: Sequence[str] | None = None,
    concurrent: int = 1,
    in_flight: int = 1,
) -> tuple[list[Any], list[list[dict[str, float]]], float]:
    """All seeds stacked in one program (`vmap`) or one after another; returns per-seed
    params (on the host), per-seed metric rows and the wall seconds of the step loops.
    `initial(indices)`, if given, builds the stacked initial state of those seeds; `peaks`
    (one per seed) their peak learning rates (`run_replicas`). `checkpoint_dir`: each group's
    `run_replicas` checkpoints in a folder of it, named by the `tags` of its runs (default:
    their seeds; give tags where one seed trains more than once, e.g. at several rates).
    `in_flight`: as `run_replicas`'s.

    `concurrent` > 1 trains that many groups at once (in waves), each on a thread of its own,
    to the same results bit for bit (the seconds are then each wave's longest loop). A signal
    stops every thread's loop after its current step (each checkpointed with a
    `checkpoint_dir`), and an error on one thread is raised once the others of its wave end.
    One process of a multi-process run trains its groups one after another."""
    tags = [str(s) for s in seeds] if tags is None else [str(t) for t in tags]
    if len(set(tags)) != len(tags) or len(tags) != len(seeds):
        raise ValueError("train_groups: one distinct tag per run")
    if concurrent < 1:
        raise ValueError(f"train_groups: concurrent must be >= 1, got {concurrent}")
    groups = [list(range(len(seeds)))] if vmap else [[i] for i in range(len(seeds))]
    wave_size = wave_width(concurrent, len(groups))

    def train(idx: list[int]):
        return run_replicas(
            init,
            step,
            [seeds[i] for i in idx],
            [loaders[i] for i in idx],
            steps,
            log_every=log_every,
            progress=progress,
            desc=desc if wave_size == 1 else f"{desc} [{'-'.join(tags[i] for i in idx)}]",
            states=None if initial is None else initial(idx),
            checkpoint_dir=None
            if checkpoint_dir is None
            else Path(checkpoint_dir) / ("seeds-" + "-".join(tags[i] for i in idx)),
            peaks=None if peaks is None else [peaks[i] for i in idx],
            in_flight=in_flight,
        )

    params, hist, seconds = [None] * len(seeds), [None] * len(seeds), 0.0
    for wave, done in zip(*in_waves(train, groups, concurrent)):
        seconds += max(sec for _, _, sec in done)
        for idx, (state, h, _) in zip(wave, done):
            host = jax.device_get(state.params)  # cut on the host: no program per leaf shape
            for j, i in enumerate(idx):
                params[i] = unstack(host, j)
                hist[i] = h[j]
    return params, hist, seconds


def wave_width(width: int, n: int) -> int:
    """How many of `n` items `in_waves` runs at once: `width`, at most `n`; one in a run of
    several processes (the preemption sync points are the process's, not a thread's)."""
    return 1 if jax.process_count() > 1 else max(1, min(width, n))


def in_waves(fn: Callable[[Any], Any], items: list, width: int) -> tuple[list, list]:
    """`fn` over `items`, `wave_width(width)` at a time (a wave of several on threads,
    `on_threads`; of one on this thread): `(waves, results)`, the items and their results
    wave by wave, in order."""
    size = wave_width(width, len(items))
    waves = [items[w : w + size] for w in range(0, len(items), size)]
    return waves, [[fn(w[0])] if len(w) == 1 else on_threads(fn, w) for w in waves]


def on_threads(fn: Callable[[Any], Any], items: list) -> list:
    """`[fn(x) for x in items]`, each on a thread of its own; once every thread has ended,
    the first error (in `items` order) is raised, a failure before a stop (`Preempted`: that
    run is saved, the failed one would fail again). The main thread keeps the signal handlers
    and counts as a training loop meanwhile (`preemption.steps`): a SIGTERM or Ctrl-C sets the
    flag that each thread reads between pieces of its work (a training loop after its step,
    feature extraction after each batch: `preemption.requested`, `preemption.check`)."""
    with preemption.steps(), ThreadPoolExecutor(len(items), "tacmae-run") as pool:
        futures = [pool.submit(fn, x) for x in items]
        waiting.wait(futures)  # woken often: a signal may land on a run's thread
        errors = [e for e in (f.exception() for f in futures) if e is not None]
    failed = [e for e in errors if not isinstance(e, Preempted)]
    if failed:
        raise failed[0]
    if len(errors) > 1 and all(hasattr(e, "saved") for e in errors):
        raise preemption.saved_together(errors)  # one line for every run that stopped
    if errors:
        raise errors[0]
    return [f.result() for f in futures]
