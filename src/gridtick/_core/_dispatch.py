"""The dispatch pass: one master timer, wake phases, barriers and their accounting.

The file reads in the order a tick flows. The wake: ``_on_wake`` drains the master
timer and starts a phase in every barrier group whose barrier is closed;
``_on_wake_lead`` is the same with a lead (the timer fires early, the first run spins
to the grid point, see ``_wake._lead``); LEGACY's relative timers
(``_on_legacy_wake``) and the event tasks' fires (``_fire`` ... ``_on_event_wake``) are
the other wakes. Each accounts its wake after its runs started, in ``WakeAccount``
(``_wakes``). Then ``_start_phase`` asks the group's grid which tasks are due,
snapshots that set and submits each task once (``_submit``: the one place a run
starts, and where a task may be refused its slot); ``_close_barrier`` runs when the
last of them has finished, records their telemetry, and hands anything that came due
meanwhile to a fresh phase.

The wake-to-start path is kept short, because code that runs once per
millisecond runs with cold caches (about 50 ns per bytecode on the reference
VM): when the wake falls in the grid's announced phase (``GridTimer.upcoming``,
most wakes), its runs start before the grid is updated, and the tick is
counted after them; an ordinary run goes into a telemetry buffer that is
accounted in batches after the phase.

Barrier semantics. A phase ends when every task submitted in it has finished.
A task already submitted and not yet past its barrier is never submitted
again: grid ticks that arrive while a group's barrier is open are drained and
served when it closes, through the grid's skip-realign (the abandoned slots
are counted, never replayed); an event task whose triggers fire during its run
runs once more after the barrier. Groups (``group=``) share the master timer
but each has its own barrier, so a slow group never stalls another. Exceptions
in a task are never swallowed: the run is recorded as faulted and logged with
its traceback; the other tasks keep their grid.
"""

from __future__ import annotations

import asyncio
import functools
import inspect
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

from .._due._grid import GridTimer
from .._exceptions import TaskFailedError
from .._modes import SchedulerState
from .._record._log import FOREVER
from ._eager import (
    RUN_DONE,
    CurrentTaskStandIn,
    continue_in_task,
    enter_task,
    leave_task,
    new_driver,
    one_run,
)
from ._task import Body, Task
from ._upkeep import loop_callback
from ._wakes import FOLD_AT

if TYPE_CHECKING:
    import threading

    from .._modes import DispatchMode
    from .._record._log import EventLog
    from .._record._telemetry import TaskTelemetry
    from .._records import CycleRecord
    from .._replica.placement import Placement
    from .._wake._lead import LeadState
    from .._wake._realtime import RealtimeSettings
    from .._wake._timer import MasterTimer
    from ._clock_steps import ClockSteps
    from ._registration import Registry
    from ._upkeep import Background
    from ._wakes import WakeAccount

__all__ = ["Dispatcher", "Group", "in_loop_thread", "no_wake", "use_body"]


class Group:
    """A barrier group: its tasks, its grid and its open phase."""

    __slots__ = ("cyclic", "grid", "legacy", "name", "open", "pending", "phase")

    def __init__(self, name: str, *, legacy: bool = False) -> None:
        self.name = name
        self.legacy = legacy
        self.cyclic: dict[int, Task] = {}  # by grid index (registration order before start)
        self.grid: GridTimer | None = None
        self.open = 0  # suspended runs of the current phase still in flight, + the submit guard
        self.phase: list[Task] = []
        self.pending: list[Task] = []  # event tasks fired, waiting for the barrier

    def __repr__(self) -> str:
        return f"<group {self.name!r} tasks={len(self.cyclic)} open={self.open}>"


def in_loop_thread(loop: asyncio.AbstractEventLoop | None) -> bool:
    if loop is None:
        return False
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False


def no_wake() -> int:
    return 0


def use_body(task: Task, body: Body) -> None:
    task.fn, task.is_coro, task.takes_cycle = body.fn, body.is_coro, body.takes_cycle
    task.drive = None  # the next run drives the new body


