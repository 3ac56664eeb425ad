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

Changes while running
---------------------
Tasks keep the grid's epoch whenever they join: ``add`` (and ``retime`` to a
new lattice) puts a task on the first slot of its lattice strictly after the
given instant. Such a task starts a new *segment*: as at the start, slots
before its first dispatch are not reported as skipped. ``pause`` takes a task
out of the due set and ``resume`` puts it back at its lattice's first slot
strictly after ``now``; the slots of its lattice in between are *paused*
slots, counted in closed form (``resume`` returns them), never skipped, and
the task's skip accounting goes on as if it had run them (no new segment).
``skip_through(now)`` (a forward clock step on the realtime timebase) moves
every lattice due by ``now`` past it in closed form, the slots passed over
carried as skipped, like a skip-realign's.
``remove``, ``pause`` and ``retime`` return the slots abandoned and not yet
reported (the carry, and any slot at or before ``now`` left unserved), so the
caller can account them: from a task's first dispatch to its end, served +
skipped + paused slots account for every slot of each segment.

Each change costs O(log n): tasks of one lattice are a dict of members, a
lattice left empty is freed and its heap entry dropped lazily when it
surfaces (an entry is live while ``next[j]`` still equals its key), and two
lattices of the same period and offset that reach the same state (same next
slot, nothing carried) are merged when they are next due together.

