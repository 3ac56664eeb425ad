"""Clock steps on the realtime timebase: measured, re-anchored by slot index, logged.

The rules are the timebase's (``_wake._timebase``, its theory of operation): a forward
step skips the slots it jumped over, a backward one holds each task at its next slot not
yet served, a run in flight keeps its start's clock. ``ClockSteps`` is made only on the
realtime timebase; it works on the dispatch pass it is given (its grids, its master
timer) and owns the count of steps and the runs in flight across one.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .._exceptions import ConfigurationError
from .._wake._timer import NEVER_NS
from ._dispatch import Dispatcher

if TYPE_CHECKING:
    from .._wake._timebase import WallClock
    from ._live import LiveSet
    from ._task import Task

__all__ = ["ClockSteps"]


class ClockSteps:
    """The realtime timebase's step handling (see the module docstring)."""

    def __init__(self, wall: WallClock, dispatch: LiveSet) -> None:
        self.wall = wall
        self.count = 0  # steps handled so far
        self._dispatch = dispatch
        self._stepped_runs: dict[Task, int] = {}  # runs in flight across a step: the step

    def arm(self, timer: Any) -> None:
        """At start: hook the master timer's step report, and the end of suspended runs."""
        if not hasattr(timer, "on_clock_step"):
            raise ConfigurationError(
                "`timer` must make a master timer that reports clock steps (an "
                f"`on_clock_step` attribute) with timebase 'realtime' (got {timer!r})"
            )
        timer.on_clock_step = self.stepped
        # Only here: the monotonic timebase keeps Dispatcher._finish, unwrapped.
        self._dispatch._finish = self.finish  # type: ignore[method-assign]

    def stepped(self) -> None:
        """The master timer's read failed with ECANCELED: the realtime clock was stepped."""
        wall, dispatch = self.wall, self._dispatch
        step = wall.remeasure()
        at = wall.now_ns()
        self.count += 1
        skipped = 0
        if step > 0:  # forward: the slots jumped over are skipped (counted, never run)
            for group in dispatch._grid_groups:
                grid = group.grid
                if grid is not None:
                    skipped += grid.skip_through(at)
        in_flight = 0
        for task in [*dispatch._tasks.by_name.values(), *dispatch._removing]:
            if task.run_task is not None:  # its end moves back by the step (see finish)
                self._stepped_runs[task] = self._stepped_runs.get(task, 0) + step
                in_flight += 1
        self._rearm_after(at)
        groups = dispatch._grid_groups
        deadlines = [g.grid.next_deadline_ns() for g in groups if g.grid is not None]
        nxt = min((d for d in deadlines if d is not None), default=None)
        dispatch._events.defer(
            "warning",
            "clock_stepped",
            {
                "step_ns": step,
                "at_ns": at,
                "monotonic_ns": wall.monotonic_ns(),
                "slots_skipped": skipped,
                "runs_in_flight": in_flight,
                "next_slot_ns": nxt,
                "clock_steps": self.count,
            },
        )

    def _rearm_after(self, now: int) -> None:
        """The master timer on the base lattice, from its first boundary after ``now``."""
        dispatch = self._dispatch
        base = dispatch._base_ns
        timer = dispatch._timer
        if timer is None:
            return
        if base:
            first = (now // base + 1) * base  # the epoch is 0 on the realtime timebase
            dispatch._tick_origin_ns, dispatch._ticks = first - base, 0
            timer.rearm(dispatch._armed_first(first), base)  # a lead follows (see _wake._lead)
        else:
            dispatch._tick_origin_ns, dispatch._ticks = now, 0
            timer.rearm(min(dispatch._end_ns, NEVER_NS), 0)

    def finish(self, task: Task) -> None:
        """``Dispatcher._finish`` for a run that may have been in flight across a step."""
        dispatch = self._dispatch
        step = self._stepped_runs.pop(task, None)
        if step is None:
            Dispatcher._finish(dispatch, task)
            return
        task.run_end -= step  # on its start's clock: exec_ns is what it really took
        group = task.group
        group.open -= 1
        if not group.open:
            dispatch._close_barrier(group, dispatch._telemetry_now())