class Dispatcher:
    """The dispatch pass: wake → take_due → submit → barrier → close."""

    # The state of the pass and of the layers built on it, set by Scheduler.__init__.
    name: str
    _mode: DispatchMode
    _now: Callable[[], int]
    _telemetry_now: Callable[[], int]
    _spin: Callable[[int, int], tuple[int, int]]  # (target, now) -> (now, preempted gaps)
    _spin_to: int  # the grid point the first phase of a precision wake spins to (0: none)
    _spin_result: tuple[int, int]  # what that spin returned, (now, preempted gaps)
    _one_clock: bool
    _window_ns: int
    _stop_timeout: float
    _realtime: RealtimeSettings
    _align: bool
    _on_cycle: Callable[[CycleRecord], object] | None
    _log_cycles: bool
    _timer_factory: Callable[[], MasterTimer] | None
    _relative_factory: Callable[[asyncio.AbstractEventLoop], Any]
    _events: EventLog
    _state: SchedulerState
    _tasks: Registry  # the registered tasks (see _registration)
    _steps: ClockSteps | None  # the realtime timebase's clock steps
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
    _stand_in: CurrentTaskStandIn
    _wakes: WakeAccount  # the master timer's wakes: their figures (see _wakes)
    _background: Background  # the work off the hot path (see _upkeep)
    _lead: LeadState | None
    # replicas (see _replica.placement): the lease's end while "one" tasks run, else FOREVER
    _lease_until: int
    _replica: Placement | None

    # ------------------------------------------------------------------ the wake

    def _wake_callback(self) -> Callable[[], None]:
        """The master timer's callback: the plain wake, or the precision wake with a lead."""
        return self._on_wake if self._lead is None else self._on_wake_lead

    def _on_wake(self) -> None:
        # The guard of loop_callback, inlined: this runs once per tick.
        try:
            expirations = self._drain()
            if not expirations:
                return  # spurious, or already drained
            now = self._now()
            wakes = self._wakes
            probe = wakes.probe  # read first: the last wake is measured too (the stop drops it)
            if now < self._end_ns:  # _serve, inlined for the common tick
                for group in self._grid_groups:
                    if not group.open:
                        self._start_phase(group, now)
            else:
                self._serve(self._grid_groups, now)
            # The wake is accounted after its runs started, off the wake-to-start path.
            self._ticks += expirations
            if probe is not None and self._base_ns:  # why it was late (see _wakes)
                # late since the first tick this wake drained: merged ticks count in full
                tick = self._tick_origin_ns + (self._ticks - expirations + 1) * self._base_ns
                late = now - tick
                if late >= 0:
                    folds = wakes.split(
                        probe, late, tick, late, tick, expirations, now, self._base_ns
                    )
                    if folds and not self._background.scheduled:
                        self._background.scheduled = True
                        self._call_soon(self._background.fold)
            if expirations > 1 or (
                wakes.stall_ns and now - self._last_tick_ns() > wakes.stall_ns
            ):  # ticks merged (blocked past a whole tick), or a wake later than the threshold
                self._stalled(expirations, now)
            if self._background.postponed:  # background work that waited for this wake's runs
                self._call_soon(self._background.run_postponed)
        except Exception as exc:
            self._fail(exc)

    def _on_wake_lead(self) -> None:
        """The precision wake: the timer came ``lead`` early; the first run spins to the tick.

        The one spin of this wake runs in the first phase that starts, after its set-up
        and just before its first run (``_start_phase``); the phases are chosen for the
        grid point, which no run starts before (see ``_wake._lead``).
        """
        lead = self._lead
        base = self._base_ns
        if lead is None or not base or not lead.armed_ns:
            self._on_wake()  # no grid (one shot at the end): as without a lead
            return
        try:
            expirations = self._drain()
            if not expirations:
                return
            woke = now = self._now()
            ticks = self._ticks
            target = self._tick_origin_ns + (ticks + expirations) * base
            preempted = 0
            at = now
            if now < target:
                self._spin_result, self._spin_to, at = (now, 0), target, target
            if at < self._end_ns:
                for group in self._grid_groups:
                    if not group.open:
                        self._start_phase(group, at)
            else:
                self._serve(self._grid_groups, at)
            if at != now:
                self._spin_to = 0  # if no phase started: nothing was due, nothing to spin for
                now, preempted = self._spin_result
            self._ticks = ticks + expirations
            # Accounting, after the runs started.
            tick = self._tick_origin_ns + (ticks + 1) * base
            armed = tick - lead.armed_ns
            late_armed = woke - armed  # the timer's own lateness
            lead.spun(now - woke, preempted, woke > target)
            wakes = self._wakes
            probe = wakes.probe
            late = now - tick  # what the tasks see; below 0 only in a wake with nothing due
            if probe is not None:
                if late_armed >= 0:  # the tick's parts: its runs take at most their lateness
                    wakes.split(
                        probe,
                        late if late > 0 else 0,
                        armed,
                        late_armed,
                        tick,
                        expirations,
                        now,
                        base,
                    )
            elif woke >= armed:
                wakes.late_only(late if late > 0 else 0)
            if len(lead.spins) >= FOLD_AT and not self._background.scheduled:
                self._background.scheduled = True
                self._call_soon(self._background.fold)
            if expirations > 1 or (wakes.stall_ns and woke - target > wakes.stall_ns):
                # before a re-arm resets the count
                self._stalled(expirations, now, lead.armed_ns)
            if lead.auto and lead.learn(late_armed) and self._timer is not None:
                self._rearm_lead(target + base)
            if self._background.postponed:  # background work that waited for this wake's runs
                self._call_soon(self._background.run_postponed)
        except Exception as exc:
            self._fail(exc)

    def _stalled(self, expirations: int, now: int, armed_early_ns: int = 0) -> None:
        """A wake that found merged ticks, or came past the stall threshold: counted, logged."""
        first = self._tick_origin_ns + (self._ticks - expirations + 1) * self._base_ns
        self._wakes.stalled(first, expirations, now, armed_early_ns)

    def _last_tick_ns(self) -> int:
        """When the latest master-timer expiry was due."""
        return self._tick_origin_ns + self._ticks * self._base_ns

    def _armed_first(self, first_ns: int) -> int:
        """The armed time of grid point ``first_ns`` (base period set), recording the lead."""
        lead = self._lead
        if lead is None:
            return first_ns
        lead.armed_ns = lead.for_base(self._base_ns)
        return first_ns - lead.armed_ns

    def _rearm_lead(self, next_point: int) -> None:
        """Arm the timer with the lead learnt, from grid point ``next_point`` on."""
        lead = self._lead
        timer = self._timer
        assert lead is not None and timer is not None
        lead.armed_ns = lead.lead_ns
        base = self._base_ns
        self._tick_origin_ns, self._ticks = next_point - base, 0
        timer.rearm(next_point - lead.armed_ns, base)

    def _arm_legacy(self, task: Task) -> None:
        """LEGACY's wake: a relative timer per task, re-armed after each run (it drifts)."""
        self._legacy_handles[task] = self._relative.call_later(
            task.period_ns, functools.partial(self._on_legacy_wake, task)
        )

    @loop_callback
    def _on_legacy_wake(self, task: Task) -> None:
        if self._state is not SchedulerState.RUNNING:
            return
        group = task.group
        group.open = 1
        loop = self._loop
        enter_task(loop, self._stand_in)  # a pass of one run (see _start_phase)
        try:
            end = self._submit(task, 0, None, 0, self._telemetry_now())
        finally:
            leave_task(loop, self._stand_in)
        group.open -= 1
        if not group.open:
            self._close_barrier(group, end)

    # An event task is woken by Trigger.fire (the loop's thread), Trigger.fire_threadsafe
    # (any thread: one wake in flight per task) or its file descriptor becoming readable;
    # fires merge until the task runs, and the pending tasks of a group start a phase of
    # their own once its barrier is closed.

    def _fire(self, task: Task) -> None:
        if task.pending or task.held:
            return  # merged with a fire not yet served, or paused, or removed
        task.pending = True
        task.fire_ns = self._telemetry_now()
        if self._state is not SchedulerState.RUNNING:
            return  # kept; served at start
        task.group.pending.append(task)
        if not self._event_wake_scheduled:
            self._event_wake_scheduled = True
            assert self._loop is not None
            self._loop.call_soon(self._on_event_wake)

    def _fire_threadsafe(self, task: Task) -> None:
        loop = self._loop
        if loop is None:
            task.pending = True  # not started yet: served at start
            return
        with self._threadsafe_lock:
            if task.name in self._queued_threadsafe:
                return  # a wake for this task is already on its way
            self._queued_threadsafe.add(task.name)
        try:
            loop.call_soon_threadsafe(self._fire_from_thread, task)
        except RuntimeError:  # loop closed: the scheduler is gone
            with self._threadsafe_lock:
                self._queued_threadsafe.discard(task.name)

    @loop_callback
    def _fire_from_thread(self, task: Task) -> None:
        with self._threadsafe_lock:
            self._queued_threadsafe.discard(task.name)
        self._fire(task)

    @loop_callback
    def _on_fd_ready(self, task: Task) -> None:
        assert self._loop is not None and task.fd is not None
        self._loop.remove_reader(task.fd)  # level-triggered: watch again after the run
        self._fire(task)

    @loop_callback
    def _on_event_wake(self) -> None:
        self._event_wake_scheduled = False
        if self._state is not SchedulerState.RUNNING:
            return
        now = self._now()
        for group in self._tasks.groups.values():  # event tasks stay in their groups in LEGACY too
            if group.pending and not group.open:
                self._start_phase(group, now)

    # ------------------------------------------------------------------ take_due, submit

    def _after_barrier(self, task: Task) -> None:
        """A removal or re-timing waited for this task's barrier (``LiveSet`` applies it)."""

    def _halt(self) -> None:
        """Stop dispatching (``Scheduler.stop``): idempotent, from any thread."""
        loop = self._loop
        if loop is None or self._state is not SchedulerState.RUNNING:
            return
        if not in_loop_thread(loop):
            loop.call_soon_threadsafe(self._halt)
            return
        self._state = SchedulerState.STOPPING
        self._close_wakes()
        if self._stopped is not None and not self._stopped.done():
            self._stopped.set_result(None)

    def _close_wakes(self) -> None:
        """Remove every wake source from the loop (idempotent)."""
        timer, self._timer = self._timer, None
        self._drain = no_wake
        probe, self._wakes.probe = self._wakes.probe, None
        if probe is not None:
            probe.remove()
        try:
            if timer is not None:
                timer.close()
        finally:
            for handle in self._legacy_handles.values():
                handle.cancel()
            self._legacy_handles.clear()
            loop = self._loop
            if loop is not None and not loop.is_closed():
                for task in self._tasks.tasks():
                    if task.fd is not None:
                        loop.remove_reader(task.fd)

    def _fail(self, exc: BaseException) -> None:
        """An error in the dispatcher itself (not in a task): stop and raise it from run()."""
        if self._state in (SchedulerState.CLOSED, SchedulerState.FAILED):
            return
        self._stop_reason = "failed"
        if self._events.log is not None:
            self._events.log.error("scheduler_failed", error=repr(exc), exc_info=exc)
        self._state = SchedulerState.FAILED
        try:
            self._close_wakes()
        finally:
            if self._stopped is not None and not self._stopped.done():
                self._stopped.set_exception(exc)

    def _start_phase(self, group: Group, now: int) -> None:
        grid = group.grid
        upcoming = grid.upcoming if grid is not None else None
        planned = None  # the grid, if this is the phase it announced
        if upcoming is not None and upcoming[0] <= now < upcoming[1]:
            # Most wakes: the runs start first and the grid is updated after them,
            # off the wake-to-start path (see _due._grid).
            planned = grid
            start, _, members, skipped = upcoming
            late_by, nominal = now - start, start
            due = None
        else:
            due = grid.take_due_lattices(now) if grid is not None else []
            if not due and not group.pending:
                return
            if len(due) == 1:
                members, skipped, late_by, nominal = due[0]
                due = None
        # Replicas: a lease that ends before this phase's slots stops every "one" task
        # first (one comparison; FOREVER while none runs, see _replica.placement).
        if due is None:
            if nominal >= self._lease_until:
                self._replica.lapse(nominal)  # type: ignore[union-attr]
        elif due and self._lease_until <= (latest := max(lattice[3] for lattice in due)):
            self._replica.lapse(latest)  # type: ignore[union-attr]
        group.open = 1  # held until every submit is done, so no run closes the phase early
        cyclic = group.cyclic
        loop, tnow, submit = self._loop, self._telemetry_now, self._submit
        stand_in = self._stand_in
        enter_task(loop, stand_in)  # the current task of the pass (see _eager)
        try:
            if self._spin_to:  # a precision wake: its one spin, as near the first run as can be
                self._spin_result = self._spin(self._spin_to, self._now())
                self._spin_to = 0
            t = tnow()  # each run's end is the next one's start: one clock read per run
            if due is not None:  # no lattice, or several: submit in registration order
                for i, (_, skipped, late_by, nominal) in sorted(
                    (i, lattice) for lattice in due for i in lattice[0]
                ):
                    t = submit(cyclic[i], skipped, late_by, nominal, t)
            elif skipped or self._want_records:
                for i in members:
                    t = submit(cyclic[i], skipped, late_by, nominal, t)
            else:
                # The common tick: one lattice, no skip to report, no record wanted.
                # _submit inlined for a coroutine task in steady state (driven before,
                # anchored, in service, no fault streak); any other task goes through
                # _submit, and a run that raises, suspends or overruns leaves through
                # the same steps as there.
                for i in members:
                    task = cyclic[i]
                    drive = task.drive
                    telemetry = task.telemetry
                    if (  # anything but a steady coroutine run, admission too: _submit
                        drive is None
                        or task.disabled
                        or task.consecutive_faults
                        or not telemetry.anchored
                    ):
                        t = submit(task, 0, late_by, nominal, t)
                        stand_in = self._stand_in  # a new one if that run suspended
                        continue
                    arg = telemetry.peek(t, 0, late_by, nominal) if task.takes_cycle else None
                    stand_in.name, stand_in.cancel_requested = task.name, False
                    try:
                        yielded = task.context.run(drive, arg)
                    except BaseException as exc:
                        t = self._raised(task, exc, 0, late_by, nominal, t)
                        continue
                    if yielded is not RUN_DONE:
                        t = self._suspended(task, drive, yielded, 0, late_by, nominal, t)
                        stand_in = self._stand_in
                        continue
                    end = tnow()
                    if end - t <= telemetry.overrun_ns:
                        telemetry.push(t, end)
                    else:
                        self._to_barrier(task, 0, late_by, nominal, t, end)
                    t = end
            pending = group.pending
            if pending:
                group.pending = []
                for task in pending:
                    task.pending = False
                    t = submit(task, 0, None, task.fire_ns, t)
        finally:
            if planned is not None:
                planned.take_upcoming(now)
            leave_task(loop, self._stand_in)
        group.open -= 1
        if not group.open:
            self._close_barrier(group, t)

    def _submit(
        self, task: Task, skipped: int, late_by: int | None, nominal: int, start: int
    ) -> int:
        """The one place a run starts; returns the telemetry time it finished (or left).

        The task is not in flight (the barrier's rule). The caller holds the
        phase open; a run that suspends holds it too (``group.open``) until its
        Task is done. An ordinary run that finishes here (no skip, fault or
        overrun, nothing to report) goes straight into its telemetry buffer;
        every other run waits in ``group.phase`` to be accounted at the barrier.
        """
        # Admission: whether this task may start this slot is decided here and only
        # here. A task that may be refused has ``disabled`` set (the common tick's
        # inlined loop in _start_phase sends every such task to _submit); a refused
        # slot returns ``start`` and is counted (pending_skips), never run late.
        if task.disabled:
            if task.held:  # removed (from another thread, not applied yet) or paused
                if task.removed and task.period_ns:
                    task.pending_skips += 1 + skipped  # accounted when the removal applies
                return start
            if task.fault_state == "disabled":
                # Out of service: this slot (and any abandoned before it) is skipped,
                # reported with the task's next run like a skip-realign's.
                if task.period_ns:
                    task.pending_skips += 1 + skipped
                return start
            if task.parked:  # a "one" task: this replica's slot, or another's
                if not self._replica.admit(task, skipped, nominal):  # type: ignore[union-attr]
                    return start
                skipped = 0  # the slots before it were not this replica's
            skipped += task.pending_skips  # back in service: hand the skips over
            task.pending_skips, task.disabled = 0, False
            if task.pending_paused:  # resumed: its grid moves on by the paused slots first
                task.telemetry.add_paused(task.pending_paused)
                task.pending_paused = 0
        elif skipped and task.replica is not None:  # a "one" task's: its own skips only
            skipped = task.replica.carry((nominal - task.offset_ns) // task.period_ns, skipped)
        if late_by is not None and not task.telemetry.anchored:
            # The anchor run: take late_by at the body's start, not at the wake, so the
            # wake-to-start delay of this first run is not hidden from every later one.
            # One clock for both: one read, so the anchored grid is the scheduler's exactly.
            start = self._telemetry_now()
            late_by = (start if self._one_clock else self._now()) - nominal
        context = task.context
        yielded: object = RUN_DONE
        stand_in = self._stand_in  # the pass's current task, named after this run's
        stand_in.name, stand_in.cancel_requested = task.name, False
        try:
            if task.is_coro:  # its driver calls the function (see _eager)
                drive = task.drive
                if drive is None:
                    drive = task.drive = new_driver(task.fn, task.takes_cycle).send
                arg = (
                    task.telemetry.peek(start, skipped, late_by, nominal)
                    if task.takes_cycle
                    else None
                )
            else:  # a plain body runs here, in its task's context
                if task.takes_cycle:
                    coro = context.run(
                        task.fn, task.telemetry.peek(start, skipped, late_by, nominal)
                    )
                else:
                    coro = context.run(task.fn)
                # a coroutine it returned runs on; any other result is ignored
                drive = one_run(coro).send if inspect.iscoroutine(coro) else None
                arg = None
            if drive is not None:  # eager start (see _eager): the first step here
                yielded = context.run(drive, arg)
        except BaseException as exc:
            return self._raised(task, exc, skipped, late_by, nominal, start)
        if yielded is not RUN_DONE:
            return self._suspended(task, drive, yielded, skipped, late_by, nominal, start)
        end = self._telemetry_now()
        telemetry = task.telemetry
        if (
            not skipped
            and end - start <= telemetry.overrun_ns  # no overrun (never for events)
            and telemetry.anchored
            and not task.consecutive_faults
            and not self._want_records
        ):
            telemetry.push(start, end)  # the ordinary run: accounted later, in a batch
        else:
            self._to_barrier(task, skipped, late_by, nominal, start, end)
        return end

    def _to_barrier(
        self, task: Task, skipped: int, late_by: int | None, nominal: int, start: int, end: int
    ) -> None:
        """A run to account at the barrier (not an ordinary one): it keeps what it needs."""
        task.skipped, task.late_by, task.nominal = skipped, late_by, nominal
        task.run_start, task.run_end = start, end
        task.group.phase.append(task)

    def _raised(
        self,
        task: Task,
        exc: BaseException,
        skipped: int,
        late_by: int | None,
        nominal: int,
        start: int,
    ) -> int:
        """A run that raised: a fault, accounted and logged at the barrier.

        A ``BaseException`` that is not an ``Exception`` (KeyboardInterrupt,
        SystemExit) is accounted the same way, then propagates.
        """
        task.drive = None  # a run that raised ended its driver
        task.run_exc = exc
        end = self._telemetry_now()
        self._to_barrier(task, skipped, late_by, nominal, start, end)
        if not isinstance(exc, Exception):
            raise exc
        return end

    def _suspended(
        self,
        task: Task,
        drive: Any,
        yielded: object,
        skipped: int,
        late_by: int | None,
        nominal: int,
        start: int,
    ) -> int:
        """A run that suspended in its eager step: it finishes in its own Task."""
        task.drive = None  # the Task owns its driver now
        self._to_barrier(task, skipped, late_by, nominal, start, start)  # end: when done
        task.group.open += 1  # and holds the barrier until it is done
        self._continue_in_task(task, drive.__self__, yielded)
        return self._telemetry_now()

    def _continue_in_task(self, task: Task, driver: Any, yielded: object) -> None:
        loop, stand_in = self._loop, self._stand_in
        # The stand-in now forwards to the run's Task; the pass goes on under a new one.
        leave_task(loop, stand_in)
        run = continue_in_task(loop, driver, yielded, task.context, stand_in)
        self._stand_in = CurrentTaskStandIn()
        enter_task(loop, self._stand_in)
        task.run_task = run
        run.add_done_callback(functools.partial(self._on_run_done, task))
        if task.cancel_overrun:
            self._watch_overrun(task)

    @loop_callback
    def _on_run_done(self, task: Task, run: asyncio.Future[Any]) -> None:
        task.run_end = self._telemetry_now()
        task.run_task = None
        if task.cancel_handle is not None:
            task.cancel_handle.cancel()
            task.cancel_handle = None
        if not run.cancelled():
            task.run_exc = run.exception()
        elif task.cancelling:  # cancelled for its overrun: counted as one, not a fault
            task.overran = True
        elif task.removed:  # cancelled by remove(cancel=True): recorded, not a fault
            pass
        elif self._state is SchedulerState.RUNNING:  # cancelled by someone else: a fault
            task.run_exc = asyncio.CancelledError()
        # else cancelled by our own shutdown: recorded, not a fault
        task.cancelling = False
        self._finish(task)

    def _finish(self, task: Task) -> None:
        group = task.group
        group.open -= 1
        if not group.open:
            self._close_barrier(group, task.run_end)

    def _close_barrier(self, group: Group, now_tns: int) -> None:
        """The phase is over: account the runs that waited for it, then what comes next.

        ``now_tns`` is the telemetry time the last run ended.
        """
        phase = group.phase
        if phase:  # the runs that waited for the barrier (usually none)
            group.phase = []
            self._account(phase)
            for task in phase:
                if task.removal is not None or task.waiting_change is not None:
                    self._after_barrier(task)  # a removal or re-timing that waited for it
        background = self._background
        gc_idle = background.gc_idle
        if (
            background.to_fold or (gc_idle is not None and gc_idle.due())
        ) and not background.scheduled:
            background.scheduled = True
            self._call_soon(background.fold)
        if now_tns >= self._events.next_window_ns and self._events.window_due(now_tns):
            self._call_soon(background.flush_windows_soon)
        if self._state is not SchedulerState.RUNNING:
            return
        grid = group.grid
        if group.legacy:
            task = group.cyclic[0]
            if not task.held:
                self._arm_legacy(task)
        elif group.pending or (
            grid is not None
            and grid.upcoming is not None
            and grid.upcoming[0] <= (now_tns if self._one_clock else self._now())
        ):
            self._call_soon(self._resume_group, group)  # ticks that came while it was open

    def _account(self, phase: list[Task]) -> None:
        """Account the runs that waited for the barrier: records, faults, fd triggers."""
        want = self._want_records
        for task in phase:
            exc = task.run_exc
            telemetry = task.telemetry
            if (
                exc is None
                and not task.skipped
                and not want
                and telemetry.anchored
                and not task.overran
                and task.run_end - task.run_start <= telemetry.overrun_ns
            ):  # an ordinary run that suspended: buffered like the others
                telemetry.push(task.run_start, task.run_end)
                if task.consecutive_faults and task.fault_state is None:
                    task.consecutive_faults = 0
                continue
            record = telemetry.record(
                task.run_start,
                task.run_end,
                task.skipped,
                task.late_by,
                task.nominal,
                exc is not None,
                want,
                overran=task.overran,
            )
            task.overran = False
            if exc is not None:
                task.run_exc = None
                self._events.task_failed(task.name, telemetry.cycles - 1, exc)
                self._apply_fault_policy(task, exc)
            elif task.consecutive_faults and task.fault_state is None:
                task.consecutive_faults = 0
            if record is not None:
                self._emit(record)
            if task.fd is not None and not task.held and self._state is SchedulerState.RUNNING:
                self._loop.add_reader(task.fd, self._on_fd_ready, task)

    def _apply_fault_policy(self, task: Task, exc: BaseException) -> None:
        if task.fault_state == "faulted":
            return  # the fault handler itself failed: logged, the task stays faulted
        task.consecutive_faults += 1
        policy = task.fault_policy
        if policy == "continue":
            return
        if policy == "stop":
            if self._failure is None:
                self._failure = TaskFailedError(
                    f"task {task.name!r} failed and its on_fault policy is 'stop': {exc!r}"
                )
                self._failure.__cause__ = exc
                self._stop_reason = "task_failed"
                self._halt()
        elif policy == "disable":
            if task.consecutive_faults >= task.max_faults:
                task.fault_state, task.disabled = "disabled", True
                self._events.defer(
                    "error",
                    "task_disabled",
                    {"task": task.name, "consecutive_faults": task.consecutive_faults},
                )
        elif task.fault_handler is not None:  # a handler stands in until clear_fault()
            task.fault_state = "faulted"
            use_body(task, task.fault_handler)
            self._events.defer("error", "task_faulted", {"task": task.name, "handler": True})

    def _watch_overrun(self, task: Task) -> None:
        # A run that suspended, of a task with on_overrun="cancel": cancel it once it has
        # outlived its budget (or, without one, its period), on the relative timer so it
        # works alike for cyclic and event tasks, GRID and LEGACY, real and virtual time.
        limit = task.budget_ns or task.period_ns
        if limit:
            left = task.run_start + limit - self._telemetry_now()
            task.cancel_handle = self._relative.call_later(
                max(left, 0), functools.partial(self._cancel_overrun, task, task.run_task)
            )

    @loop_callback
    def _cancel_overrun(self, task: Task, run: asyncio.Task[Any] | None) -> None:
        task.cancel_handle = None
        if run is not None and task.run_task is run and not run.done():
            task.cancelling = True
            run.cancel()

    @loop_callback
    def _resume_group(self, group: Group) -> None:
        if self._state is SchedulerState.RUNNING and not group.open:
            now = self._now()
            # At or past the end, every group gets its last slots before the stop, as at
            # a tick (so back-to-back overrunning phases also end on time).
            self._serve(self._grid_groups if now >= self._end_ns else (group,), now)
            # Its runs started, as a wake's do: the background work held for a wake goes
            # now (phases back to back leave few timer wakes: held work would starve).
            if self._background.postponed:
                self._call_soon(self._background.run_postponed)

    def _serve(self, groups: Iterable[Group], now: int) -> None:
        """Start a phase in each of ``groups`` whose barrier is closed; stop at the end.

        No slot after the end is served: past it, the grid is asked at the end instant
        (a late last wake serves the last slot of the run, late, not a later one).
        """
        end = self._end_ns
        at = now if now < end else end
        for group in groups:
            if not group.open:
                self._start_phase(group, at)
        if now >= end:
            self._stop_reason = "duration"
            self._halt()

    # ------------------------------------------------------------------ helpers of the pass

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

    def _call_soon(self, callback: Callable[..., object], *args: Any) -> None:
        assert self._loop is not None
        self._loop.call_soon(callback, *args)

    def _emit(self, record: CycleRecord) -> None:
        if self._log_cycles:
            fields = record._asdict()
            if self._replica is not None:  # a "one" task's run carries its fence
                task = self._tasks.by_name.get(record.task)
                if task is not None and task.replica is not None:
                    fields["fence"] = task.telemetry.fence
            self._events.defer("debug", "cycle", fields)
        on_cycle = self._on_cycle
        if on_cycle is not None:
            try:
                on_cycle(record)
            except Exception as exc:
                task = self._tasks.by_name[record.task]
                self._events.anomaly(task.name, "on_cycle_failed", error=repr(exc), exc_info=exc)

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
