"""The scheduler's structlog events, written outside the dispatch pass.

gridtick never configures structlog: it logs through the logger it is given
(default ``structlog.get_logger("gridtick")``), bound once at start with
``scheduler``, ``pid`` and ``host`` (``socket.gethostname()``: merged logs of
several machines keep their processes apart). Event names are stable snake_case, instants and
durations integer ``*_ns``. Nothing is written inside a phase: events are
queued and flushed in the next loop pass. Anomalies (skips, overruns,
failures, stalls) are throttled per task and kind to one per throttle
interval (the log window, or 10 s without windows); the counts in ``stats()``
and in ``cycle_window`` carry the rest.
"""

from __future__ import annotations

import collections
import os
import socket
from collections.abc import Callable, Iterable
from typing import Any

import structlog

from ._telemetry import TaskTelemetry

__all__ = ["FOREVER", "EventLog"]

FOREVER = 1 << 80  # an instant no clock reaches
_DEFAULT_THROTTLE_NS = 10 * 1_000_000_000


class EventLog:
    """Queue, throttle and window bookkeeping for one scheduler's events."""

    def __init__(
        self, logger: Any, name: str, window_ns: int, telemetry_now: Callable[[], int]
    ) -> None:
        self._base = logger
        self._name = name
        self._telemetry_now = telemetry_now  # the scheduler's telemetry clock (ns)
        self.window_ns = window_ns
        self.throttle_ns = window_ns or _DEFAULT_THROTTLE_NS
        self.log: Any = None
        """The bound logger, from ``start`` on; for events written at once (lifecycle)."""
        self._queue: collections.deque[tuple[str, str, dict[str, Any]]] = collections.deque()
        self._flush_soon: Callable[[], None] | None = None
        self._flush_scheduled = False
        self._last_logged: dict[tuple[str, str], int] = {}
        self._worst_stall_ns = 0
        self.window_start_ns = 0
        self.next_window_ns = FOREVER
        # a window being summarized, task by task: its end and the tasks still to do
        self._window_end_ns = 0
        self._window_todo: collections.deque[TaskTelemetry] = collections.deque()
        self.wake_fields: Callable[[], dict[str, int]] | None = None
        """Scheduler-wide fields every ``cycle_window`` carries (the precision wake's)."""
        self.summary_ns = 0
        """What the last window summary took (ns, telemetry clock)."""
        self._wake_values: dict[str, int] = {}

    def start(self, flush_soon: Callable[[], None]) -> None:
        """Bind the logger (so a ``structlog.configure()`` made earlier applies) and open
        the first window; ``flush_soon`` asks the loop to call ``flush`` in its next pass."""
        base = self._base if self._base is not None else structlog.get_logger("gridtick")
        self.log = base.bind(scheduler=self._name, pid=os.getpid(), host=socket.gethostname())
        self._flush_soon = flush_soon
        if self.window_ns:
            self.window_start_ns = self._telemetry_now()
            self.next_window_ns = self.window_start_ns + self.window_ns

    # -- queued events

    def defer(self, level: str, event: str, fields: dict[str, Any]) -> None:
        """Queue an event for the next loop pass."""
        self._queue.append((level, event, fields))
        if not self._flush_scheduled and self._flush_soon is not None:
            self._flush_scheduled = True
            self._flush_soon()

    def flush(self) -> None:
        """Write every queued event."""
        self._flush_scheduled = False
        queue, self._queue = self._queue, collections.deque()
        log = self.log
        if log is None:
            return
        for level, event, fields in queue:
            getattr(log, level)(event, **fields)

    def flush_while(self, go_on: Callable[[], bool]) -> bool:
        """Write queued events, the first at once, each further one while ``go_on()``;
        returns whether some are left (still queued, in order, for a later flush)."""
        self._flush_scheduled = False
        queue, log = self._queue, self.log
        if log is None:
            queue.clear()
            return False
        if queue:
            level, event, fields = queue.popleft()
            getattr(log, level)(event, **fields)
        while queue:
            if not go_on():
                return True
            level, event, fields = queue.popleft()
            getattr(log, level)(event, **fields)
        return False

    # -- throttled anomalies

    def _throttled(self, key: tuple[str, str]) -> bool:
        now = self._telemetry_now()
        last = self._last_logged.get(key)
        if last is not None and now - last < self.throttle_ns:
            return True
        self._last_logged[key] = now
        return False

    def forget(self, task: str) -> None:
        """A task is gone: drop its throttle state (a re-added name starts afresh)."""
        for event in ("slot_skipped", "task_overrun", "task_failed", "on_cycle_failed"):
            self._last_logged.pop((task, event), None)

    def shrink(self) -> None:
        """Copy the throttle table: a dict keeps its size after deletions, a copy does not."""
        self._last_logged = dict(self._last_logged)

    def anomaly(self, task: str, event: str, **fields: Any) -> None:
        """``slot_skipped``, ``task_overrun``, ...: the first per task and interval."""
        if not self._throttled((task, event)):
            self.defer("warning", event, {"task": task, **fields})

    def task_failed(self, task: str, index: int, exc: BaseException) -> None:
        """A task's body raised: its traceback, the first per task and interval."""
        if not self._throttled((task, "task_failed")):
            self.defer(
                "error",
                "task_failed",
                {"task": task, "index": index, "error": repr(exc), "exc_info": exc},
            )

    def loop_congested(self, loop_ns: int, host_ns: int, congested: int) -> None:
        """A wake that waited mostly behind other callbacks: the first per interval."""
        if not self._throttled(("", "loop_congested")):
            self.defer(
                "warning",
                "loop_congested",
                {"loop_ns": loop_ns, "host_ns": host_ns, "congested_wakes": congested},
            )

    def loop_stalled(
        self,
        blocked_ns: int,
        missed_ticks: int,
        stalls: int,
        parts: tuple[int, int] | None = None,
    ) -> None:
        """The loop was blocked past a tick. A stall longer than the last one logged is
        logged even inside the interval: the worst must not hide behind a small one.
        ``parts``: the wake's ``(host, loop)`` parts, where measured (see ``_congestion``)."""
        key = ("", "loop_stalled")
        worse = blocked_ns > self._worst_stall_ns
        if self._throttled(key) and not worse:
            return
        self._last_logged[key] = self._telemetry_now()
        self._worst_stall_ns = blocked_ns
        fields = {"blocked_ns": blocked_ns, "missed_ticks": missed_ticks, "stalls": stalls}
        if parts is not None:
            fields["host_ns"], fields["loop_ns"] = parts
        self.defer("warning", "loop_stalled", fields)

    # -- windows

    def window_due(self, now_ns: int) -> bool:
        """Whether the window has ended at ``now_ns`` (once: until ``flush_windows``)."""
        if now_ns < self.next_window_ns:
            return False
        self.next_window_ns = FOREVER
        return True

    def window_overdue(self, now_ns: int) -> bool:
        """Whether a window is being summarized that ended a window length or more before
        ``now_ns`` (the next one would be due already)."""
        return bool(self._window_todo) and now_ns - self._window_end_ns >= self.window_ns

    def flush_windows(self, telemetries: Iterable[TaskTelemetry]) -> None:
        """One ``cycle_window`` per task with runs (or skips) since the last window, at once.

        For the final account at stop: a window still being summarized is finished first.
        """
        if not self.window_ns or self.log is None:
            return
        if self._window_todo:
            self.flush_windows_while((), _always)  # the window in progress
        self.flush_windows_while(telemetries, _always)

    def flush_window_of(self, telemetry: TaskTelemetry) -> None:
        """One task's ``cycle_window`` up to now (its segment or its life ends): taken at
        once, queued behind the events already queued and written with them."""
        if not self.window_ns or self.log is None:
            return
        window = telemetry.take_window(self.window_start_ns, self._telemetry_now())
        if window is not None:
            wake = self.wake_fields() if self.wake_fields is not None else {}
            self.defer("info", "cycle_window", {"task": telemetry.name, **window, **wake})

    def flush_windows_while(
        self,
        telemetries: Iterable[TaskTelemetry],
        go_on: Callable[[], bool],
        ready: Callable[[TaskTelemetry], bool] = lambda telemetry: True,
    ) -> bool:
        """Summarize the window that ended, task by task: the first step at once, each
        further one while ``go_on()`` (asked after each step).

        A step is a task's summary, or, when ``ready(telemetry)`` says it did some of
        the work first and the task is not ready yet, that work (a piece of its fold);
        ``summary_ns`` keeps what the last summary cost.

        The window ends when the first call is made (``telemetries`` is read then);
        every task's summary carries that end, and counts the runs accounted by the
        time its own summary is taken. Returns whether tasks are left, for a later call:
        a summary folds the task's runs and computes its statistics (about a
        millisecond for a 1 kHz task on a slow machine), so summarizing them all at
        once would run through ticks.
        """
        if not self.window_ns or self.log is None:
            return False
        if self._queue:
            self.flush()  # events queued before the windows come first
        todo = self._window_todo
        if not todo:
            self._window_end_ns = self._telemetry_now()
            todo.extend(telemetries)
            self._wake_values = self.wake_fields() if self.wake_fields is not None else {}
        start, end = self.window_start_ns, self._window_end_ns
        wake = self._wake_values
        while todo:
            telemetry = todo[0]
            if ready(telemetry):
                todo.popleft()
                began = self._telemetry_now()
                window = telemetry.take_window(start, end)
                if window is not None:
                    self.log.info("cycle_window", task=telemetry.name, **window, **wake)
                self.summary_ns = self._telemetry_now() - began
            if todo and not go_on():
                return True
        self.window_start_ns = end
        self.next_window_ns = end + self.window_ns
        return False


def _always() -> bool:
    return True
