"""Prototype: serve a due master tick at the asyncio loop's callback boundaries.

A shared loop runs, in each iteration, every callback that was ready when the
iteration began; a tick whose timer expires meanwhile is seen only at the next
``select`` and so waits for all of them. ``TickFirst`` replaces the loop's ready
queue (``loop._ready``, a ``collections.deque``) by a subclass whose ``popleft``
first checks the scheduler's next tick instant (one ``CLOCK_MONOTONIC`` read and
a compare) and, when it has passed, runs the scheduler's wake callback there,
before the next callback: the tick waits for at most the callback in progress.
The timerfd is drained by that call; its later readiness finds nothing and
returns.

This is an evaluation prototype (``benchmarks/service_load.py --setups
shared,tickfirst``; ``python benchmarks/tick_first.py`` measures the cost per
callback). It relies on CPython details: the ready queue's attribute name and
``BaseEventLoop._run_once`` calling ``self._ready.popleft()`` per callback
(3.11-3.13); uvloop has its own C queue and cannot take it.

    python benchmarks/tick_first.py [--callbacks 1000000]
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import statistics
import sys
import time
from typing import Any

import gridtick

_now = time.monotonic_ns
RETRY_NS = 20_000


_popleft = collections.deque.popleft


class TickFirst(collections.deque):  # type: ignore[type-arg]  # holds asyncio Handles
    """A ready queue that serves the scheduler's due tick before the next callback."""

    __slots__ = ("deadline", "early", "sched")

    def __init__(self, items: Any, sched: gridtick.Scheduler) -> None:
        super().__init__(items)
        self.sched = sched
        self.deadline = self._next()
        self.early = 0
        """Ticks served here, ahead of callbacks (count)."""

    def _next(self) -> int:
        s: Any = self.sched
        return int(s._tick_origin_ns + (s._ticks + 1) * s._base_ns) if s._base_ns else 1 << 62

    def popleft(self) -> Any:
        if _now() >= self.deadline:
            self._serve()
        return _popleft(self)

    def _serve(self) -> None:
        s: Any = self.sched
        ticks = s._ticks
        s._on_wake()  # drains the timer; a wake already served returns at once
        if s._ticks != ticks:
            self.early += 1
            self.deadline = self._next()
        else:
            # Served already, or the kernel has not fired the timer yet (the clock is past
            # the expiry, the timerfd not yet readable): look again in RETRY_NS, not at
            # every callback (a read syscall each).
            self.deadline = max(self._next(), _now() + RETRY_NS)


def install(loop: asyncio.AbstractEventLoop, sched: gridtick.Scheduler) -> TickFirst:
    """Put a ``TickFirst`` queue in ``loop`` for the running ``sched`` (asyncio only)."""
    ready = getattr(loop, "_ready", None)
    if type(ready) is not collections.deque:
        raise TypeError(f"not a standard asyncio loop (ready queue {type(ready).__name__})")
    queue = TickFirst(ready, sched)
    loop._ready = queue  # type: ignore[attr-defined]
    return queue


def uninstall(loop: asyncio.AbstractEventLoop) -> None:
    """Put a plain deque back."""
    loop._ready = collections.deque(loop._ready)  # type: ignore[attr-defined]


# ---------------------------------------------------------------------- cost per callback


async def _callbacks(n: int, with_queue: bool) -> float:
    """ns per callback of a loop running ``n`` trivial callbacks (chained call_soon)."""
    loop = asyncio.get_running_loop()
    sched = gridtick.Scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=1_000_000, name="t")
    done = loop.create_future()
    left = [n]

    def step() -> None:
        left[0] -= 1
        if left[0]:
            for _ in range(8):  # 8 ready at a time, as a busy service has
                loop.call_soon(_noop)
            loop.call_soon(step)
        else:
            done.set_result(None)

    async with sched:
        if with_queue:
            install(loop, sched)
        t0 = time.perf_counter_ns()
        loop.call_soon(step)
        await done
        elapsed = time.perf_counter_ns() - t0
        if with_queue:
            uninstall(loop)
    return elapsed / (9 * n)


def _noop() -> None:
    pass


def main() -> None:
    parser = argparse.ArgumentParser(description="cost per callback of TickFirst")
    parser.add_argument("--callbacks", type=int, default=50_000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    plain, queued = [], []
    for _ in range(args.rounds):  # interleaved
        plain.append(asyncio.run(_callbacks(args.callbacks, False)))
        queued.append(asyncio.run(_callbacks(args.callbacks, True)))
    med_p, med_q = statistics.median(plain), statistics.median(queued)
    print(
        f"Python {sys.version.split()[0]}: plain {med_p:.0f} ns/callback "
        f"[{min(plain):.0f}, {max(plain):.0f}], tickfirst {med_q:.0f} "
        f"[{min(queued):.0f}, {max(queued):.0f}], +{med_q - med_p:.0f} ns "
        f"(+{100 * (med_q / med_p - 1):.0f} %)"
    )


if __name__ == "__main__":
    main()
