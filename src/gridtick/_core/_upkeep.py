"""Off the hot path: telemetry folding, window summaries, log flushing.

``Background`` owns the work that must never sit inside a phase, and its queue:
buffered wakes and full telemetry buffers are folded a bounded piece at a time, where
a piece fits before the next slot; window summaries are taken in slices between
ticks; deferred log events are flushed in idle time; work started too close to a slot
(live changes too) is held until the next wake has started its runs
(``yield_to_grid``). It is given the dispatch pass, whose grids say how much room
there is before the next slot (``Dispatcher._idle_ns``).

Why pieces, as measured on the reference VM (a Worker under FIFO 50 beside a
loaded aiohttp service, traced; ``docs/benchmarks.md``, "Under load"): one
fold used to put the 256 buffered wakes into the three wake histograms at
once (0.36-0.60 ms at a run's median, 1.5 ms at worst) and ran past the next
expiry 11 times in ten runs. A piece now handles 32 wakes, 256 journal ticks,
32 spins or 256 runs or values of one task (``TaskTelemetry.fold_piece``); one
goes per loop pass while ``Dispatcher._idle_ns`` leaves a fold budget (so never
with a tick overdue), else it is held by ``yield_to_grid`` until the next wake
has started its runs, and that wake's piece goes whatever the room, so folding
keeps pace. Traced: pieces p50 89 us, p99 664 us. The account is the same
however the values are batched.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from .._modes import SchedulerState

if TYPE_CHECKING:
    from .._record._telemetry import TaskTelemetry
    from .._wake._realtime import GcIdle
    from ._dispatch import Dispatcher

__all__ = ["Background", "loop_callback"]

_Method = TypeVar("_Method", bound=Callable[..., None])

_JOURNAL_KEEP = 1024
"""Ticks of the wake journal kept for tasks that have not taken their runs' parts yet."""
_WAKE_PIECE = 32
"""Wakes one background piece puts into the wake histograms (three series) at most."""
_TRIM_PIECE = 256
"""Ticks one background piece drops from the wake journal at most."""


def loop_callback(method: _Method) -> _Method:
    """Guard a method the event loop calls: a dispatcher error fails the scheduler loudly.

    Task errors never get here (they are recorded as faults); this catches bugs
    and broken injected clocks, which would otherwise be printed once by the
    loop and leave a barrier open forever.
    """

    @functools.wraps(method)
    def guarded(self: Any, *args: Any) -> None:
        try:
            method(self, *args)
        except Exception as exc:
            self._fail(exc)

    return guarded  # type: ignore[return-value]


