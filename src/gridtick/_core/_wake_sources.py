"""The wakes besides the master timer's: LEGACY's relative timer and event triggers.

LEGACY arms ``loop.call_at`` with a relative timeout per task (``RelativeTimer``),
re-armed after each run, exactly as naive code does, so that it drifts and the
comparison shows it. An event task is woken by ``Trigger.fire`` (the loop's
thread), ``Trigger.fire_threadsafe`` (any thread: one wake in flight per task)
or its file descriptor becoming readable; fires merge until the task runs, and
the pending tasks of a group start a phase of their own once its barrier is
closed (``Dispatcher._start_phase``).
"""

from __future__ import annotations

import asyncio
import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

from .._modes import SchedulerState
from ._eager import enter_task, leave_task
from ._upkeep import Upkeep, loop_callback

if TYPE_CHECKING:
    from ._dispatch import Group
    from ._task import Task

__all__ = ["RelativeTimer", "WakeSources"]


class RelativeTimer:
    """LEGACY's wake: ``loop.call_at(loop.time() + delay)``, exactly that naive."""

    __slots__ = ("_loop",)

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def call_later(self, delay_ns: int, callback: Callable[[], None]) -> asyncio.TimerHandle:
        loop = self._loop
        return loop.call_at(loop.time() + delay_ns / 1e9, callback)


class WakeSources(Upkeep):
    """LEGACY's per-task wakes and the event tasks' fires (see the module docstring)."""

    def _submit(
        self, task: Task, skipped: int, late_by: int | None, nominal: int, start: int
    ) -> int:
        raise NotImplementedError

    def _start_phase(self, group: Group, now: int) -> None:
        raise NotImplementedError

    def _close_barrier(self, group: Group, now_tns: int) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ LEGACY

    def _arm_legacy(self, task: Task) -> None:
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
            end = self._submit(task, 0, None, 0, self._tnow())
        finally:
            leave_task(loop, self._stand_in)
        group.open -= 1
        if not group.open:
            self._close_barrier(group, end)

    # ------------------------------------------------------------------ events

    def _fire(self, task: Task) -> None:
        if task.pending or task.held:
            return  # merged with a fire not yet served, or paused, or removed
        task.pending = True
        task.fire_ns = self._tnow()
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
        for group in self._groups.values():  # event tasks stay in their groups in LEGACY too
            if group.pending and not group.open:
                self._start_phase(group, now)
