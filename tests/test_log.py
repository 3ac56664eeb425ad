"""Window summaries: taken task by task in slices, each task once per window."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import structlog

from gridtick._log import FOREVER, EventLog
from gridtick._telemetry import TaskTelemetry

P = 1_000_000


def _clock() -> Callable[[], int]:
    """A telemetry clock that moves 100 ns per read."""
    reads = itertools.count(0, 100)
    return lambda: next(reads)


def _ran_once(n: int) -> list[TaskTelemetry]:
    telemetries = [TaskTelemetry(f"t{i}", P) for i in range(n)]
    for telemetry in telemetries:
        telemetry.record(P + 10, P + 20, 0, 10, 0, False, False)
    return telemetries


def test_window_summaries_are_taken_in_slices_each_task_once() -> None:
    """A budget of a few clock reads spreads one window's summaries over several passes:
    every task is summarized once, all with the window's end, and the next window is set
    only when the last one is done."""
    tnow = _clock()
    with structlog.testing.capture_logs() as logs:
        log = EventLog(None, "s", 10_000, tnow)
        log.start(lambda: None)
        telemetries = _ran_once(7)
        assert log.window_due(log.next_window_ns)  # what the scheduler asks after a phase
        passes, more = 0, True
        while more:
            passes += 1
            more = log.flush_windows_until(telemetries, tnow() + 250)
            # no new window is due until this one is summarized
            assert log.next_window_ns == (FOREVER if more else log.window_start_ns + 10_000)
    windows = [e for e in logs if e["event"] == "cycle_window"]
    assert passes > 2
    assert [w["task"] for w in windows] == [t.name for t in telemetries]
    assert len({(w["window_start_ns"], w["window_end_ns"]) for w in windows}) == 1
    assert all(w["cycles"] == 1 for w in windows)


def test_final_flush_finishes_the_window_in_progress_then_the_last() -> None:
    """At stop, a window half summarized is finished, then the last one is taken."""
    tnow = _clock()
    with structlog.testing.capture_logs() as logs:
        log = EventLog(None, "s", 10_000, tnow)
        log.start(lambda: None)
        telemetries = _ran_once(4)
        assert log.flush_windows_until(telemetries, 0)  # one task done, three left
        for telemetry in telemetries:  # runs after the window ended
            telemetry.record(2 * P + 10, 2 * P + 20, 0, 10, 0, False, False)
        log.flush_windows(telemetries)
    windows = [(e["task"], e["cycles"]) for e in logs if e["event"] == "cycle_window"]
    # t0's first window closed before its second run; the others' took it in
    assert windows == [("t0", 1), ("t1", 2), ("t2", 2), ("t3", 2), ("t0", 1)]
