"""Why a wake was late: the host's wake latency apart from the loop's congestion.

A master-timer wake is late by ``now - expiry`` (the first expiry it drains:
when ticks were merged, the lateness counts from the first of them). Two things make it so, and a
user needs to know which: the **host** (the kernel waking the thread after the
timer expired: idle states, other processes, a vCPU preempted) and the
**loop** (the event loop was busy with other callbacks, and the tick waited
behind them). On the standard asyncio loop both can be seen exactly from the
selector call that delivered the wake: a probe stamps each ``select()`` call
and return (two clock reads per loop iteration, no syscall), and

    host = return - max(call, expiry)       (clamped to [0, late])
    loop = late - host

so a tick that expired while the loop was in ``select`` owes ``return -
expiry`` to the host and the callbacks run ahead of it in that iteration to
the loop; a tick that expired while the loop was busy owes the whole wait
until the next ``select`` (and the callbacks after it) to the loop.

Limits. uvloop (libuv) exposes no hook around its poll: there the split is not
available and only the wake's total lateness is kept. A loop whose selector
is not ``selectors``-based likewise. The split is per wake (the master timer
wakes once per tick for every task); a task's own lateness adds its place in
the dispatch pass, which is neither.

Per task. Every tick a wake drains goes into a ``WakeJournal`` under its
expiry instant, with its own split (a wake that drained merged ticks splits
each of them against its own expiry). A task's run inherits the split of the
tick of its slot: nothing is recorded per run on the hot path; the telemetry
looks its runs' slot instants up in batches, when it folds (see
``TaskTelemetry``), and the rest of the run's lateness (its place in the
dispatch pass, a barrier it waited for) is the *dispatch* part.
"""

from __future__ import annotations

import asyncio
import bisect
import selectors
from collections.abc import Callable
from typing import Any

__all__ = ["SelectProbe", "WakeJournal", "split_wake"]


class SelectProbe:
    """Stamps every ``select()`` of an asyncio selector loop (see the module docstring)."""

    __slots__ = ("_now", "_selector", "call_ns", "return_ns")

    def __init__(self, selector: selectors.BaseSelector, now: Callable[[], int]) -> None:
        self._selector = selector
        self._now = now
        self.call_ns = self.return_ns = 0
        select = selector.select

        def stamped(timeout: float | None = None) -> Any:
            self.call_ns = now()
            try:
                return select(timeout)
            finally:
                self.return_ns = now()

        selector.select = stamped  # type: ignore[method-assign]

    @classmethod
    def install(
        cls, loop: asyncio.AbstractEventLoop, now: Callable[[], int]
    ) -> SelectProbe | None:
        """A probe on ``loop``'s selector, or ``None`` where none can be installed (uvloop)."""
        selector = getattr(loop, "_selector", None)
        if not isinstance(selector, selectors.BaseSelector) or "select" in vars(selector):
            return None  # not a selector loop, or already probed
        return cls(selector, now)

    def remove(self) -> None:
        vars(self._selector).pop("select", None)


def split_wake(late_ns: int, expiry_ns: int, call_ns: int, return_ns: int) -> int:
    """The host's part of a wake ``late_ns`` late (the loop's part is the rest)."""
    host = return_ns - (call_ns if call_ns > expiry_ns else expiry_ns)
    if host < 0:
        return 0
    return late_ns if host > late_ns else host


class WakeJournal:
    """The host and loop parts of every measured tick, by expiry instant (scheduling clock).

    Dense: parallel lists in tick order (``order``, the expiries, ascending; ``host``,
    ``loop`` and their sum ``late``). A task's ordinary runs serve slots one period
    apart, so their ticks are one strided slice of the lists (``parts``): the lookup
    costs two bisects and a few C-level slices per batch of runs, not a lookup per run,
    and a tick costs four appends. Kept until the tasks took their runs' parts:
    ``trim`` drops the oldest ticks.
    """

    __slots__ = ("host", "late", "loop", "order")

    def __init__(self) -> None:
        self.order: list[int] = []  # expiries, oldest first
        self.host: list[int] = []
        self.loop: list[int] = []
        self.late: list[int] = []  # host + loop: the tick's lateness

    def __len__(self) -> int:
        return len(self.order)

    def add(self, expiry_ns: int, host_ns: int, loop_ns: int) -> None:
        self.order.append(expiry_ns)
        self.host.append(host_ns)
        self.loop.append(loop_ns)
        self.late.append(host_ns + loop_ns)

    @property
    def last_ns(self) -> int:
        """The latest tick's expiry (-1 before the first)."""
        return self.order[-1] if self.order else -1

    def parts(self, expiries: list[int]) -> tuple[list[int], list[int], list[int], list[int]]:
        """``(expiries, host, loop, late)`` of the journaled ticks among ``expiries``.

        ``expiries`` ascend; those not journaled (before the measurement began, or
        trimmed) are left out of all four lists alike.
        """
        order, n = self.order, len(expiries)
        i = bisect.bisect_left(order, expiries[0])
        j = bisect.bisect_left(order, expiries[-1], i)
        if j < len(order) and order[j] == expiries[-1] and (j - i) % (n - 1 or 1) == 0:
            taken = slice(i, j + 1, (j - i) // (n - 1) if n > 1 else 1)
            if order[taken] == expiries:  # evenly spaced, all journaled: one slice
                return expiries, self.host[taken], self.loop[taken], self.late[taken]
        # runs with skips between them, or ticks not journaled: one lookup each
        places = [bisect.bisect_left(order, e, i) for e in expiries]
        found = [
            (e, k)
            for e, k in zip(expiries, places, strict=True)
            if k < len(order) and order[k] == e
        ]
        host, loop, late = self.host, self.loop, self.late
        return (
            [e for e, _ in found],
            [host[k] for _, k in found],
            [loop[k] for _, k in found],
            [late[k] for _, k in found],
        )

    def trim(self, before_ns: int) -> None:
        """Forget the ticks that expired before ``before_ns``."""
        k = bisect.bisect_left(self.order, before_ns)
        if k:
            del self.order[:k], self.host[:k], self.loop[:k], self.late[:k]
