"""Stop on SIGTERM / SIGINT at a step boundary, with the step saved.

Clusters send SIGTERM some seconds before they kill a job (SLURM, preemptible VMs). Inside
`handle_signals()` the first SIGTERM or SIGINT raises `errors.Preempted` at once, except
while a training loop runs (`steps()`): there it only sets a flag, the loop asks
`requested(step)` after each step, saves a checkpoint and raises `Preempted` itself. A second
SIGINT stops at once (Ctrl-C twice); a repeated SIGTERM does not cut the save short. Every
writer renames complete files into place, so stopping anywhere else leaves nothing
half-written either.

Inside `shielded()` (an orbax write: a checkpoint, an export; a loop closing its data
prefetch on its way out) no signal raises: orbax's writer threads and its event loop do not
survive a `KeyboardInterrupt` between them (each thread then prints a traceback), and the
write would be lost. In a training loop the signal waits for the step's save (the loop stops
after it); outside one it raises when the block is done.

In a run of several processes the signal goes to JAX's preemption service instead (it owns
SIGTERM there) and `requested` asks `multihost_utils.reached_preemption_sync_point`, so
every process stops after the same step and takes part in the same save.

Training loops may run on threads of their own (`replicas.train_groups` with `concurrent`):
the handlers live in the main thread, the nesting counts are shared under a lock, and each
loop stops after its own current step.
"""

from __future__ import annotations

import contextlib
import functools
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import jax

from tacmae_jax.errors import Preempted

_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class _State:
    installed = 0  # nesting depth of handle_signals()
    blocks = 0  # outermost handle_signals() blocks entered so far (a stop belongs to one)
    handled = 0  # calls of the handler so far (a stop to send again is sent while this stays)
    loops = 0  # nesting depth of steps()
    shielded = 0  # nesting depth of shielded()
    signum: int | None = None
    held: int | None = None  # a signal that stops at once, held until shielded() ends
    lock = threading.Lock()  # the counts above change on the training threads too


def _count(name: str, delta: int) -> None:
    """Add `delta` to the `_State` count `name` (atomically: loops run on several threads)."""
    with _State.lock:
        setattr(_State, name, getattr(_State, name) + delta)


_AT_ONCE = "stopped by {} (what was finished is saved; run the same command to continue)"


def _handler(signum: int, frame) -> None:
    _State.handled += 1
    again = _State.signum is not None
    if _State.loops == 0 or (again and signum == signal.SIGINT):
        if _State.shielded:  # in a loop the save under way is followed by the stop anyway
            if _State.loops == 0:
                _State.held = signum
            return
        if _inside_hook(frame):  # what the hook raises Python drops ("Exception ignored in
            _RESEND.put((signum, _State.blocks, _State.handled))  # sys.unraisablehook"):
            return  # it is sent again instead
        _raise_at_once(signum)
    if not again:
        _State.signum = signum


def _raise_at_once(signum: int) -> None:
    name = signal.Signals(signum).name
    raise Preempted(_AT_ONCE.format(name), signal_name=name)


REDELIVER_S = 0.02  # a stop Python swallowed is sent again after this
RESEND_WAIT_S = 0.1  # and again while the handler has not run this long after a send

# Stops to send again, read by one daemon thread. `SimpleQueue.put` runs no Python code and
# takes no lock a signal handler could already hold: it is safe to call from the hook and the
# handler, wherever they interrupted the main thread (starting a thread there is not).
_RESEND: queue.SimpleQueue = queue.SimpleQueue()
_resender: threading.Thread | None = None


def _resend_loop() -> None:
    main = threading.main_thread().ident
    while True:
        signum, block, handled = _RESEND.get()
        time.sleep(REDELIVER_S)  # the main thread is back in ordinary code by then, or it
        # is swallowed again and comes back here. Sent until the handler has run, and not
        # when it has run since the stop was queued (one stop queued twice, by the handler
        # inside the hook and by the hook, raises once): in about 1 full test run in 10 one
        # send did not wake the main thread's 5 s sleep (why was not found)
        while _State.installed and _State.blocks == block and _State.handled == handled:
            # to the main thread: a signal sent to the process may land on another thread,
            # and a main thread blocked in a wait then ran the handler only when it ended
            signal.pthread_kill(main, signum)
            t0 = time.monotonic()
            while _State.handled == handled and time.monotonic() - t0 < RESEND_WAIT_S:
                time.sleep(0.005)


def _start_resender() -> None:
    global _resender
    if _resender is None or not _resender.is_alive():  # (not alive in a forked child)
        _resender = threading.Thread(target=_resend_loop, name="tacmae-resend", daemon=True)
        _resender.start()


