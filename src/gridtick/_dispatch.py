"""The dispatch pass: one master timer, wake phases, barriers and their accounting.

One place drives: ``_on_wake`` drains the master timer and starts a phase in
every barrier group whose barrier is closed; ``_start_phase`` asks the group's
grid which tasks are due, snapshots that set and submits each task once;
``_close_barrier`` runs when the last of them has finished, records their
telemetry, and hands anything that came due meanwhile to a fresh phase.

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
from collections.abc import Iterable
from typing import Any

from ._congestion import split_wake
from ._eager import (
    RUN_DONE,
    StandIn,
    continue_in_task,
    enter_task,
    leave_task,
    new_driver,
    one_run,
)
from ._exceptions import TaskFailedError
from ._grid import GridTimer
from ._modes import SchedulerState
from ._task import Body, Task
from ._upkeep import loop_callback
from ._wake_sources import WakeSources

__all__ = ["Dispatcher", "Group", "no_wake", "use_body"]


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


def no_wake() -> int:
    return 0


def use_body(task: Task, body: Body) -> None:
    task.fn, task.is_coro, task.takes_cycle = body.fn, body.is_coro, body.takes_cycle
    task.drive = None  # the next run drives the new body


class Dispatcher(WakeSources):
    """The dispatch pass: wake → take_due → submit → barrier → account."""

    def _on_wake(self) -> None:
        # The guard of _loop_callback, inlined: this runs once per tick.
        try:
            expirations = self._drain()
            if not expirations:
                return  # spurious, or already drained
            now = self._now()
            if now < self._end_ns:  # _serve, inlined for the common tick
                for group in self._grid_groups:
                    if not group.open:
                        self._start_phase(group, now)
                probe = self._probe
            else:
                probe = self._probe  # the last wake is measured too (the stop drops it)
                self._serve(self._grid_groups, now)
            # The wake is accounted after its runs started, off the wake-to-start path.
            self._ticks += expirations
            if probe is not None and self._base_ns:  # why it was late (see _congestion)
                # late since the first tick this wake drained: merged ticks count in full
                expiry = self._tick_origin_ns + (self._ticks - expirations + 1) * self._base_ns
                late = now - expiry
                if late >= 0:
                    host = split_wake(late, expiry, probe.call_ns, probe.return_ns)
                    self._wake_late.append(late)
                    self._wake_host.append(host)
                    if expirations == 1:  # the tick, for its tasks' runs (see _congestion)
                        self._journal.add(expiry, host, late - host)
                    else:
                        self._journal_merged(expiry, expirations, now, probe)
                    if late - host > host and late - host >= self._congestion_ns:
                        self._loop_congested(late, host)
                    if len(self._wake_late) >= 256 and not self._fold_scheduled:
                        self._fold_scheduled = True
                        self._call_soon(self._fold)
            if expirations > 1 or (
                self._stall_ns and now - self._last_tick_ns() > self._stall_ns
            ):  # ticks merged (blocked past a whole tick), or a wake later than the threshold
                self._loop_stalled(expirations, now)
            if self._postponed:  # background work that waited for this wake's runs
                self._call_soon(self._run_postponed)
        except Exception as exc:
            self._fail(exc)

    def _after_barrier(self, task: Task) -> None:
        raise NotImplementedError  # the live task set's (see _live)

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
            # off the wake-to-start path (see _grid).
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
        loop, tnow, submit = self._loop, self._tnow, self._submit
        stand_in = self._stand_in
        enter_task(loop, stand_in)  # the current task of the pass (see _eager)
        try:
            if self._spin_to:  # a precision wake: its one spin, as near the first run as can be
                self._spun = self._spin(self._spin_to, self._now())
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
                    if (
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
        elif skipped and task.replica is not None:  # a "one" task's started range breaks
            task.replica.split((nominal - task.offset_ns) // task.period_ns, skipped)
        if late_by is not None and not task.telemetry.anchored:
            # The anchor run: take late_by at the body's start, not at the wake, so the
            # wake-to-start delay of this first run is not hidden from every later one.
            # One clock for both: one read, so the anchored grid is the scheduler's exactly.
            start = self._tnow()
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
        end = self._tnow()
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
        end = self._tnow()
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
        return self._tnow()

    def _continue_in_task(self, task: Task, driver: Any, yielded: object) -> None:
        loop, stand_in = self._loop, self._stand_in
        # The stand-in now forwards to the run's Task; the pass goes on under a new one.
        leave_task(loop, stand_in)
        run = continue_in_task(loop, driver, yielded, task.context, stand_in)
        self._stand_in = StandIn()
        enter_task(loop, self._stand_in)
        task.run_task = run
        run.add_done_callback(functools.partial(self._on_run_done, task))
        if task.cancel_overrun:
            self._watch_overrun(task)

    @loop_callback
    def _on_run_done(self, task: Task, run: asyncio.Future[Any]) -> None:
        task.run_end = self._tnow()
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
        gc_idle = self._gc_idle
        if (self._to_fold or (gc_idle is not None and gc_idle.due())) and not self._fold_scheduled:
            self._fold_scheduled = True
            self._call_soon(self._fold)
        if now_tns >= self._events.next_window_ns and self._events.window_due(now_tns):
            self._call_soon(self._flush_windows_soon)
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
                self.stop()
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
            left = task.run_start + limit - self._tnow()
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
            self.stop()
