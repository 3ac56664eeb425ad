"""Start-up and shut-down: what ``Scheduler.run`` arms before the first tick and undoes after.

``_start`` applies the real-time settings, anchors the epoch (on the realtime
timebase: the clock's origin), gives every group its grid in registration
order, arms LEGACY's per-task wakes or the master timer at its first tick,
watches the event tasks' file descriptors and serves the fires that came
before the start. ``_shutdown`` (after ``Dispatcher._close_wakes``, which removes
every wake source from the loop) lets the runs in flight finish
(cancelling them after ``stop_timeout``), closes open barriers, undoes the
real-time settings and gives the final account: slots skipped or paused but
not reported yet, the last windows, ``scheduler_stopped``.
"""

from __future__ import annotations

import asyncio
import contextvars

from .._due._grid import GridTimer
from .._modes import DispatchMode, SchedulerState
from .._record._log import FOREVER
from .._wake._congestion import SelectProbe
from .._wake._timer import NEVER_NS
from ._dispatch import Group
from ._live import LiveSet

__all__ = ["Lifecycle"]


class Lifecycle(LiveSet):
    """The scheduler's start-up and shut-down (see the module docstring)."""

    _default_clock: bool  # no clock injected: the selector can be probed on ours
    _timebase: str
    _start_ns: int | None  # the lattice's origin, from the start on

    def _start(self, loop: asyncio.AbstractEventLoop, duration: int | None) -> None:
        self._events.start(lambda: self._call_soon(self._background.flush_log))
        self._realtime.apply()
        if self._background.gc_idle is not None:
            self._background.gc_idle.start()
        self._base_ns = base = self._tasks.gcd.gcd  # base_period_ns
        # a quarter of the base period per fold slice, within [50 µs, 1 ms]
        self._background.budget_ns = min(max(base // 4, 50_000), 1_000_000)
        wakes = self._wakes
        if not wakes.congestion_ns:
            wakes.congestion_ns = max(base // 4, 50_000)
        if self._default_clock:  # the split needs the selector's instants on our clock
            wakes.probe = SelectProbe.install(loop, self._now)
        self._timer = timer = self._new_timer()  # closed by _close_wakes whatever happens
        if wakes.probe is None and not self._default_clock:
            # an injected clock's own probe, if its timer has one (gridtick.testing's)
            wakes.probe = getattr(timer, "probe", None)
        start = self._now()  # sampled once, before arming, so no tick lands just before a slot
        steps = self._steps
        realtime = steps is not None
        if realtime:  # anchored on the CLOCK_REALTIME origin (see _wake._timebase)
            epoch, origin = 0, start
        else:
            epoch = origin = -(-start // base) * base if self._align and base else start
        self._epoch_ns, self._start_ns = epoch, origin
        self._end_ns = FOREVER if duration is None else origin + duration
        tasks = self._tasks.tasks()

        # One bound method for all: per-task objects made here are what every full
        # garbage collection traverses while the scheduler runs (10 000 tasks: many).
        on_full, on_anomaly = self._background.fold_soon, self._on_telemetry_anomaly
        legacy = self._mode is DispatchMode.LEGACY  # no master-timer ticks to split by
        for task in tasks:
            # Each task runs in its own context, copied from run()'s and kept across runs.
            task.context = contextvars.copy_context()
            task.telemetry.on_full = on_full
            task.telemetry.on_anomaly = on_anomaly
            if wakes.probe is not None and not legacy:
                task.telemetry.journal = wakes.journal
        self._want_records = self._on_cycle is not None or self._log_cycles
        for group in self._tasks.groups.values():
            cyclic = list(group.cyclic.values())  # in registration order
            group.cyclic = dict(enumerate(cyclic))  # by grid index from now on
            for i, task in enumerate(cyclic):
                task.grid_index = i
                self._live_gcd.add(task.period_ns)
                if task.offset_ns:
                    self._live_gcd.add(task.offset_ns)
            if cyclic and not legacy:
                if realtime:  # each task from its first slot strictly after the start
                    group.grid = GridTimer(0, [])
                    for task in cyclic:
                        group.grid.add(task.period_ns, task.offset_ns, after_ns=start)
                else:
                    group.grid = GridTimer(
                        epoch, [t.period_ns for t in cyclic], [t.offset_ns for t in cyclic]
                    )
                for task in cyclic:
                    if task.paused:  # paused before the start
                        group.grid.pause(task.grid_index, origin)
                self._grid_groups.append(group)
        self._relative = self._relative_factory(loop)  # LEGACY's wakes, overrun cancels
        if legacy:
            for group in list(self._tasks.groups.values()):
                for task in group.cyclic.values():
                    task.group = Group(f"legacy:{task.name}", legacy=True)
                    task.group.cyclic[0] = task
                    if not task.paused:
                        self._arm_legacy(task)

        if steps is not None:
            steps.arm(timer)
        self._drain = timer.drain
        # The master timer always runs, so tasks added later only re-arm it (see _live).
        first = (start // base + 1) * base if realtime and base else epoch + base
        self._tick_origin_ns = first - base
        on_wake = self._wake_callback()
        if self._grid_groups:
            timer.start(loop, on_wake, self._armed_first(first), base)
        else:
            self._base_ns = 0
            timer.start(loop, on_wake, min(self._end_ns, NEVER_NS), 0)
        for task in tasks:
            if task.fd is not None and not task.paused:
                loop.add_reader(task.fd, self._on_fd_ready, task)
            if task.pending:  # fired before the start
                task.pending = False
                self._fire(task)
        self._events.log.info(
            "scheduler_started",
            mode=self._mode.value,
            timebase=self._timebase,
            epoch_ns=epoch,
            start_ns=origin,
            base_period_ns=self._base_ns,
            tasks=len(tasks),
            loop=type(loop).__module__.split(".")[0],
            **(
                {}
                if self._replica is None
                else {"replica": self._replica.member, "replica_set": self._replica.group}
            ),
        )
        if self._replica is not None:  # renewals, membership, grants: in the background
            self._replica.start(loop)

    async def _shutdown(self, cancelled: bool) -> None:
        if self._state is SchedulerState.RUNNING:
            self._state = SchedulerState.STOPPING
        self._close_wakes()
        self._background.run_postponed()  # changes held back from the grid: applied first
        tasks = [*self._tasks.tasks(), *self._removing]
        try:
            runs = [t.run_task for t in tasks if t.run_task is not None]
            if runs:
                _, late = await asyncio.wait(runs, timeout=self._stop_timeout)
                for run in late:
                    run.cancel()
                if late:
                    await asyncio.wait(late, timeout=max(self._stop_timeout, 0.1))
                await asyncio.sleep(0)  # let their done callbacks close the barriers
            if self._replica is not None:  # after the last runs: release with their slots
                await self._replica.stop()
        finally:
            for task in tasks:  # overrun watches still armed (runs are done now)
                if task.cancel_handle is not None:
                    task.cancel_handle.cancel()
                    task.cancel_handle = None
            for group in {t.group for t in tasks}:
                if group.phase:  # left open by a KeyboardInterrupt/SystemExit in a body
                    self._close_barrier(group, self._telemetry_now())
            for task in list(self._removing):  # removals whose last run never ended
                self._removed(task)
            self._realtime.restore()
            if self._background.gc_idle is not None:
                self._background.gc_idle.stop()
            self._account_pending_skips()
            self._background.flush_windows()
            self._background.flush_log()
            with self._tasks.lock:
                if self._state is not SchedulerState.FAILED:
                    self._state = SchedulerState.CLOSED
            tasks = self._tasks.tasks()
            self._events.log.info(  # bound: _start binds it before anything can fail
                "scheduler_stopped",
                reason=self._stop_reason if not cancelled else "cancelled",
                cycles=sum(t.telemetry.runs for t in tasks),
                skipped=sum(t.telemetry.skipped for t in tasks),
                faults=sum(t.telemetry.faults for t in tasks),
                overruns=sum(t.telemetry.overruns for t in tasks),
                loop_stalls=self._wakes.stalls,
                **(
                    {}
                    if (host_stalls := self._wakes.measured_host_stalls()) is None
                    else {"host_stalls": host_stalls}
                ),
                congested_wakes=self._wakes.congested,
                clock_steps=0 if self._steps is None else self._steps.count,
                **({} if self._lead is None else self._lead.fields()),
                **(
                    {"early_starts": sum(t.telemetry.early_starts() for t in tasks)}
                    if self._lead is not None
                    else {}
                ),
            )

    def _account_pending_skips(self) -> None:
        # Slots abandoned just before the last run are normally reported on the next
        # dispatch; at stop there is none, so they go into the final account here, with
        # the slots of a pause still going on.
        now = self._now()
        for group in self._grid_groups:
            grid = group.grid
            if grid is not None:
                for i, skipped in grid.take_pending_skips():
                    group.cyclic[i].telemetry.add_skipped(skipped)
                for i, task in group.cyclic.items():
                    if task.paused and i in grid:
                        self._account_left(task, *grid.remove(i, now))
        for task in self._tasks.tasks():  # slots skipped while disabled, not yet reported
            self._account_left(task)