The upcoming phase
------------------
Most wakes find one lattice due, stepping by one slot. ``upcoming`` says in
advance which, and for which ``now``: ``(start, limit, members, skipped)``
such that for every ``start <= now < limit``, ``take_due_lattices(now)`` would
return exactly ``[(members, skipped, now - start, start)]``. (``start`` is the
earliest next slot, ``limit`` the earlier of that lattice's following slot and
any other lattice's next one; the window is empty when two are due together.)
A change of the task set announces the phase afresh.
``take_upcoming(now)`` then makes the same change as that call, at a fraction
of its cost. A dispatcher can so start the runs first and update the grid
after them, keeping the grid's bookkeeping out of the wake-to-start path.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

from .._exceptions import ConfigurationError

__all__ = ["Due", "GridTimer", "Upcoming", "base_period_ns"]

Upcoming = tuple[int, int, dict[int, None], int]
"""``(start, limit, members, skipped)``: see *The upcoming phase* above."""


class Due(NamedTuple):
    """One task due in a ``take_due`` call."""

    task: int
    """Index of the task: the order the periods were given, then added (never reused)."""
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
    """Absolute-grid bookkeeping for a set of cyclic tasks, changeable at any time.

    ``periods_ns[i]`` and ``offsets_ns[i]`` describe task ``i``; ``add`` gives
    later tasks the next indices. All tasks share ``epoch_ns``. See the module
    docstring for the exact rules.

    Tasks with the same period, offset and state form one *lattice*: they are
    always due together and share ``next``, ``carry`` and served-ness, so the
    heap holds one entry per lattice and a tick with 100 due tasks of one
    period is one heap operation.
    """

    __slots__ = (
        "_alive",
        "_carry",
        "_epoch",
        "_free",
        "_fresh",
        "_heap",
        "_lattice_of",
        "_main",
        "_members",
        "_next",
        "_next_task",
        "_offsets",
        "_paused",
        "_periods",
        "_served",
        "_stale",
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
            _check_lattice(period, offset, f"`periods_ns[{i}]`", f"`offsets_ns[{i}]`")
        self._epoch = epoch_ns
        # per lattice j
        self._members: list[dict[int, None]] = []
        self._periods: list[int] = []
        self._offsets: list[int] = []
        self._next: list[int] = []
        self._carry: list[int] = []
        self._served: list[bool] = []
        self._alive: list[bool] = []
        self._free: list[int] = []  # lattice slots to reuse
        # the lattice a task of (period, offset) joins: served (main) or not yet (fresh)
        self._main: dict[tuple[int, int], int] = {}
        self._fresh: dict[tuple[int, int], int] = {}
        # per task
        self._lattice_of: dict[int, int] = {}
        self._paused: dict[int, _Paused] = {}
        self._next_task = 0
        self._heap: list[tuple[int, int]] = []
        self._stale = 0  # heap entries of freed lattices, dropped when they surface
        self.upcoming: Upcoming | None = None
        """The next phase, if the grid is not empty (see the module docstring)."""
        for period, offset in zip(periods, offsets, strict=True):
            self._join(self._new_task(), period, offset, epoch_ns + offset + period, False)
        self._plan()

    def __len__(self) -> int:
        return len(self._lattice_of) + len(self._paused)

    def __contains__(self, task: object) -> bool:
        return task in self._lattice_of or task in self._paused

    def __repr__(self) -> str:
        return (
            f"<GridTimer tasks={len(self)} lattices={len(self._alive) - len(self._free)} "
            f"epoch_ns={self._epoch} next_deadline_ns={self.next_deadline_ns()}>"
        )

    @property
    def epoch_ns(self) -> int:
        return self._epoch

    def first_slot(self, period_ns: int, offset_ns: int, after_ns: int) -> int:
        """The first slot ``epoch + offset + k*period`` (k >= 1) strictly after ``after_ns``."""
        base = self._epoch + offset_ns
        return base + (max(after_ns - base, 0) // period_ns + 1) * period_ns

    def next_of(self, task: int) -> int:
        """The next unserved slot of ``task`` (for a paused task: its first paused slot)."""
        j = self._lattice_of.get(task)
        if j is None:
            return self._paused_of(task).first
        return self._next[j]

    def is_paused(self, task: int) -> bool:
        return task in self._paused

    def paused_slots(self, task: int, now_ns: int) -> int:
        """The slots a paused task has missed so far (0 if it is not paused)."""
        paused = self._paused.get(task)
        if paused is None:
            return 0
        return paused.count_until(self.first_slot(paused.period, paused.offset, now_ns))

    def next_deadline_ns(self) -> int | None:
        """The earliest next slot of any task; ``None`` for an empty grid."""
        return self._heap[0][0] if self._heap else None

    def next_timeout_ns(self, now_ns: int) -> int | None:
        """Nanoseconds from ``now_ns`` to the next slot (0 if one is due); ``None`` if empty."""
        if not self._heap:
            return None
        return max(0, self._heap[0][0] - now_ns)

    # -- changes of the task set

    def add(self, period_ns: int, offset_ns: int = 0, *, after_ns: int) -> int:
        """Add a task whose first slot is its lattice's first strictly after ``after_ns``.

        Returns its index (the next one; indices are never reused).
        """
        _check_lattice(period_ns, offset_ns, "`period_ns`", "`offset_ns`")
        _check_instant(after_ns)
        task = self._new_task()
        self._join(
            task, period_ns, offset_ns, self.first_slot(period_ns, offset_ns, after_ns), False
        )
        self._plan()
        return task

    def remove(self, task: int, now_ns: int) -> tuple[int, int]:
        """Take ``task`` out for good at ``now_ns``: ``(skipped, paused)`` not yet reported."""
        _check_instant(now_ns)
        paused = self._paused.pop(task, None)
        if paused is not None:
            return 0, paused.count_until(self.first_slot(paused.period, paused.offset, now_ns))
        skipped = self._leave(self._lattice(task), task, now_ns)
        self._compact()
        self._plan()
        return skipped, 0

    def pause(self, task: int, now_ns: int) -> int:
        """Stop serving ``task`` after ``now_ns``; returns the skipped slots not yet reported.

        A no-op (returning 0) for a task already paused.
        """
        _check_instant(now_ns)
        if task in self._paused:
            return 0
        j = self._lattice(task)
        period, offset, served = self._periods[j], self._offsets[j], self._served[j]
        skipped = self._leave(j, task, now_ns)
        self._paused[task] = _Paused(
            period, offset, self.first_slot(period, offset, now_ns), served
        )
        self._compact()
        self._plan()
        return skipped

    def resume(self, task: int, now_ns: int) -> int:
        """Serve ``task`` again from its first slot after ``now_ns``; returns its paused slots.

        A no-op (returning 0) for a task that is not paused.
        """
        _check_instant(now_ns)
        paused = self._paused.get(task)
        if paused is None:
            self._lattice(task)  # a clear error for an unknown task
            return 0
        del self._paused[task]
        first = self.first_slot(paused.period, paused.offset, now_ns)
        self._join(task, paused.period, paused.offset, first, paused.served)
        self._plan()
        return paused.count_until(first)

    def retime(
        self, task: int, period_ns: int, offset_ns: int = 0, *, after_ns: int
    ) -> tuple[int, int]:
        """Move ``task`` to a new lattice from its first slot after ``after_ns`` (a new segment).

        Returns ``(skipped, paused)``: the old lattice's slots not reported yet.
        A paused task stays paused: its pause goes on, counted on the new lattice.
        """
        _check_lattice(period_ns, offset_ns, "`period_ns`", "`offset_ns`")
        _check_instant(after_ns)
        first = self.first_slot(period_ns, offset_ns, after_ns)
        paused = self._paused.get(task)
        if paused is not None:
            count = paused.count_until(self.first_slot(paused.period, paused.offset, after_ns))
            self._paused[task] = _Paused(period_ns, offset_ns, first, False)
            return 0, count
        skipped = self._leave(self._lattice(task), task, after_ns)
        self._join(task, period_ns, offset_ns, first, False)
        self._compact()
        self._plan()
        return skipped, 0

    def _new_task(self) -> int:
        task = self._next_task
        self._next_task += 1
        return task

    def _lattice(self, task: int) -> int:
        j = self._lattice_of.get(task)
        if j is None:
            raise ConfigurationError(f"`task` must be a task of this grid (got {task!r})")
        return j

    def _paused_of(self, task: int) -> _Paused:
        paused = self._paused.get(task)
        if paused is None:
            raise ConfigurationError(f"`task` must be a task of this grid (got {task!r})")
        return paused

    def _join(self, task: int, period: int, offset: int, first: int, served: bool) -> None:
        key = (period, offset)
        joins = self._main if served else self._fresh
        j = joins.get(key)
        if (
            j is not None
            and self._alive[j]
            and self._next[j] == first
            and not self._carry[j]
            and self._served[j] is served
        ):
            members = self._members[j]
            last = next(reversed(members))
            members[task] = None
            if task < last:  # a resumed task: keep the lattice in registration order
                self._members[j] = dict.fromkeys(sorted(members))
        else:
            j = self._free.pop() if self._free else len(self._alive)
            if j == len(self._alive):
                for column in (self._members, self._periods, self._offsets, self._next):
                    column.append(None)  # type: ignore[arg-type]
                self._carry.append(0)
                self._served.append(False)
                self._alive.append(False)
            self._members[j] = {task: None}
            self._periods[j], self._offsets[j], self._next[j] = period, offset, first
            self._carry[j], self._served[j], self._alive[j] = 0, served, True
            heapq.heappush(self._heap, (first, j))
            joins[key] = j
        self._lattice_of[task] = j

    def _leave(self, j: int, task: int, now_ns: int) -> int:
        """Take ``task`` off lattice ``j``; the skipped slots it has not reported yet."""
        del self._lattice_of[task]
        members = self._members[j]
        skipped = 0
        if self._served[j]:
            skipped = self._carry[j]
            nxt = self._next[j]
            if nxt <= now_ns:  # due and not served yet: left unserved
                skipped += (now_ns - nxt) // self._periods[j] + 1
        if len(members) == 1:
            self._kill(j)
        else:
            del members[task]  # in place: callers change the set between passes only
        return skipped

    def _kill(self, j: int) -> None:
        # The heap entry stays until it surfaces (see _plan): removing it is a scan.
        self._alive[j] = False
        self._stale += 1
        self._members[j] = {}
        self._carry[j] = 0
        key = (self._periods[j], self._offsets[j])
        for joins in (self._main, self._fresh):
            if joins.get(key) == j:
                del joins[key]
        self._free.append(j)

    def shrink(self) -> None:
        """Copy the per-task tables: a dict keeps its size after deletions, a copy does not."""
        self._lattice_of = dict(self._lattice_of)
        self._paused = dict(self._paused)
        self._members = [dict(m) for m in self._members]
        self._plan()

    def _compact(self) -> None:
        """Renumber the lattices once most slots are free, so churn leaves nothing behind."""
        free = self._free
        alive_count = len(self._alive) - len(free)
        if len(free) <= 64 or len(free) <= 2 * alive_count:
            return
        live = [j for j, alive in enumerate(self._alive) if alive]
        new_of = {j: k for k, j in enumerate(live)}
        self._members = [self._members[j] for j in live]
        self._periods = [self._periods[j] for j in live]
        self._offsets = [self._offsets[j] for j in live]
        self._next = [self._next[j] for j in live]
        self._carry = [self._carry[j] for j in live]
        self._served = [self._served[j] for j in live]
        self._alive = [True] * len(live)
        self._free = []
        self._lattice_of = {task: new_of[j] for task, j in self._lattice_of.items()}
        self._main = {key: new_of[j] for key, j in self._main.items()}
        self._fresh = {key: new_of[j] for key, j in self._fresh.items()}
        self._heap = [(n, k) for k, n in enumerate(self._next)]
        heapq.heapify(self._heap)
        self._stale = 0

    # -- the dispatcher's calls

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

    def take_due_lattices(self, now_ns: int) -> list[tuple[dict[int, None], int, int, int]]:
        """The due lattices: ``(task indices, skipped, late_by_ns, nominal_ns)`` each.

        The dispatcher's form of ``take_due``: the same rules, one entry per
        lattice instead of one ``Due`` per task. Do not modify the index sets.
        """
        heap = self._heap
        if not heap or heap[0][0] > now_ns:
            return []
        nexts, periods, carry, served = self._next, self._periods, self._carry, self._served
        members, alive = self._members, self._alive
        due = []
        while heap and heap[0][0] <= now_ns:
            key_next, j = heap[0]
            if not alive[j] or nexts[j] != key_next:
                heapq.heappop(heap)  # a freed lattice's (or a merged one's) old entry
                self._stale -= 1
                continue
            period = periods[j]
            skipped = carry[j]
            stepped = key_next + period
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
            if self._merged(j, nxt):
                heapq.heappop(heap)  # its entry goes now, not as a stale one
                self._stale -= 1
            else:
                heapq.heapreplace(heap, (nxt, j))
        self._plan()
        return due

    def _merged(self, j: int, nxt: int) -> bool:
        """Merge lattice ``j`` (just served) into its twin of the same state, if there is one."""
        key = (self._periods[j], self._offsets[j])
        if self._fresh.get(key) == j:
            del self._fresh[key]  # served now: joins go to the main lattice
        k = self._main.get(key)
        if k is None:
            self._main[key] = j
            return False
        if k == j or self._next[k] != nxt or self._carry[k] or self._carry[j]:
            return False
        merged = dict.fromkeys(sorted([*self._members[k], *self._members[j]]))
        for task in self._members[j]:
            self._lattice_of[task] = k
        self._members[k] = merged
        self._kill(j)
        return True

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
        if self._stale:  # keep none on top
            alive, nexts = self._alive, self._next
            while heap and (not alive[heap[0][1]] or nexts[heap[0][1]] != heap[0][0]):
                heapq.heappop(heap)
                self._stale -= 1
        if not heap:
            self.upcoming = None
            return
        start, j = heap[0]
        limit = start + self._periods[j]
        # the second earliest next slot of a binary heap is at index 1 or 2 (a stale
        # entry there only makes the window shorter)
        if len(heap) > 1 and heap[1][0] < limit:
            limit = heap[1][0]
        if len(heap) > 2 and heap[2][0] < limit:
            limit = heap[2][0]
        self.upcoming = (start, limit, self._members[j], self._carry[j])

    def skip_through(self, now_ns: int) -> int:
        """Abandon every slot at or before ``now_ns`` not served yet (a forward clock step).

        Each lattice due by ``now_ns`` moves to its first slot strictly after it; the
        slots passed over go to its carry (reported on its next dispatch, as a
        skip-realign's), except for a lattice not served yet, whose slots before its
        first dispatch never count. Returns the slots skipped, summed over tasks.
        Paused tasks are untouched (their slots are counted as paused at resume).
        """
        _check_instant(now_ns)
        nexts, periods = self._next, self._periods
        skipped = 0
        moved = False
        for j, alive in enumerate(self._alive):
            if not alive or nexts[j] > now_ns:
                continue
            period = periods[j]
            base = self._epoch + self._offsets[j]
            nxt = base + ((now_ns - base) // period + 1) * period
            if self._served[j]:
                count = (nxt - nexts[j]) // period
                self._carry[j] += count
                skipped += count * len(self._members[j])
            nexts[j] = nxt
            moved = True
        if moved:  # a rare event: the heap is rebuilt from the live lattices
            self._heap = [(n, j) for j, n in enumerate(nexts) if self._alive[j]]
            heapq.heapify(self._heap)
            self._stale = 0
            self._plan()
        return skipped

    def take_pending_skips(self) -> list[tuple[int, int]]:
        """``(task, skipped)`` for slots abandoned but not yet reported, and forget them.

        For a final account when no further dispatch will report them.
        """
        pending = [
            (i, carry)
            for j, carry in enumerate(self._carry)
            if carry and self._alive[j]
            for i in self._members[j]
        ]
        self._carry = [0] * len(self._carry)
        self._plan()
        return sorted(pending)


class _Paused(NamedTuple):
    """A paused task: its lattice, its first paused slot, and whether it had run on it."""

    period: int
    offset: int
    first: int
    served: bool

    def count_until(self, first_running: int) -> int:
        """Paused slots, if the task runs again (or ends) from ``first_running``."""
        return max(first_running - self.first, 0) // self.period


def _check_lattice(period: object, offset: object, period_arg: str, offset_arg: str) -> None:
    if type(period) is not int or period <= 0:
        raise ConfigurationError(f"{period_arg} must be a positive int (got {period!r})")
    if type(offset) is not int or not 0 <= offset < period:
        raise ConfigurationError(f"{offset_arg} must be an int in [0, {period}) (got {offset!r})")


def _check_instant(instant: object) -> None:
    if type(instant) is not int:
        raise ConfigurationError(f"an instant must be an int of ns (got {instant!r})")
