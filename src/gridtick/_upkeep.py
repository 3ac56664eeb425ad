"""Off the hot path: telemetry folding, window summaries, log flushing, stall reports.

The lowest layer of the scheduler (``Upkeep`` → ``Dispatcher`` → ``TaskSet`` →
``Scheduler``, one file each). It declares the state every layer shares and
does the work that must never sit inside a phase: buffered wakes and full
telemetry buffers are folded a bounded piece at a time, where a piece fits
before the next slot; window summaries are taken in slices between ticks, and
deferred log events are flushed in idle time.

Why pieces, as measured on the reference VM (a Worker under FIFO 50 beside a
loaded aiohttp service, traced; ``docs/benchmarks.md``, "Under load"): one
``_fold`` used to put the 256 buffered wakes into the three wake histograms at
once (``_fold_wakes``, 0.36-0.60 ms at a run's median, 1.5 ms at worst) and ran
past the next expiry 11 times in ten runs. A piece now handles 32 wakes, 256
journal ticks, 32 spins or 256 runs or values of one task
(``TaskTelemetry.fold_piece``); one goes per loop pass while ``_idle_ns`` leaves
a fold budget (so never with a tick overdue), else it is held by
``_yield_to_grid`` until the next wake has started its runs, and that wake's
piece goes whatever the room, so folding keeps pace. Traced: pieces p50 89 us,
p99 664 us. The account is the same however the values are batched.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

from ._congestion import SelectProbe, WakeJournal, split_wake
from ._eager import StandIn
from ._exceptions import TaskFailedError
from ._histogram import Histogram
from ._log import FOREVER, EventLog
from ._modes import SchedulerState
from ._realtime import GcIdle, RealtimeSettings
from ._records import CycleRecord
from ._telemetry import TaskTelemetry
from ._timer import MasterTimer

if TYPE_CHECKING:
    from ._dispatch import Group
    from ._modes import DispatchMode
    from ._precision import LeadState
    from ._replica.placement import Placement
    from ._task import Task

__all__ = ["Upkeep", "loop_callback"]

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
    def guarded(self: Upkeep, *args: Any) -> None:
        try:
            method(self, *args)
        except Exception as exc:
            self._fail(exc)

    return guarded  # type: ignore[return-value]


class Upkeep:
    """The scheduler's shared state, and its background work (see the module docstring)."""

    # The state, set by Scheduler.__init__ (one object, one place that builds it).
    name: str
    _mode: DispatchMode
    _now: Callable[[], int]
    _tnow: Callable[[], int]
    _spin: Callable[[int, int], tuple[int, int]]  # (target, now) -> (now, preempted gaps)
    _spin_to: int  # the grid point the first phase of a precision wake spins to (0: none)
    _spun: tuple[int, int]  # what that spin returned, (now, preempted gaps)
    _one_clock: bool
    _window_ns: int
    _stop_timeout: float
    _stall_ns: int
    _realtime: RealtimeSettings
    _gc_idle: GcIdle | None
    _align: bool
    _on_cycle: Callable[[CycleRecord], object] | None
    _log_cycles: bool
    _timer_factory: Callable[[], MasterTimer] | None
    _relative_factory: Callable[[asyncio.AbstractEventLoop], Any]
    _events: EventLog
    _state: SchedulerState
    _by_name: dict[str, Task]
    _kind_of: dict[int, tuple[str, int]]  # id(fn) -> (kind, tasks with that fn)
    _groups: dict[str, Group]
    _grid_groups: list[Group]
    _loop: Any
    _timer: MasterTimer | None
    _drain: Callable[[], int]
    _relative: Any
    _legacy_handles: dict[Task, Any]
    _stopped: asyncio.Future[None] | None
    _started: asyncio.Future[None] | None
    _run_task: asyncio.Task[None] | None
    _stop_reason: str
    _epoch_ns: int | None
    _base_ns: int
    _end_ns: int
    _event_wake_scheduled: bool
    _queued_threadsafe: set[str]
    _threadsafe_lock: threading.Lock
    _want_records: bool
    _failure: TaskFailedError | None
    _ticks: int  # master timer expirations since it was armed
    _tick_origin_ns: int  # its arming: expiry k (from 1) is due at origin + k * base
    _stalls: int
    _host_stalls: int  # stalls whose wake was mostly the host's (see _loop_stalled)
    _to_fold: collections.deque[TaskTelemetry]
    _fold_scheduled: bool
    _fold_budget_ns: int
    _postponed: list[tuple[Callable[..., None], tuple[Any, ...]]]  # see _yield_to_grid
    _stand_in: StandIn
    # wakes (see _congestion): buffered lateness and host part, folded off the hot path
    _probe: SelectProbe | None
    _journal: WakeJournal  # every tick's split, for the tasks' runs
    _wake_late: list[int]
    _wake_host: list[int]
    _wake_loop: list[int]  # with a lead: the loop part, measured against the armed time
    _lead: LeadState | None
    _wake_hists: tuple[Histogram, Histogram, Histogram]  # lateness, host, loop
    _congested: int
    _congestion_ns: int
    # replicas (see _replica.placement): the lease's end while "one" tasks run, else FOREVER
    _lease_until: int
    _replica: Placement | None

    # Provided by the layers above.
    def stop(self) -> None:
        raise NotImplementedError

    def _fail(self, exc: BaseException) -> None:
        raise NotImplementedError

    def _close_wakes(self) -> None:
        raise NotImplementedError

    def _last_tick_ns(self) -> int:
        """When the latest master-timer expiry was due."""
        return self._tick_origin_ns + self._ticks * self._base_ns

    def _fold_wakes(self, limit: int | None = None) -> None:
        """Move the buffered wakes into their histograms (the oldest ``limit`` of them)."""
        late, host, loop = self._wake_late, self._wake_host, self._wake_loop
        if not late:
            return
        if limit is None or len(late) <= limit:
            self._wake_late, self._wake_host, self._wake_loop = [], [], []
        else:  # host and loop are as long as late, or empty (not measured): one cut
            late, self._wake_late = late[:limit], late[limit:]
            host, self._wake_host = host[:limit], host[limit:]
            loop, self._wake_loop = loop[:limit], loop[limit:]
        lateness, host_hist, loop_hist = self._wake_hists
        lateness.record_many(late)
        if host:
            host_hist.record_many(host)
            loop_hist.record_many(loop or [a - b for a, b in zip(late, host, strict=True)])

    def _journal_merged(
        self, first_ns: int, expirations: int, now: int, probe: SelectProbe
    ) -> None:
        # A wake that drained merged ticks: each is split against its own expiry.
        base, journal = self._base_ns, self._journal
        for k in range(expirations):
            expiry = first_ns + k * base
            late = now - expiry
            host = split_wake(late, expiry, probe.call_ns, probe.return_ns)
            journal.add(expiry, host, late - host)

    def _trim_journal(self) -> bool:
        """Keep the journal short: ticks every task has taken its runs' parts of go.

        A task that lags (a slow one: its runs wait in its buffer for long) is folded
        soon, in bounded pieces; its ticks stay until then. At most ``_TRIM_PIECE``
        ticks go at a time (freeing them is what costs); whether any went.
        """
        journal = self._journal
        horizon = journal.order[-_JOURNAL_KEEP]
        keep_from = horizon
        for task in self._task_list():
            oldest = task.telemetry.split_oldest()
            if oldest is not None and oldest < horizon:
                keep_from = min(keep_from, oldest)
                if task.telemetry not in self._to_fold:
                    self._fold_soon(task.telemetry)
        before = len(journal)
        journal.trim(min(keep_from, journal.order[min(_TRIM_PIECE, before - 1)]))
        return len(journal) < before

    def _task_list(self) -> list[Task]:
        raise NotImplementedError

    def _loop_congested(self, late: int, host: int) -> None:
        self._congested += 1
        self._events.loop_congested(late - host, host, self._congested)

    def _wake_split_measured(self) -> bool:
        """Whether wakes are (or were, before the stop removed the probe) split."""
        return self._probe is not None or bool(self._wake_host) or self._wake_hists[1].count > 0

    def _measured_host_stalls(self) -> int | None:
        """The stalls the host owed, or ``None`` where wakes are not split."""
        return self._host_stalls if self._wake_split_measured() else None

    def _loop_stalled(self, expirations: int, now: int, armed_early_ns: int = 0) -> None:
        """Count and log a stalled wake, and say whose it was where the split is measured.

        The first tick of this wake was due at ``first``; the wake came ``now - first``
        after it. Its host part is the timer's expiry (``armed_early_ns`` before the
        tick with a precision wake) to the selector's return, as for any wake (see
        ``_congestion``); the stall is the host's when that part is at least half of it
        (the process slept through the expiry), else the loop's (it was busy).
        """
        first = self._tick_origin_ns + (self._ticks - expirations + 1) * self._base_ns
        blocked = now - first
        self._stalls += 1
        probe = self._probe
        parts = None
        if probe is not None and blocked >= 0:
            expiry = first - armed_early_ns
            host = split_wake(now - expiry, expiry, probe.call_ns, probe.return_ns)
            parts = (host, now - expiry - host)
            if host >= parts[1]:
                self._host_stalls += 1
        self._events.loop_stalled(blocked, expirations - 1, self._stalls, parts)

    def _emit(self, record: CycleRecord) -> None:
        if self._log_cycles:
            fields = record._asdict()
            if self._replica is not None:  # a "one" task's run carries its fence
                task = self._by_name.get(record.task)
                if task is not None and task.replica is not None:
                    fields["fence"] = task.telemetry.fence
            self._events.defer("debug", "cycle", fields)
        on_cycle = self._on_cycle
        if on_cycle is not None:
            try:
                on_cycle(record)
            except Exception as exc:
                task = self._by_name[record.task]
                self._events.anomaly(task.name, "on_cycle_failed", error=repr(exc), exc_info=exc)

    def _call_soon(self, callback: Callable[..., object], *args: Any) -> None:
        assert self._loop is not None
        self._loop.call_soon(callback, *args)

    def _fold_soon(self, telemetry: TaskTelemetry) -> None:
        # Full buffers are folded after a phase, a bounded piece at a time, so folding
        # never sits inside a phase and never piles up into one long stall.
        if telemetry not in self._to_fold:
            self._to_fold.append(telemetry)
        if not self._fold_scheduled:
            self._fold_scheduled = True
            self._call_soon(self._fold)

    @loop_callback
    def _fold(self, when: str = "soon") -> None:
        """Background folding: one bounded piece per loop pass, started only with room.

        A piece (``_fold_piece``) handles a bounded number of values, so it costs a
        fraction of a fold budget, and the next one goes at the loop's next pass (other
        callbacks get their turn in between). A piece starts only while the next grid
        slot is at least a fold budget away: the room is the scheduler's own
        (``_idle_ns``), so a piece never starts with a tick overdue either. Without room
        the fold is held as any background work is (``_yield_to_grid``) until the next
        wake has started its runs; that wake's piece goes whatever the room, so folding
        keeps pace with a task set that leaves little of it.
        """
        if when == "soon" and self._yield_to_grid(self._fold, ("wake",)):
            return  # still scheduled: the wake hands it back
        if self._fold_piece():
            self._call_soon(self._fold)  # still scheduled: the next piece, if any
            return
        self._fold_scheduled = False
        gc_idle = self._gc_idle
        if gc_idle is not None and gc_idle.due() and self._idle_ns() >= self._fold_budget_ns:
            gc_idle.collect()

    def _fold_piece(self) -> bool:
        """One bounded piece of the background fold; False if none was due.

        The buffered wakes first (a piece's worth or more), then the journal's trim (if
        it can drop ticks), the precision wake's spins and the tasks' telemetry
        (``TaskTelemetry.fold_piece``), each task in turn until it has no piece's worth
        left. Less than a piece waits for more (a query folds it all).
        """
        if len(self._wake_late) >= _WAKE_PIECE:
            self._fold_wakes(_WAKE_PIECE)
        elif len(self._journal) > 2 * _JOURNAL_KEEP and self._trim_journal():
            pass  # (a trim that dropped nothing queued the tasks that hold it back)
        elif self._lead is not None and len(self._lead.spins) >= _WAKE_PIECE:
            self._lead.fold(_WAKE_PIECE)
        elif self._to_fold:
            telemetry = self._to_fold.popleft()
            if telemetry.fold_piece():  # more of it: in turn, after the others
                self._to_fold.append(telemetry)
        else:
            return False
        return True

    def _yield_to_grid(self, job: Callable[..., None], args: tuple[Any, ...]) -> bool:
        """Hold background work that would run into the next grid slot: True if held.

        Deferred live changes, log flushes and the background fold are loop work the
        grid does not wait for. Started too close to a slot (less than a fold budget
        before it, or after it was due: the loop is late), they would delay its runs,
        so they wait until the master timer's next wake has started them (``_on_wake``
        hands them back; they then run whatever the time). Held jobs keep their order:
        while any is held, the next one queues behind it.
        """
        postponed = self._postponed
        if postponed or (
            self._state is SchedulerState.RUNNING and self._idle_ns() < self._fold_budget_ns
        ):
            postponed.append((job, args))
            return True
        return False

    @loop_callback
    def _run_postponed(self) -> None:
        """Run the background work held by ``_yield_to_grid``, in order."""
        jobs, self._postponed = self._postponed, []
        for job, args in jobs:
            job(*args)

    def _idle_ns(self) -> int:
        """Time until the master timer's next wake for a grid slot of any group (scheduling
        clock): the slot itself, or the lead before it with a precision wake."""
        nearest = FOREVER
        for group in self._grid_groups:  # one or a few: a loop, no list (it runs per change)
            grid = group.grid
            if grid is not None:
                deadline = grid.next_deadline_ns()
                if deadline is not None and deadline < nearest:
                    nearest = deadline
        if nearest == FOREVER:
            return FOREVER
        lead = self._lead
        return nearest - (lead.armed_ns if lead is not None else 0) - self._now()

    def _on_telemetry_anomaly(
        self, telemetry: TaskTelemetry, index: int, slot: int, skipped: int, overrun_ns: int
    ) -> None:
        name = telemetry.name
        if skipped:
            self._events.anomaly(name, "slot_skipped", index=index, skipped=skipped, slot=slot)
        if overrun_ns:
            self._events.anomaly(
                name,
                "task_overrun",
                index=index,
                exec_ns=overrun_ns,
                period_ns=telemetry.period_ns,
                limit_ns=telemetry.overrun_ns,  # the budget, or the period
            )

    # ------------------------------------------------------------------ logging, off the hot path

    @loop_callback
    def _flush_log(self, when: str = "soon") -> None:
        """Write the queued log events: background work that yields to the grid.

        As changes do (see ``LiveSet._apply_changes``): held while the next slot is
        near, then one event after the other while it is not (at least one after a
        wake); at stop, all of them.
        """
        if self._state is not SchedulerState.RUNNING:
            self._events.flush()
            return
        if when == "soon" and self._yield_to_grid(self._flush_log, ("wake",)):
            return
        budget = self._fold_budget_ns
        if self._events.flush_while(lambda: self._idle_ns() >= budget):
            self._postponed.append((self._flush_log, ("wake",)))  # the rest, after the wake

    @loop_callback
    def _flush_windows(self) -> None:
        # At stop: every window summary that is left, at once.
        if self._epoch_ns is not None:
            self._events.flush_windows(t.telemetry for t in list(self._by_name.values()))

    @loop_callback
    def _flush_windows_soon(self, when: str = "soon") -> None:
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
        """
        if self._state is not SchedulerState.RUNNING:
            return  # the final account at stop does what is left
        if when == "soon" and self._yield_to_grid(self._flush_windows_soon, ("wake",)):
            return
        budget, tnow, idle, events = self._fold_budget_ns, self._tnow, self._idle_ns, self._events
        last = tnow()

        def room() -> bool:  # asked after each step: the next one's estimated cost
            nonlocal last
            now = tnow()
            cost, last = now - last, now
            return idle() >= max(budget, cost, events.summary_ns)

        telemetries = [t.telemetry for t in list(self._by_name.values())]
        if events.flush_windows_while(telemetries, room, _folded):
            self._postponed.append((self._flush_windows_soon, ("wake",)))


def _folded(telemetry: TaskTelemetry) -> bool:
    """Whether a task's window summary has nothing left to fold; else a piece is folded now."""
    return not telemetry.window_piece()
