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

The parent (``StreamMirror``, on the supervisor's thread) applies each row's
changes to its copy as they arrive; ``stats()`` computes the ``TaskStats``
lazily, on the caller's thread, from the copy plus the row's pending values
(``account_stats``: one definition for both sides), and keeps them until the
next row. A task missing from a row was removed in the child.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

from ._drift import MedianBlocks
from ._histogram import Histogram
from ._stats import LinearFit, TaskStats
from ._telemetry import TAP_EXEC, TAP_JITTER, TAP_LATENESS, TAP_SEGMENT
from ._telemetry_report import account_stats

if TYPE_CHECKING:
    from ._scheduler import Scheduler

__all__ = ["Row", "StreamMirror", "take_row"]

Row = tuple[Any, ...]
"""One task in a stream message: ``(name, counters, state, changes, pending)``.

``counters``: period_ns, segment, cycles, skipped, overruns, faults, paused, last
lateness, fault state, consecutive faults, paused now, the split's six sums (``None``:
not measured). ``state``: ``None``, or the lateness, jitter and exec-time histograms'
``state()``, the fit's and the blocks'. ``changes``: the tap (``None`` with a state).
``pending``: the fit's and the blocks' ``x`` of the first pending lateness value, and
the pending lateness, jitter and exec-time values."""


def take_row(sched: Scheduler, name: str) -> Row | None:
    """One task's row, on the scheduler's loop (``None``: no such task any more)."""
    task = sched._by_name.get(name)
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
    )
    lat = tel._lat
    pending = (tel._fit_index0, tel.cycles - len(lat), lat[:], tel._jit[:], tel._exe[:])
    return name, counters, state, tap, pending


class _Account:
    """A task's account as the parent keeps it (the ``Account`` of ``account_stats``)."""

    __slots__ = (
        "blocks",
        "consecutive_faults",
        "cycles",
        "exec_time",
        "fault_state",
        "faults",
        "fit",
        "is_paused",
        "jitter",
        "last_lateness",
        "lateness",
        "name",
        "overruns",
        "paused",
        "period_ns",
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

    def apply(self, changes: list[tuple[Any, ...]]) -> None:
        """The tap's changes, in order (as the child made them)."""
        for change in changes:
            kind = change[0]
            if kind == TAP_LATENESS:
                _, fit_x0, x0, values = change
                self.lateness.record_many(values)
                self.fit.add_run(fit_x0, values)
                self.blocks.add_run(x0, values)
            elif kind == TAP_EXEC:
                self.exec_time.record_many(change[1])
            elif kind == TAP_JITTER:
                self.jitter.record_many(change[1])
            elif kind == TAP_SEGMENT:
                self.lateness, self.jitter = Histogram(), Histogram()
                self.fit, self.blocks = LinearFit(), MedianBlocks()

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
        ) = counters
        self.split_measured = split is not None
        self.split = split or [0] * 6

    def stats(self, pending: tuple[Any, ...]) -> TaskStats:
        """The task's ``TaskStats``, with the values not in the histograms yet."""
        fit_x0, x0, lat, jit, exe = pending
        view = self
        if lat or jit or exe:
            view = _Account.__new__(_Account)
            for slot in _Account.__slots__:
                setattr(view, slot, getattr(self, slot))
            if lat:
                view.lateness = _with(self.lateness, lat)
                view.fit = LinearFit.from_state(self.fit.state())
                view.fit.add_run(fit_x0, lat)
                view.blocks = self.blocks.copy()
                view.blocks.add_run(x0, lat)
            if jit:
                view.jitter = _with(self.jitter, jit)
            if exe:
                view.exec_time = _with(self.exec_time, exe)
        return account_stats(
            view,
            self.split_measured,
            self.fault_state,
            self.consecutive_faults,
            paused=self.is_paused,
        )


def _with(hist: Histogram, values: list[int]) -> Histogram:
    merged = hist.copy()
    merged.record_many(values)
    return merged


class StreamMirror:
    """The parent's side: the latest statistics of a worker's child (thread-safe).

    ``apply`` (the supervisor's thread) takes a stream message's rows; ``reset`` sets
    complete statistics (the child's first and last, and a new child's); ``stats``
    (any thread) computes them from the rows, once per message.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._accounts: dict[str, _Account] = {}
        self._pending: dict[str, tuple[Any, ...]] = {}
        self._stats: dict[str, TaskStats] | None = {}
        self._ns = 0

    @property
    def ns(self) -> int:
        """When the latest statistics were taken (CLOCK_MONOTONIC ns; 0 before any)."""
        return self._ns

    def reset(self, ns: int, stats: dict[str, TaskStats]) -> None:
        """Complete statistics: the next rows start from a state again (a new child)."""
        with self._lock:
            self._accounts, self._pending = {}, {}
            self._stats, self._ns = stats, ns

    def apply(self, ns: int, rows: list[Row]) -> None:
        """One message's rows (every task of the child's, in its order)."""
        with self._lock:
            accounts: dict[str, _Account] = {}
            pending = {}
            for name, counters, state, changes, values in rows:
                account = self._accounts.get(name) if state is None else _Account(name, state)
                if account is None:  # changes without a state: cannot happen on one pipe
                    continue
                if changes:
                    account.apply(changes)
                account.count(counters)
                accounts[name], pending[name] = account, values
            self._accounts, self._pending = accounts, pending
            self._stats, self._ns = None, ns

    def forget(self, name: str) -> None:
        """A task removed in the child: gone at once, not at the next message."""
        with self._lock:
            self._accounts.pop(name, None)
            if self._stats is not None:
                self._stats.pop(name, None)

    def stats(self) -> dict[str, TaskStats]:
        """The statistics of the latest message (a new dict)."""
        with self._lock:
            if self._stats is None:
                self._stats = {
                    name: account.stats(self._pending[name])
                    for name, account in self._accounts.items()
                }
            return dict(self._stats)
