"""Window summaries: taken task by task in slices, each task once per window."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import pytest
import structlog

import gridtick
from gridtick._record._log import FOREVER, EventLog
from gridtick._record._telemetry import TaskTelemetry
from gridtick.testing import VirtualTime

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
            deadline = tnow() + 250
            more = log.flush_windows_while(telemetries, lambda d=deadline: tnow() < d)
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
        assert log.flush_windows_while(telemetries, lambda: False)  # one done, three left
        for telemetry in telemetries:  # runs after the window ended
            telemetry.record(2 * P + 10, 2 * P + 20, 0, 10, 0, False, False)
        log.flush_windows(telemetries)
    windows = [(e["task"], e["cycles"]) for e in logs if e["event"] == "cycle_window"]
    # t0's first window closed before its second run; the others' took it in
    assert windows == [("t0", 1), ("t1", 2), ("t2", 2), ("t3", 2), ("t0", 1)]


async def _summaries_costing(
    monkeypatch: pytest.MonkeyPatch, cost_ns: int
) -> tuple[gridtick.Scheduler, list[dict[str, Any]], list[int]]:
    """Three 1 kHz tasks, windows every 50 ms, each summary taking ``cost_ns`` of (virtual)
    CPU time; the instants the summaries were taken at."""
    vt = VirtualTime(wake_latency_ns=20_000)
    taken: list[int] = []
    take_window = TaskTelemetry.take_window

    def costly(self: TaskTelemetry, start_ns: int, end_ns: int) -> Any:
        taken.append(vt.now_ns())
        vt.consume(cost_ns)
        return take_window(self, start_ns, end_ns)

    monkeypatch.setattr(TaskTelemetry, "take_window", costly)
    sched = vt.scheduler(log_window=0.05)
    for name in ("a", "b", "c"):
        sched.add_cyclic(lambda: None, period_ns=P, name=name)
    with structlog.testing.capture_logs() as logs:
        await vt.run(sched, 200 * P)
    return sched, logs, taken


@pytest.mark.asyncio
async def test_window_summaries_never_run_through_a_tick(monkeypatch: pytest.MonkeyPatch) -> None:
    """Summaries of 0.6 ms each, three per window: one per tick gap, and no tick waits
    (back to back, the three held the loop 1.8 ms and a tick waited 0.8 ms per window)."""
    sched, logs, taken = await _summaries_costing(monkeypatch, 600_000)
    windows = [e for e in logs if e["event"] == "cycle_window"]
    assert len(windows) == 4 * 3  # 200 ms: three windows while running, one at stop
    assert {(w["task"], w["skipped"]) for w in windows} == {(t, 0) for t in "abc"}
    stats = sched.stats().values()
    assert [s.skipped_slots for s in stats] == [0, 0, 0]
    assert {s.lateness.max_ns for s in stats} == {20_000}  # no tick waited behind one
    assert not [e for e in logs if e["event"] == "loop_stalled"]
    running = taken[: 3 * 3]  # the final account at stop takes what is left at once
    gaps = {(t - 1_000_000_000) // P for t in running}  # the tick gap each was taken in
    assert len(gaps) == len(running)  # never two in one gap


@pytest.mark.asyncio
async def test_cheap_window_summaries_go_in_one_pass(monkeypatch: pytest.MonkeyPatch) -> None:
    """Summaries that fit in the room before the next tick are all taken in one gap."""
    _, logs, taken = await _summaries_costing(monkeypatch, 50_000)
    assert len([e for e in logs if e["event"] == "cycle_window"]) == 12
    window = taken[:3]
    assert len({(t - 1_000_000_000) // P for t in window}) == 1


@pytest.mark.asyncio
async def test_a_summary_folds_the_buffered_runs_in_pieces_first(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """With 900 runs buffered at the window's end (no background fold here), each costing
    2 µs to fold, the summary's fold goes in pieces of its own, spread over tick gaps:
    the summary itself finds less than a piece, and no tick waits behind them."""
    from gridtick._core import _upkeep
    from gridtick._record import _telemetry

    vt = VirtualTime(wake_latency_ns=20_000)
    monkeypatch.setattr(_upkeep.Background, "fold_soon", lambda self, telemetry: None)
    piece = TaskTelemetry.fold_piece
    pieces: list[int] = []

    def costly_piece(self: TaskTelemetry) -> bool:
        due = len(self._starts) + len(self._sp_nom) + len(self._lat)
        pieces.append(vt.now_ns())
        vt.consume(2_000 * min(due, _telemetry._PIECE))
        return piece(self)

    found: list[int] = []
    take_window = TaskTelemetry.take_window

    def seen(self: TaskTelemetry, start_ns: int, end_ns: int) -> Any:
        found.append(len(self._starts) + len(self._lat))
        return take_window(self, start_ns, end_ns)

    monkeypatch.setattr(TaskTelemetry, "fold_piece", costly_piece)
    monkeypatch.setattr(TaskTelemetry, "take_window", seen)
    sched = vt.scheduler(log_window=0.9)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt.run(sched, 1000 * P)
    assert found[0] == 0  # the window's 900 runs were folded before it, in pieces
    during = [t for t in pieces if t < 1_000_000_000 + 1000 * P]
    gaps = {(t - 1_000_000_000) // P for t in during}  # the tick gaps the pieces went in
    assert len(gaps) >= 900 // _telemetry._PIECE  # ~0.5 ms each: not two in one gap
    stats = sched.stats()["t"]
    assert stats.skipped_slots == 0 and stats.lateness.max_ns == 20_000


async def _busy_loop_windows(
    monkeypatch: pytest.MonkeyPatch, run_ns: int = 80_000
) -> tuple[Any, list[dict[str, Any]]]:
    """Ten 1 kHz tasks whose runs take ``run_ns`` each (80 µs: after a wake's runs the next
    slot is always nearer than a fold budget, 250 µs, so background work never finds
    room). Summaries take 20 µs each; windows every 10 ms, 200 ms run."""
    vt = VirtualTime(wake_latency_ns=20_000)
    take_window = TaskTelemetry.take_window

    def costly(self: TaskTelemetry, start_ns: int, end_ns: int) -> Any:
        vt.consume(20_000)
        return take_window(self, start_ns, end_ns)

    monkeypatch.setattr(TaskTelemetry, "take_window", costly)
    sched = vt.scheduler(log_window=0.01)
    for i in range(10):
        sched.add_cyclic(lambda: vt.consume(run_ns), period_ns=P, name=f"t{i}")
    with structlog.testing.capture_logs() as logs:
        await vt.run(sched, 200 * P)
    return sched, [e for e in logs if e["event"] == "cycle_window"]


@pytest.mark.asyncio
async def test_windows_keep_their_cadence_when_the_loop_never_has_room(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A loop that never has room for a summary step still writes a window every window
    length: once a window is a window length overdue, its steps go on without room for a
    fold budget per wake (one step per wake took 3 windows' time per window)."""
    sched, windows = await _busy_loop_windows(monkeypatch)
    spans = [w["window_end_ns"] - w["window_start_ns"] for w in windows if w["task"] == "t0"]
    # 10 ms and the 2 ms it took to be overdue (one step per wake: 1 window in 200 ms)
    assert spans[:-1] == [11_820_000] + [12 * P] * 14  # the last one is cut by the stop
    assert {s.skipped_slots for s in sched.stats().values()} == {0}


@pytest.mark.asyncio
async def test_windows_keep_their_cadence_when_phases_run_back_to_back(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Phases longer than the period (ten 110 µs runs per 1 ms slot) start one after the
    other, not at timer wakes: each such start hands back the held background work as a
    wake does, so the windows still come every window length."""
    _, windows = await _busy_loop_windows(monkeypatch, 110_000)
    spans = [w["window_end_ns"] - w["window_start_ns"] for w in windows if w["task"] == "t0"]
    # (held until timer wakes, which back-to-back phases leave out: 1 window in 200 ms)
    assert spans[:-1] == [13_120_000] + [14_500_000] * 12  # the last one is cut by the stop
