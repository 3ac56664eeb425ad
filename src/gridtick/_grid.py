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

The upcoming phase
------------------
Most wakes find one lattice due, stepping by one slot. ``upcoming`` says in
advance which, and for which ``now``: ``(start, limit, members, skipped)``
such that for every ``start <= now < limit``, ``take_due_lattices(now)`` would
return exactly ``[(members, skipped, now - start, start)]``. (``start`` is the
earliest next slot, ``limit`` the earlier of that lattice's following slot and
any other lattice's next one; the window is empty when two are due together.)
``take_upcoming(now)`` then makes the same change as that call, at a fraction
of its cost. A dispatcher can so start the runs first and update the grid
after them, keeping the grid's bookkeeping out of the wake-to-start path.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

from ._exceptions import ConfigurationError

__all__ = ["Due", "GridTimer", "Upcoming", "base_period_ns"]

Upcoming = tuple[int, int, list[int], int]
"""``(start, limit, members, skipped)``: see *The upcoming phase* above."""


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

    Tasks with the same period and offset form one *lattice*: they are always due
    together and share ``next``, ``carry`` and served-ness, so the heap holds one
    entry per lattice and a tick with 100 due tasks of one period is one heap
    operation.
    """

    __slots__ = (
        "_carry",
        "_epoch",
        "_heap",
        "_lattice_of",
        "_members",
        "_next",
        "_offsets",
        "_periods",
        "_served",
        "_task_count",
        "upcoming",
    )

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
        lattices: dict[tuple[int, int], int] = {}
        self._members: list[list[int]] = []
        self._periods: list[int] = []
        self._offsets: list[int] = []
        self._lattice_of: list[int] = []
        for i, key in enumerate(zip(periods, offsets, strict=True)):
            lattice = lattices.get(key)
            if lattice is None:
                lattice = lattices[key] = len(self._members)
                self._members.append([])
                self._periods.append(key[0])
                self._offsets.append(key[1])
            self._members[lattice].append(i)
            self._lattice_of.append(lattice)
        self._epoch = epoch_ns
        self._task_count = len(periods)
        self._next = [epoch_ns + o + p for p, o in zip(self._periods, self._offsets, strict=True)]
        self._carry = [0] * len(self._members)
        self._served = [False] * len(self._members)
        self._heap = [(n, j) for j, n in enumerate(self._next)]
        heapq.heapify(self._heap)
        self.upcoming: Upcoming | None = None
        """The next phase, if the grid is not empty (see the module docstring)."""
        self._plan()

    def __len__(self) -> int:
        return self._task_count

    def __repr__(self) -> str:
        return (
            f"<GridTimer tasks={self._task_count} lattices={len(self._members)} "
            f"epoch_ns={self._epoch} next_deadline_ns={self.next_deadline_ns()}>"
        )

    @property
    def epoch_ns(self) -> int:
        return self._epoch

    def next_of(self, task: int) -> int:
        """The next unserved slot of ``task``."""
        return self._next[self._lattice_of[task]]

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
        due = [
            Due(i, skipped, late_by, nominal)
            for members, skipped, late_by, nominal in self.take_due_lattices(now_ns)
            for i in members
        ]
        if len(due) > 1:
            due.sort()
        return due

    def take_due_lattices(self, now_ns: int) -> list[tuple[list[int], int, int, int]]:
        """The due lattices: ``(task indices, skipped, late_by_ns, nominal_ns)`` each.

        The dispatcher's form of ``take_due``: the same rules, one entry per
        lattice instead of one ``Due`` per task. Do not modify the index lists.
        """
        heap = self._heap
        if not heap or heap[0][0] > now_ns:
            return []
        nexts, periods, carry, served = self._next, self._periods, self._carry, self._served
        members = self._members
        due = []
        while heap[0][0] <= now_ns:
            j = heap[0][1]
            period = periods[j]
            skipped = carry[j]
            stepped = nexts[j] + period
            if stepped > now_ns:
                nxt = stepped
                carry[j] = 0
            else:
                base = self._epoch + self._offsets[j]
                nxt = base + ((now_ns - base) // period + 1) * period
                carry[j] = (nxt - stepped) // period if served[j] else 0
            served[j] = True
            nexts[j] = nxt
            nominal = nxt - period
            due.append((members[j], skipped, now_ns - nominal, nominal))
            heapq.heapreplace(heap, (nxt, j))
        self._plan()
        return due

    def take_upcoming(self, now_ns: int) -> None:
        """What ``take_due_lattices(now_ns)`` does, for ``now_ns`` in the upcoming window.

        The caller checks ``start <= now_ns < limit`` first; nothing is checked here.
        """
        heap = self._heap
        start, j = heap[0]
        nxt = start + self._periods[j]
        self._next[j] = nxt
        self._carry[j] = 0
        self._served[j] = True
        heapq.heapreplace(heap, (nxt, j))
        self._plan()

    def _plan(self) -> None:
        heap = self._heap
        if not heap:
            return
        start, j = heap[0]
        limit = start + self._periods[j]
        # the second earliest next slot of a binary heap is at index 1 or 2
        if len(heap) > 1 and heap[1][0] < limit:
            limit = heap[1][0]
        if len(heap) > 2 and heap[2][0] < limit:
            limit = heap[2][0]
        self.upcoming = (start, limit, self._members[j], self._carry[j])

    def take_pending_skips(self) -> list[tuple[int, int]]:
        """``(task, skipped)`` for slots abandoned but not yet reported, and forget them.

        For a final account when no further dispatch will report them.
        """
        pending = [
            (i, carry) for j, carry in enumerate(self._carry) if carry for i in self._members[j]
        ]
        self._carry = [0] * len(self._carry)
        self._plan()
        return sorted(pending)