class Background:
    """The scheduler's background work and its queue (see the module docstring)."""

    def __init__(self, dispatch: Dispatcher, gc_idle: GcIdle | None) -> None:
        self._dispatch = dispatch
        self.gc_idle = gc_idle  # gc="idle": young collections when the loop is idle
        self.to_fold: collections.deque[TaskTelemetry] = collections.deque()
        self.scheduled = False  # a call of fold is on its way
        self.budget_ns = 250_000  # a fold piece's room: a quarter of the base period
        self.postponed: list[tuple[Callable[..., None], tuple[Any, ...]]] = []

    def _fail(self, exc: BaseException) -> None:  # the guard of loop_callback
        self._dispatch._fail(exc)

    def fold_soon(self, telemetry: TaskTelemetry) -> None:
        d = self._dispatch
        # Full buffers are folded after a phase, a bounded piece at a time, so folding
        # never sits inside a phase and never piles up into one long stall.
        if telemetry not in self.to_fold:
            self.to_fold.append(telemetry)
        if not self.scheduled:
            self.scheduled = True
            d._call_soon(self.fold)

    @loop_callback
    def fold(self, when: str = "soon") -> None:
        """Background folding: one bounded piece per loop pass, started only with room.

        A piece (``_fold_piece``) handles a bounded number of values, so it costs a
        fraction of a fold budget, and the next one goes at the loop's next pass (other
        callbacks get their turn in between). A piece starts only while the next grid
        slot is at least a fold budget away: the room is the scheduler's own
        (``_idle_ns``), so a piece never starts with a tick overdue either. Without room
        the fold is held as any background work is (``yield_to_grid``) until the next
        wake has started its runs; that wake's piece goes whatever the room, so folding
        keeps pace with a task set that leaves little of it.
        """
        d = self._dispatch
        if when == "soon" and self.yield_to_grid(self.fold, ("wake",)):
            return  # still scheduled: the wake hands it back
        if self.fold_piece():
            d._call_soon(self.fold)  # still scheduled: the next piece, if any
            return
        self.scheduled = False
        gc_idle = self.gc_idle
        if gc_idle is not None and gc_idle.due() and d._idle_ns() >= self.budget_ns:
            gc_idle.collect()

    def fold_piece(self) -> bool:
        """One bounded piece of the background fold; False if none was due.

        The buffered wakes first (a piece's worth or more), then the journal's trim (if
        it can drop ticks), the precision wake's spins and the tasks' telemetry
        (``TaskTelemetry.fold_piece``), each task in turn until it has no piece's worth
        left. Less than a piece waits for more (a query folds it all).
        """
        d = self._dispatch
        if len(d._wakes.late) >= _WAKE_PIECE:
            d._wakes.fold(_WAKE_PIECE)
        elif len(d._wakes.journal) > 2 * _JOURNAL_KEEP and self.trim_journal():
            pass  # (a trim that dropped nothing queued the tasks that hold it back)
        elif d._lead is not None and len(d._lead.spins) >= _WAKE_PIECE:
            d._lead.fold(_WAKE_PIECE)
        elif self.to_fold:
            telemetry = self.to_fold.popleft()
            if telemetry.fold_piece():  # more of it: in turn, after the others
                self.to_fold.append(telemetry)
        else:
            return False
        return True

    def trim_journal(self) -> bool:
        """Keep the journal short: ticks every task has taken its runs' parts of go.

        A task that lags (a slow one: its runs wait in its buffer for long) is folded
        soon, in bounded pieces; its ticks stay until then. At most ``_TRIM_PIECE``
        ticks go at a time (freeing them is what costs); whether any went.
        """
        d = self._dispatch
        journal = d._wakes.journal
        horizon = journal.order[-_JOURNAL_KEEP]
        keep_from = horizon
        for task in d._tasks.tasks():
            oldest = task.telemetry.split_oldest()
            if oldest is not None and oldest < horizon:
                keep_from = min(keep_from, oldest)
                if task.telemetry not in self.to_fold:
                    self.fold_soon(task.telemetry)
        before = len(journal)
        journal.trim(min(keep_from, journal.order[min(_TRIM_PIECE, before - 1)]))
        return len(journal) < before

    def yield_to_grid(self, job: Callable[..., None], args: tuple[Any, ...]) -> bool:
        """Hold background work that would run into the next grid slot: True if held.

        Deferred live changes, log flushes and the background fold are loop work the
        grid does not wait for. Started too close to a slot (less than a fold budget
        before it, or after it was due: the loop is late), they would delay its runs,
        so they wait until the master timer's next wake has started them (``_on_wake``
        hands them back, as does a phase started after an overrun, ``_resume_group``:
        back-to-back phases leave few timer wakes; they then run whatever the time).
        Held jobs keep their order: while any is held, the next one queues behind it.
        """
        d = self._dispatch
        postponed = self.postponed
        if postponed or (d._state is SchedulerState.RUNNING and d._idle_ns() < self.budget_ns):
            postponed.append((job, args))
            return True
        return False

    @loop_callback
    def run_postponed(self) -> None:
        """Run the background work held by ``yield_to_grid``, in order."""
        jobs, self.postponed = self.postponed, []
        for job, args in jobs:
            job(*args)

    @loop_callback
    def flush_log(self, when: str = "soon") -> None:
        """Write the queued log events: background work that yields to the grid.

        As changes do (see ``LiveSet._apply_changes``): held while the next slot is
        near, then one event after the other while it is not (at least one after a
        wake); at stop, all of them.
        """
        d = self._dispatch
        if d._state is not SchedulerState.RUNNING:
            d._events.flush()
            return
        if when == "soon" and self.yield_to_grid(self.flush_log, ("wake",)):
            return
        budget = self.budget_ns
        if d._events.flush_while(lambda: d._idle_ns() >= budget):
            self.postponed.append((self.flush_log, ("wake",)))  # the rest, after the wake

    @loop_callback
    def flush_windows(self) -> None:
        d = self._dispatch
        # At stop: every window summary that is left, at once.
        if d._epoch_ns is not None:
            d._events.flush_windows(t.telemetry for t in list(d._tasks.by_name.values()))

    @loop_callback
    def flush_windows_soon(self, when: str = "soon") -> None:
        """Log the window summaries that are due: background work that yields to the grid.

        A summary folds what the task has buffered and computes the window's figures:
        with a second of a 1 kHz task's runs buffered that took 1.6-4.5 ms at once on a
        slow VM. So the buffered runs are folded first, a bounded piece per step
        (``TaskTelemetry.window_piece``), and the summary itself, its figures alone
        (~0.5 ms there), is one more step. As log
        flushes do: held while the next slot is near, then after a wake the first step
        at once and each further one while the room before the next slot holds the last
        step's and the last summary's cost (at least a fold budget); the rest after the
        next wake. No step runs through a tick that had room for it.

        A loop that never has that room (100 tasks due every 20 ms on a loaded host:
        one step per wake, three steps per task, so a 0.5 s window took 6 s to write and
        the next one spanned as long) catches up: while the window being summarized
        ended more than a window length ago, steps go on without room until this call
        has spent a fold budget, so the windows keep their cadence at the cost of at
        most a fold budget (and one step) of delay per wake.
        """
        d = self._dispatch
        if d._state is not SchedulerState.RUNNING:
            return  # the final account at stop does what is left
        if when == "soon" and self.yield_to_grid(self.flush_windows_soon, ("wake",)):
            return
        budget, tnow, idle, events = self.budget_ns, d._telemetry_now, d._idle_ns, d._events
        began = last = tnow()

        def room() -> bool:  # asked after each step: the next one's estimated cost
            nonlocal last
            now = tnow()
            cost, last = now - last, now
            if idle() >= max(budget, cost, events.summary_ns):
                return True
            return now - began < budget and events.window_overdue(now)  # catching up

        telemetries = [t.telemetry for t in list(d._tasks.by_name.values())]
        if events.flush_windows_while(telemetries, room, _folded):
            self.postponed.append((self.flush_windows_soon, ("wake",)))


def _folded(telemetry: TaskTelemetry) -> bool:
    """Whether a task's window summary has nothing left to fold; else a piece is folded now."""
    return not telemetry.window_piece()