def _hook(previous, unraisable) -> None:
    """`sys.unraisablehook` that sends a swallowed stop again. The handler raises `Preempted`
    wherever the main thread is, and where that is a garbage-collector callback (JAX has one
    that runs at every collection) or a `__del__`, Python prints the exception as "ignored"
    and goes on: the run then finished as if no signal had come (`tacmae pretrain` stopped
    3.5 s and 7.5 s in: exit 0, a traceback, the stop lost). The same signal is sent again a
    moment later, when the main thread is back in ordinary code, where it raises (by the
    thread that reads `_RESEND`: a timer thread started here fired, behind busy threads,
    before `Thread.start` had returned, and what the handler raised here was dropped too).
    Every other report goes to `previous`."""
    exc = unraisable.exc_value
    if isinstance(exc, Preempted) and _State.installed:
        _RESEND.put((signal.Signals[exc.signal_name], _State.blocks, _State.handled))
        return
    previous(unraisable)


def _inside_hook(frame) -> bool:
    """Whether `frame` runs inside `_hook` (a signal that lands there, or in what it calls)."""
    while frame is not None:
        if frame.f_code is _hook.__code__:
            return True
        frame = frame.f_back
    return False


def _redelivering(previous):
    hook = functools.partial(_hook, previous)
    hook.redelivering = True
    return hook


def _multi_process() -> bool:
    """Whether this is one process of several. Asked without starting the backend: the
    command line installs the handlers before a command calls `jax.distributed.initialize`,
    which must come before anything starts it (`jax.process_count()` would)."""
    return jax.distributed.is_initialized() and jax.process_count() > 1


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """Turn SIGTERM / SIGINT into `Preempted` for the block (main thread only; nestable)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous, hook = {}, None
    if _State.installed == 0:
        _State.signum = None
        _State.blocks += 1  # a stop still to be sent again from a block before is dropped
        for s in _SIGNALS:
            if s == signal.SIGTERM and _multi_process():
                continue  # JAX's preemption service handles it (see `requested`)
            previous[s] = signal.signal(s, _handler)
        _start_resender()
        if not getattr(sys.unraisablehook, "redelivering", False):
            hook = sys.unraisablehook
            sys.unraisablehook = ours = _redelivering(hook)
    _State.installed += 1
    try:
        yield
    finally:
        _State.installed -= 1
        for s, h in previous.items():
            signal.signal(s, h)
        if hook is not None and sys.unraisablehook is ours:  # else wrapped since: inert
            sys.unraisablehook = hook
        if _State.installed == 0:
            _State.signum = None


@contextlib.contextmanager
def steps() -> Iterator[None]:
    """A training loop: signals set a flag that `requested` reports after the current step."""
    with handle_signals():
        _count("loops", 1)
        try:
            yield
        finally:
            _count("loops", -1)


@contextlib.contextmanager
def shielded() -> Iterator[None]:
    """A block no signal cuts short (see the module's docstring); nestable."""
    _count("shielded", 1)
    try:
        yield
    finally:
        held = None
        with _State.lock:
            _State.shielded -= 1
            if _State.shielded == 0:
                held, _State.held = _State.held, None
    if held is not None:
        _raise_at_once(held)


@contextlib.contextmanager
def closing(batches: Iterator) -> Iterator[Iterator]:
    """`contextlib.closing` for a loop's batch generator, closed (its prefetch thread joined)
    inside `shielded()`: a repeated Ctrl-C while the loop stops does not interrupt the join."""
    try:
        yield batches
    finally:
        with shielded():
            batches.close()


def requested(step: int) -> bool:
    """Whether the loop should save `step` and stop (every process gets the same answer)."""
    if _multi_process():
        from jax.experimental import multihost_utils

        return bool(multihost_utils.reached_preemption_sync_point(step))
    return _State.signum is not None


def signal_name() -> str:
    return signal.Signals(_State.signum).name if _State.signum is not None else "SIGTERM"


def saved(step: int, directory: str | Path, what: str = "") -> Preempted:
    """The `Preempted` a loop raises once it has checkpointed `step` in `directory` (kept on
    it as `.saved`, for `saved_together`)."""
    where = f" of {what}" if what else ""
    stop = Preempted(
        f"stopped by {signal_name()} after step {step}{where}: checkpoint written in "
        f"{directory}; run the same command to continue",
        signal_name=signal_name(),
    )
    stop.saved = (step, what, Path(directory))
    return stop


def saved_together(stops: list[Preempted]) -> Preempted:
    """One `Preempted` for loops that stopped side by side (`saved` of each): every run's
    step, and the folder that holds their checkpoints."""
    records = [s.saved for s in stops]
    steps = ", ".join(f"step {n}" + (f" of {what}" if what else "") for n, what, _ in records)
    common = os.path.commonpath([str(d) for _, _, d in records])
    return Preempted(
        f"stopped by {stops[0].signal_name} after {steps}: checkpoints written in {common}; "
        "run the same command to continue",
        signal_name=stops[0].signal_name,
    )


def check() -> None:
    """Between pieces of work (jobs of an experiment): stop now if a signal came."""
    if _State.signum is not None:
        _raise_at_once(_State.signum)
