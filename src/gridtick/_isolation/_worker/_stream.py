"""A Worker's statistics stream: the child sends what changed, the parent keeps the account.

Theory of operation
-------------------
``worker.stats()`` is meant to be fresh within ~100 ms, and the stream must cost
the child at most 1 % of a core. Sending the child's ``TaskStats`` does not fit
both on a slow moment: they are computed from the whole account (the buffered
runs folded into the histograms, three summaries over hundreds of buckets, the
drift interval's robust fit), 1-3 ms of CPU per 1 kHz task on this project's
reference VM, so the stream stretched to one snapshot every ~270 ms.

So the child sends the account's changes instead, and the parent computes the
statistics from its own copy of the account:

* The first time a task is taken (``take_row``), or when its telemetry is new
  (a task re-added under the same name), the row carries the account's state:
  each histogram's bucket counts, sum, min and max, the drift fit's
  accumulators and the drift blocks. The telemetry's ``tap`` is set then.
* From then on the tap lists every change the telemetry makes to those, in
  order, as it makes them (``TaskTelemetry._fill_*``, ``new_segment``): the
  values put into each histogram, with the fit's and the blocks' ``x``. A row
  hands the tap over (no copy) and sets a fresh one. A tap nobody takes for
  long is dropped (``_TAP_MAX``), and the next row carries the state again.
* Every row also carries the counters (small ints) and copies of the values
  accounted but not in the histograms yet (the background fold puts them in
  pieces of 256), so that what the parent reports is exact up to the row, as
  ``sched.stats()`` would have been at that instant. The buffered runs are
  replayed and split first (C-level maps): the child does not fold for the
  stream, its background fold goes on as without one.

The parent (``StreamMirror``, on the supervisor's thread) keeps one account per
task holding every value the rows showed, pending ones included (``_Account``: a
value is taken once, at its place in the series), so that it needs no copy to be
exact. It takes the messages in when statistics are asked for (or once a few
dozen wait), and ``stats()`` computes the ``TaskStats`` from it, on the caller's
thread (``account_stats``: one definition for both sides), and keeps them until
the next message. A task missing from a message was removed in the child.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import TYPE_CHECKING, Any

from ..._record._drift import MedianBlocks
from ..._record._histogram import Histogram
from ..._record._reports import account_stats
from ..._record._stats import LinearFit, TaskStats
from ..._record._telemetry import TAP_EXEC, TAP_JITTER, TAP_LATENESS, TAP_SEGMENT

if TYPE_CHECKING:
    from ..._scheduler import Scheduler

__all__ = ["Row", "StreamMirror", "take_row"]

Row = tuple[Any, ...]
"""One task in a stream message: ``(name, counters, state, changes, pending)``.

