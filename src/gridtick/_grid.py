"""The pure grid: which tasks are due at ``now``, in integer nanoseconds.

Theory of operation
-------------------
Task ``i`` has a period ``P`` and an offset ``O`` (``0 <= O < P``). Its slot
``k >= 1`` starts at ``epoch + O + k*P``; the epoch itself is never a slot.
``next[i]`` is the first slot not yet served. ``take_due(now)`` returns every
task with ``next[i] <= now``, once each, in registration order, and moves its
``next[i]`` strictly past ``now``:

1. ``skipped := carry[i]``, then ``carry[i] := 0``.
2. ``stepped := next[i] + P``. If ``stepped > now`` the task simply steps.
   Otherwise whole slots were missed: ``next[i]`` snaps, in closed form, to the
   first grid point strictly after ``now``, and (if the task was served before)
   the abandoned slots go to ``carry[i]``, reported on the *next* dispatch.
   Missed slots are never replayed as a burst.
3. ``late_by := now - (next[i] - P)``, so ``0 <= late_by < P``.

Invariants: ``next[i]`` is on task i's lattice and, after a call, ``> now``;
from the first dispatch on, served + skipped slots account for every slot.

The due set is found through a heap keyed by ``next``, so a call costs
O(d log n) for d due tasks out of n, never a scan of every task. This module
reads no clock and does no I/O: the caller passes ``now_ns``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

from ._exceptions import ConfigurationError

__all__ = ["Due", "GridTimer", "base_period_ns"]


class Due(NamedTuple):
    """One task due in a ``take_due`` call."""

    task: int
    """Index of the task, in the order the periods were given."""
    skipped: int
    """Whole slots abandoned by this task's previous skip-realign (reported once)."""
    late_by_ns: int
    """``now`` minus the grid point served, ``0 <= late_by_ns < period``."""
    nominal_ns: int
    """The grid point served: the last slot of the task at or before ``now``."""


def base_period_ns(values_ns: Iterable[int]) -> int:
    """The gcd of the given periods and non-zero offsets; 0 for an empty input."""
    return math.gcd(*values_ns)


class GridTimer:
    """Absolute-grid bookkeeping for a fixed set of cyclic tasks.

    ``periods_ns[i]`` and ``offsets_ns[i]`` describe task ``i``. All tasks share
    ``epoch_ns``. See the module docstring for the exact rules.
    """

    __slots__ = ("_carry", "_epoch", "_heap", "_next", "_offsets", "_periods", "_served")

    def __init__(
        self,
        epoch_ns: int,
        periods_ns: Sequence[int],
        offsets_ns: Sequence[int] | None = None,
    ) -> None:
        periods = list(periods_ns)
        offsets = [0] * len(periods) if offsets_ns is None else list(offsets_ns)
        if type(epoch_ns) is not int:
            raise ConfigurationError(f"`epoch_ns` must be an int (got {epoch_ns!r})")
        if len(offsets) != len(periods):
            raise ConfigurationError(
                f"`offsets_ns` must have one entry per period "
                f"(got {len(offsets)} offsets for {len(periods)} periods)"
            )
        for i, (period, offset) in enumerate(zip(periods, offsets, strict=True)):
            if type(period) is not int or period <= 0:
                raise ConfigurationError(
                    f"`periods_ns[{i}]` must be a positive int (got {period!r})"
                )
            if type(offset) is not int or not 0 <= offset < period:
                raise ConfigurationError(
                    f"`offsets_ns[{i}]` must be an int in [0, {period}) (got {offset!r})"
                )
        self._epoch = epoch_ns
        self._periods = periods
        self._offsets = offsets
        self._next = [epoch_ns + o + p for p, o in zip(periods, offsets, strict=True)]
        self._carry = [0] * len(periods)
        self._served = [False] * len(periods)
        self._heap = [(n, i) for i, n in enumerate(self._next)]
        heapq.heapify(self._heap)

    def __len__(self) -> int:
        return len(self._periods)

    def __repr__(self) -> str:
        return (
            f"<GridTimer tasks={len(self._periods)} epoch_ns={self._epoch} "
            f"next_deadline_ns={self.next_deadline_ns()}>"
        )

    @property
    def epoch_ns(self) -> int:
        return self._epoch

    def next_of(self, task: int) -> int:
        """The next unserved slot of ``task``."""
        return self._next[task]

    def next_deadline_ns(self) -> int | None:
        """The earliest next slot of any task; ``None`` for an empty grid."""
        return self._heap[0][0] if self._heap else None

    def next_timeout_ns(self, now_ns: int) -> int | None:
        """Nanoseconds from ``now_ns`` to the next slot (0 if one is due); ``None`` if empty."""
        if not self._heap:
            return None
        return max(0, self._heap[0][0] - now_ns)

    def take_due(self, now_ns: int) -> list[Due]:
        """Every task due at ``now_ns``, once each, in registration order."""
        heap = self._heap
        if not heap or heap[0][0] > now_ns:
            return []
        taken: list[int] = []
        while heap and heap[0][0] <= now_ns:
            taken.append(heapq.heappop(heap)[1])
        if len(taken) > 1:
            taken.sort()
        nexts, periods, carry, served = self._next, self._periods, self._carry, self._served
        due: list[Due] = []
        for i in taken:
            period = periods[i]
            skipped = carry[i]
            carry[i] = 0
            stepped = nexts[i] + period
            if stepped > now_ns:
                nxt = stepped
            else:
                base = self._epoch + self._offsets[i]
                nxt = base + ((now_ns - base) // period + 1) * period
                if served[i]:
                    carry[i] = (nxt - stepped) // period
            served[i] = True
            nexts[i] = nxt
            nominal = nxt - period
            due.append(Due(i, skipped, now_ns - nominal, nominal))
            heapq.heappush(heap, (nxt, i))
        return due
