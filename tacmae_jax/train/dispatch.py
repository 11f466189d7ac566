"""How far the host runs ahead of the device: at most `limit` dispatched train steps not yet
done (`train.in_flight`).

JAX dispatches a jitted call asynchronously and returns at once, so a step loop queues the
next step while the last still runs. On XLA:CPU that next step does not wait idle: its
execution starts beside the running one, with temporaries of its own, the parts that do not
need the running step's outputs competing with it for the same cores. Measured on config B
(batch 32, float32, a 2-vCPU Zen 5 host, 2026-12-24; `bench/RESULTS.md`, "Steps in flight"):
waiting for each step before dispatching the next ran 1.3-1.5x faster at 224 px and mask 0.1
(25-30 against 14-19 img/s), 1.14x [0.81, 1.60] at 224 px and mask 0.7, level at 128 px (with
a peak RSS 0.2-0.5 GB lower) and at the default experiment's 64 px, where a step takes 20 ms.
Waiting for the step before the last instead (two in flight) was as slow as no limit.
"""

from __future__ import annotations

import collections
from typing import Any

import jax


class InFlight:
    """`push(out)` after dispatching each step, `out` one of its outputs that the next step
    does not donate (its metrics): it returns once at most `limit - 1` earlier steps are
    still running, so that at most `limit` are when the next is dispatched. `limit` 0: no
    limit (JAX's own asynchronous dispatch)."""

    def __init__(self, limit: int) -> None:
        if limit < 0:
            raise ValueError(f"InFlight: limit must be >= 0, got {limit}")
        self.limit = limit
        self._pending: collections.deque[Any] = collections.deque()

    def push(self, out: Any) -> None:
        if self.limit == 0:
            return
        self._pending.append(out)
        while len(self._pending) >= self.limit:
            jax.block_until_ready(self._pending.popleft())
