"""The live task set, on the loop: changes applied between dispatch passes.

The scheduler's task-set calls validate a change in the caller's thread (against the
``Registry``) and hand it here; ``LiveSet`` applies it on the scheduler's loop, never inside a
dispatch pass (a change asked for by a body runs right after its pass), so a
pass always sees the set it started with. The rules:

* **Phase.** Every task keeps the scheduler's epoch. A task added, resumed or
  re-timed at ``now`` runs from the first slot of its lattice strictly after
  ``now`` (a re-timing waits for a run in flight: it applies at the barrier).
* **Removal.** A removed task is marked out of service at once (even from
  another thread) and never submitted again; its future resolves with its
  final statistics once a run in flight has finished or, with ``cancel=True``,
  was cancelled (a cancellation asked for by ``remove`` is not a fault).
* **Pause.** A paused task leaves the grid; the slots it misses are counted
  in closed form at ``resume`` and handed to its next run as paused slots, so
  its telemetry stays on its own grid (no new segment, no burst).
* **Re-timing** starts a new telemetry segment: the old segment's window is
  logged, lateness, jitter and drift start afresh, counts go on.
* **The master timer follows the set.** When the base period changes it is
  re-armed, absolute, on the same epoch, at the new base's next boundary; a
  slot already due is served at once (never waits for that boundary).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import functools
import sys
import threading
from collections.abc import Callable
from typing import Any

from .._due._gcdset import GcdSet
from .._due._grid import GridTimer
from .._modes import DispatchMode, SchedulerState
from .._record._log import FOREVER
from .._record._stats import TaskStats
from .._wake._timer import NEVER_NS, MasterTimer, default_master_timer
from ._dispatch import Dispatcher, Group, in_loop_thread
from ._task import Task
from ._upkeep import loop_callback

__all__ = ["Future", "LiveSet"]

Future = asyncio.Future[TaskStats] | concurrent.futures.Future[TaskStats]


def _refs(future: object) -> int:
    return sys.getrefcount(future)


def _lone_refs() -> int:
    future = concurrent.futures.Future[None]()
    return _refs(future)


_LONE_REFS = _lone_refs()
"""``_refs`` of a future one local variable of its caller holds, and nothing else."""


def _unobserved(future: Future) -> bool:
    """Whether no one can ever see ``future``'s result: it has no callback and no
    waiter, and the caller's one local variable is its only reference (the caller of
    ``remove`` dropped it). CPython's reference counts; elsewhere never."""
    if sys.implementation.name != "cpython":
        return False
    if getattr(future, "_callbacks", None) or getattr(future, "_done_callbacks", None):
        return False  # asyncio's callbacks (an awaiting task's too), or concurrent's
    if getattr(future, "_waiters", None):
        return False  # concurrent.futures.wait / as_completed
    return _refs(future) <= _LONE_REFS + 1  # + 1: our own parameter