``counters``: period_ns, segment, cycles, skipped, overruns, faults, paused, last
lateness, fault state, consecutive faults, paused now, the split's six sums (``None``:
not measured), a "one" task's ``(owner, standby slots, handover slots)`` (``None`` for
others). ``state``: ``None``, or the lateness, jitter and exec-time histograms'
``state()``, the fit's and the blocks'. ``changes``: the tap (``None`` with a state).
``pending``: the fit's and the blocks' ``x`` of the first pending lateness value, and
the pending lateness, jitter and exec-time values."""


def take_row(sched: Scheduler, name: str) -> Row | None:
    """One task's row, on the scheduler's loop (``None``: no such task any more)."""
    task = sched._tasks.by_name.get(name)
    if task is None:
        return None
    tel = task.telemetry
    tel.replay_buffered()
    if tel._journaled():
        tel._split()
    tap = tel.tap
    state = None
    if tap is None:
        state = (
            tel.lateness.state(),
            tel.jitter.state(),
            tel.exec_time.state(),
            tel.fit.state(),
            tel.blocks.state(),
        )
    tel.tap = []
    measured = tel.journal is not None and tel.period_ns
    counters = (
        tel.period_ns,
        tel.segment,
        tel.cycles,
        tel.skipped + task.pending_skips,
        tel.overruns,
        tel.faults,
        tel.paused + sched._paused_now(task),
        tel.last_lateness,
        task.fault_state or "ok",
        task.consecutive_faults,
        task.paused,
        tel.split[:] if measured else None,
        None if task.replica is None else sched._replica_counts(task),
    )
    lat = tel._lat
    pending = (tel._fit_index0, tel.cycles - len(lat), lat[:], tel._jit[:], tel._exe[:])
    return name, counters, state, tap, pending


_LAT, _JIT, _EXE = range(3)


class _Account:
    """A task's account as the parent keeps it (the ``Account`` of ``account_stats``).

    Its histograms, fit and blocks hold every value the rows showed, whether the child
    had put it in its own yet or not: a series' values are the ones put in, then the
    pending ones, in order, and neither changes once accounted. So the parent takes
    each value once, at its position in the series, the first time a row shows it
    (pending in one row, and among the changes of a later one: taken the first time).
    Positions: the fit's ``x`` for the lateness (the segment's run index), a count of
    the values put in for the other two (``filled``).
    """

    __slots__ = (
        "blocks",
        "consecutive_faults",
        "cycles",
        "exec_time",
        "fault_state",
        "faults",
        "filled",
        "fit",
        "is_paused",
        "jitter",
        "last_lateness",
        "lateness",
        "name",
        "overruns",
        "paused",
        "period_ns",
        "replica",
        "seen",
        "segment",
        "skipped",
        "split",
        "split_measured",
    )

    def __init__(self, name: str, state: tuple[Any, ...]) -> None:
        self.name = name
        lat, jit, exe, fit, blocks = state
        self.lateness = Histogram.from_state(lat)
        self.jitter = Histogram.from_state(jit)
        self.exec_time = Histogram.from_state(exe)
        self.fit = LinearFit.from_state(fit)
        self.blocks = MedianBlocks.from_state(blocks)
        self.filled = [0, self.jitter.count, self.exec_time.count]  # lateness: by its x
        self.seen = [self.fit.count, *self.filled[1:]]

    def take(self, changes: list[tuple[Any, ...]] | None, pending: tuple[Any, ...]) -> None:
        """A row's changes (the tap's, in order), then its pending values."""
        filled = self.filled
        for change in changes or ():
            kind = change[0]
            if kind == TAP_LATENESS:
                _, fit_x0, x0, values = change
                self._series(_LAT, fit_x0, values, x0)
            elif kind in (TAP_EXEC, TAP_JITTER):
                series = _EXE if kind == TAP_EXEC else _JIT
                values = change[1]
                self._series(series, filled[series], values)
                filled[series] += len(values)
            elif kind == TAP_SEGMENT:
                self.lateness, self.jitter = Histogram(), Histogram()
                self.fit, self.blocks = LinearFit(), MedianBlocks()
                self.seen[_LAT] = self.seen[_JIT] = filled[_JIT] = 0
        fit_x0, x0, lat, jit, exe = pending
        self._series(_LAT, fit_x0, lat, x0)
        self._series(_JIT, filled[_JIT], jit)
        self._series(_EXE, filled[_EXE], exe)

    def _series(self, series: int, start: int, values: list[int], x0: int = 0) -> None:
        """``values`` at positions ``start...`` of a series: those not taken yet, taken."""
        seen = self.seen[series]
        skip = seen - start
        if skip >= len(values):
            return
        if skip < 0:
            raise ValueError(f"statistics stream out of step: values {start}.. after {seen}")
        new = values[skip:] if skip else values
        self.seen[series] = start + len(values)
        if series == _LAT:
            self.lateness.record_many(new)
            self.fit.add_run(seen, new)
            self.blocks.add_run(x0 + skip, new)
        else:
            (self.jitter if series == _JIT else self.exec_time).record_many(new)

    def count(self, counters: tuple[Any, ...]) -> None:
        (
            self.period_ns,
            self.segment,
            self.cycles,
            self.skipped,
            self.overruns,
            self.faults,
            self.paused,
            self.last_lateness,
            self.fault_state,
            self.consecutive_faults,
            self.is_paused,
            split,
            self.replica,
        ) = counters
        self.split_measured = split is not None
        self.split = split or [0] * 6

    def stats(self) -> TaskStats:
        """The task's ``TaskStats``."""
        stats = account_stats(
            self,
            self.split_measured,
            self.fault_state,
            self.consecutive_faults,
            paused=self.is_paused,
        )
        if self.replica is not None:  # a "one" task's (owner, standby, handover)
            owner, standby, handover = self.replica
            stats = dataclasses.replace(
                stats, owner=owner, standby_slots=standby, handover_slots=handover
            )
        return stats


class StreamMirror:
    """The parent's side: the latest statistics of a worker's child (thread-safe).

    ``apply`` (the supervisor's thread) takes a stream message's rows; ``reset`` sets
    complete statistics (the child's first and last, and a new child's); ``stats``
    (any thread) computes them from the rows, once per message.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._accounts: dict[str, _Account] = {}
        self._queued: list[list[Row]] = []  # messages not taken into the accounts yet
        self._stats: dict[str, TaskStats] | None = {}
        self._ns = 0

    @property
    def ns(self) -> int:
        """When the latest statistics were taken (CLOCK_MONOTONIC ns; 0 before any)."""
        return self._ns

    def reset(self, ns: int, stats: dict[str, TaskStats]) -> None:
        """Complete statistics: the next rows start from a state again (a new child)."""
        with self._lock:
            self._accounts, self._queued = {}, []
            self._stats, self._ns = stats, ns

    def apply(self, ns: int, rows: list[Row]) -> None:
        """One message's rows (every task of the child's, in its order).

        Queued: taken into the accounts when statistics are asked for (a worker whose
        statistics nobody reads costs the parent nothing more), or once ``_QUEUED``
        messages wait (memory stays bounded).
        """
        with self._lock:
            self._queued.append(rows)
            self._stats, self._ns = None, ns
            if len(self._queued) >= _QUEUED:
                self._take_queued()

    def _take_queued(self) -> None:
        accounts = self._accounts
        for rows in self._queued:
            taken: dict[str, _Account] = {}
            for name, counters, state, changes, pending in rows:
                account = accounts.get(name) if state is None else _Account(name, state)
                if account is None:  # changes without a state: cannot happen on one pipe
                    continue
                account.take(changes, pending)
                account.count(counters)
                taken[name] = account
            accounts = taken
        self._accounts, self._queued = accounts, []

    def forget(self, name: str) -> None:
        """A task removed in the child: gone at once, not at the next message."""
        with self._lock:
            self._take_queued()
            self._accounts.pop(name, None)
            if self._stats is not None:
                self._stats.pop(name, None)

    def stats(self) -> dict[str, TaskStats]:
        """The statistics of the latest message (a new dict)."""
        with self._lock:
            if self._stats is None:
                self._take_queued()
                self._stats = {name: a.stats() for name, a in self._accounts.items()}
            return dict(self._stats)


_QUEUED = 32
"""Messages a ``StreamMirror`` queues at most before it takes them (~3 s at 100 ms)."""