class LiveSet(Dispatcher):
    """Applies changes of the task set on the loop (see the module docstring)."""

    _live_gcd: GcdSet  # periods and non-zero offsets of the tasks on the loop's grids
    _removals: int  # since the tables were last shrunk
    _removing: set[Task]  # removed, their futures not resolved yet
    # changes from a pass or another thread, applied in one batch (see _apply_changes)
    _changes: list[tuple[Callable[..., None], tuple[Any, ...]]]
    _changes_lock: threading.Lock
    _changes_scheduled: bool  # a call of _apply_changes is on its way (or held)

    # -- handing a change to the loop

    def _on_loop(self, change: Callable[..., None], *args: Any) -> bool:
        """Apply ``change(*args)`` on the loop; False if the loop is gone."""
        loop = self._loop
        if in_loop_thread(loop):
            current: object = asyncio.current_task(loop)
            if current is self._stand_in:  # inside a pass: right after it
                with self._changes_lock:
                    self._changes.append((change, args))
                    if self._changes_scheduled:
                        return True
                    self._changes_scheduled = True
                loop.call_soon(self._apply_changes)
            else:
                if self._changes:  # changes asked for earlier (held ones too) go first
                    self._apply_changes("all")
                change(*args)
            return True
        # Another thread: one wake-up of the loop for the changes that arrive together.
        with self._changes_lock:
            self._changes.append((change, args))
            if self._changes_scheduled:
                return True
            self._changes_scheduled = True
            try:
                loop.call_soon_threadsafe(self._apply_changes)
            except RuntimeError:  # the loop is closed
                self._changes.pop()
                self._changes_scheduled = False
                return False
        return True

    @loop_callback
    def _apply_changes(self, when: str = "soon") -> None:
        """Apply the changes asked for from a pass or another thread: in order, one batch.

        They are background work that yields to the grid (see ``Background.yield_to_grid``):
        ``"soon"`` (the loop's callback) holds the batch if the next slot is near;
        ``"wake"`` (held, run after the next wake started its runs) applies at least one.
        Then, while the scheduler runs, each further change waits for the next wake if
        the next slot came near meanwhile, so a burst is spread over the idle time
        between slots. ``"all"`` (before a change made in the loop's thread) applies
        them all at once, as does the stop.
        """
        if when == "soon" and self._background.yield_to_grid(self._apply_changes, ("wake",)):
            return  # the whole batch waits for the next wake (it keeps the flag)
        with self._changes_lock:
            changes, self._changes = self._changes, []
            self._changes_scheduled = False
        budget = self._background.budget_ns
        last = len(changes) - 1
        for k, (change, args) in enumerate(changes):
            change(*args)
            if (
                k < last
                and when != "all"
                and self._state is SchedulerState.RUNNING
                and self._idle_ns() < budget
            ):
                with self._changes_lock:  # the rest waits for the next wake, in order
                    self._changes[:0] = changes[k + 1 :]
                    if not self._changes_scheduled:
                        self._changes_scheduled = True
                        self._background.postponed.append((self._apply_changes, ("wake",)))
                return

    # -- the changes

    def _join_live(self, task: Task) -> None:
        if self._state is not SchedulerState.RUNNING:
            return  # stopped meanwhile: registered, never runs
        group = self._tasks.groups.setdefault(task.group.name, task.group)
        task.group = group
        task.telemetry.on_full = self._background.fold_soon
        task.telemetry.on_anomaly = self._on_telemetry_anomaly
        if self._wakes.probe is not None and self._mode is not DispatchMode.LEGACY:  # split
            task.telemetry.journal = self._wakes.journal
        name, period, offset = task.name, task.period_ns, task.offset_ns
        fields: dict[str, Any]
        if period and self._mode is not DispatchMode.LEGACY:  # the common case first
            grid = self._grid_of(group)
            index = task.grid_index = grid.add(period, offset, after_ns=self._now())
            group.cyclic[index] = task
            self._lattice_in(period, offset)
            fields = {
                "task": name,
                "group": group.name,
                "kind": "cyclic",
                "period_ns": period,
                "offset_ns": offset,
                "first_slot_ns": grid.next_of(index),
            }
        elif period:
            task.group = Group(f"legacy:{name}", legacy=True)
            task.group.cyclic[0] = task
            self._arm_legacy(task)
            fields = {"task": name, "group": group.name, "kind": "cyclic"}
            fields.update(period_ns=period, offset_ns=offset)
        else:
            fields = {"task": name, "group": group.name, "kind": "event"}
            fields.update(period_ns=0, offset_ns=0)
            if task.fd is not None:
                self._loop.add_reader(task.fd, self._on_fd_ready, task)
            if task.pending:
                task.pending = False
                self._fire(task)
        self._events.defer("info", "task_added", fields)
        if task.replica is not None and self._replica is not None:
            self._replica.wake()  # placed in the background's next round

    def _leave_live(self, task: Task, cancel: bool, box: list[Future]) -> None:
        self._removing.add(task)
        task.removal = box.pop()  # out of the box: no reference to it is left behind
        if self._state is not SchedulerState.RUNNING:
            self._removed(task)  # the scheduler's own account is final
            return
        at = self._now()
        group = task.group
        if task.period_ns:
            handle = self._legacy_handles.pop(task, None)
            if handle is not None:
                handle.cancel()
            grid = group.grid
            if grid is not None and task.grid_index in grid:
                skipped, paused = grid.remove(task.grid_index, at)
                del group.cyclic[task.grid_index]
                self._lattice_out(task.period_ns, task.offset_ns)
                self._account_left(task, skipped, paused)
        else:
            for trigger in task.triggers:
                trigger._detach(self, task)
            if task.fd is not None and not task.paused:
                self._loop.remove_reader(task.fd)
            if task in group.pending:
                group.pending.remove(task)
        if task.run_task is not None and cancel:
            task.run_task.cancel()
        if task not in group.phase:  # else its run is accounted at the barrier first
            self._removed(task, at)

    def _removed(self, task: Task, at: int | None = None) -> None:
        """The removed task's last run is accounted: its final window, stats, event.

        The final ``TaskStats`` (folding the buffered runs, three summaries, the drift)
        is the dearest part of a change; it is not made for a future no one can see (see
        ``_unobserved``). The ``task_removed`` totals come from the counters, the same
        either way.
        """
        self._removing.discard(task)
        if task.replica is not None and self._replica is not None:
            self._replica.drop(task)  # its grant goes back (with its last slot)
        future: Future | None = task.removal
        task.removal = None
        if future is not None and (future.done() or _unobserved(future)):
            future = None
        self._account_left(task)
        self._events.flush_window_of(task.telemetry)
        telemetry = task.telemetry
        self._events.defer(
            "info",
            "task_removed",
            {
                "task": task.name,
                "at_ns": self._now() if at is None else at,
                "cycles": telemetry.runs,
                "skipped_slots": telemetry.skipped + task.pending_skips,
                "paused_slots": telemetry.paused + self._paused_now(task),
            },
        )
        if future is not None:
            future.set_result(self._task_stats(task))
        self._events.forget(task.name)
        self._removals += 1
        if self._removals >= 1024 and self._removals >= len(self._tasks.by_name):
            self._shrink()

    def _shrink(self) -> None:
        """After many removals: copy the tables, so memory returns to what the set needs."""
        self._removals = 0
        self._tasks.shrink()
        self._live_gcd.shrink()
        self._events.shrink()
        for group in self._tasks.groups.values():
            group.cyclic = dict(group.cyclic)
            if group.grid is not None:
                group.grid.shrink()

    def _pause_live(self, task: Task) -> None:
        if task.paused or task.removed or self._state is not SchedulerState.RUNNING:
            return
        at = self._now()
        task.paused = task.held = task.disabled = True
        first = None
        grid = task.group.grid
        if task.period_ns:
            handle = self._legacy_handles.pop(task, None)
            if handle is not None:
                handle.cancel()
            if grid is not None and task.grid_index in grid:
                task.pending_skips += grid.pause(task.grid_index, at)
                first = grid.next_of(task.grid_index)
        elif task.fd is not None:
            self._loop.remove_reader(task.fd)
        self._events.defer(
            "info", "task_paused", {"task": task.name, "at_ns": at, "first_slot_ns": first}
        )

    def _resume_live(self, task: Task) -> None:
        if not task.paused or task.removed or self._state is not SchedulerState.RUNNING:
            return
        at = self._now()
        task.paused = task.held = False
        paused, first = 0, None
        grid = task.group.grid
        if task.period_ns:
            if task.group.legacy:
                if task.run_task is None:
                    self._arm_legacy(task)
            elif grid is not None and task.grid_index in grid:
                paused = grid.resume(task.grid_index, at)
                first = grid.next_of(task.grid_index)
                task.pending_paused += paused
        elif task.fd is not None:
            self._loop.add_reader(task.fd, self._on_fd_ready, task)
        # the next run hands the skipped and paused slots over (see Dispatcher._submit)
        task.disabled = (
            task.fault_state == "disabled"
            or bool(task.pending_skips)
            or bool(task.pending_paused)
            or task.parked
        )
        self._events.defer(
            "info",
            "task_resumed",
            {"task": task.name, "at_ns": at, "first_slot_ns": first, "paused_slots": paused},
        )

    def _retime_live(self, task: Task, period: int, offset: int) -> None:
        if task.removed or self._state is not SchedulerState.RUNNING:
            return
        if task in task.group.phase:  # a run in flight: the new lattice starts after it
            task.waiting_change = (period, offset)
            return
        task.waiting_change = None
        at = self._now()
        old_period, old_offset = task.period_ns, task.offset_ns
        first = None
        grid = task.group.grid
        skipped = paused = 0
        if task.group.legacy:
            handle = self._legacy_handles.pop(task, None)
            if handle is not None:
                handle.cancel()
        elif grid is not None:
            skipped, paused = grid.retime(task.grid_index, period, offset, after_ns=at)
            first = grid.next_of(task.grid_index)
            self._lattice_out(old_period, old_offset)
            self._lattice_in(period, offset)
        self._account_left(task, skipped, paused)  # the old segment's last slots, then
        self._events.flush_window_of(task.telemetry)  # its last window, with them
        if task.replica is not None and self._replica is not None:
            self._replica.retimed(task, at)  # the old lattice's slots end here
        task.period_ns, task.offset_ns = period, offset
        task.telemetry.new_segment(period, task.budget_ns or period)
        if task.group.legacy and not task.paused:
            self._arm_legacy(task)
        self._events.defer(
            "info",
            "task_rescheduled",
            {
                "task": task.name,
                "period_ns": period,
                "offset_ns": offset,
                "first_slot_ns": first,
                "segment": task.telemetry.segment,
                "old_period_ns": old_period,
                "old_offset_ns": old_offset,
            },
        )

    def _after_barrier(self, task: Task) -> None:
        """A run that waited for its barrier is accounted: what waited for it, now."""
        if task.removal is not None:
            self._removed(task)
        elif task.waiting_change is not None:
            self._retime_live(task, *task.waiting_change)

    # -- helpers

    def _account_left(self, task: Task, skipped: int = 0, paused: int = 0) -> None:
        """Slots a task will not report with a run any more: into its account now."""
        skipped += task.pending_skips
        paused += task.pending_paused
        task.pending_skips = task.pending_paused = 0
        if skipped:
            task.telemetry.add_skipped(skipped)
        task.telemetry.add_paused(paused)

    def _paused_now(self, task: Task) -> int:
        """Paused slots not in the telemetry yet: handed to the next run, or a pause going on."""
        if not task.telemetry.anchored:
            return 0  # slots before a segment's first run do not count
        paused = task.pending_paused
        grid = task.group.grid
        if task.paused and grid is not None and task.grid_index in grid:
            paused += grid.paused_slots(task.grid_index, self._now())
        return paused

    def _task_stats(self, task: Task) -> TaskStats:
        stats = task.telemetry.stats(
            task.fault_state or "ok",
            task.consecutive_faults,
            paused_slots=self._paused_now(task),
            paused=task.paused,
        )
        if task.pending_skips:  # skipped while disabled, reported with its next run
            stats = dataclasses.replace(
                stats, skipped_slots=stats.skipped_slots + task.pending_skips
            )
        if task.replica is not None:  # a "one" task (see _replica.placement)
            owner, standby, handover = self._replica_counts(task)
            stats = dataclasses.replace(
                stats, owner=owner, standby_slots=standby, handover_slots=handover
            )
        return stats

    def _replica_counts(self, task: Task) -> tuple[bool, int, int]:
        """A "one" task's ``(owner, standby_slots, handover_slots)`` now."""
        replica = task.replica
        return replica.state in ("granted", "running"), replica.standby, replica.handover

    def _new_timer(self) -> MasterTimer:
        factory = self._timer_factory or functools.partial(default_master_timer, self._now)
        return factory()

    def _grid_of(self, group: Group) -> GridTimer:
        if group.grid is None:
            assert self._epoch_ns is not None
            group.grid = GridTimer(self._epoch_ns, [])
            self._grid_groups.append(group)
        return group.grid

    def _lattice_in(self, period: int, offset: int) -> None:
        self._live_gcd.add(period)
        if offset:
            self._live_gcd.add(offset)
        self._follow_base()

    def _lattice_out(self, period: int, offset: int) -> None:
        self._live_gcd.remove(period)
        if offset:
            self._live_gcd.remove(offset)
        self._follow_base()

    def _follow_base(self) -> None:
        """Re-arm the master timer when the base period changed (absolute, same epoch)."""
        base = self._live_gcd.gcd
        if base == self._base_ns or self._epoch_ns is None:
            return
        self._base_ns = base
        self._background.budget_ns = min(max(base // 4, 50_000), 1_000_000) if base else 250_000
        epoch, now = self._epoch_ns, self._now()
        if base:
            first, interval = epoch + (max(now - epoch, 0) // base + 1) * base, base
        else:
            first, interval = (self._end_ns if self._end_ns < FOREVER else NEVER_NS), 0
        self._tick_origin_ns, self._ticks = first - base, 0
        timer = self._timer
        rearm = getattr(timer, "rearm", None)
        armed = self._armed_first(first)  # a lead follows the new base (see _wake._lead)
        if rearm is not None:
            rearm(armed, interval)
        else:  # a timer that cannot re-arm: a fresh one from the factory
            if timer is not None:
                timer.close()
            timer = self._new_timer()
            timer.start(self._loop, self._wake_callback(), armed, interval)
            self._timer, self._drain = timer, timer.drain
        # A slot already due (the old timer's wake was dropped): serve it now.
        for group in self._grid_groups:
            grid = group.grid
            if grid is not None and not group.open:
                deadline = grid.next_deadline_ns()
                if deadline is not None and deadline <= now:
                    self._call_soon(self._resume_group, group)
