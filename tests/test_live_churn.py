"""The live task set under churn, on virtual time: batched changes, cheap removals."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
import structlog
from structlog.testing import CapturingLogger, capture_logs

import gridtick
from gridtick._record._telemetry import TaskTelemetry
from gridtick.testing import VirtualTime

pytestmark = pytest.mark.asyncio

P = 1_000_000  # 1 ms


async def _removal(keep: str) -> tuple[list[dict[str, Any]], gridtick.TaskStats | None]:
    """A 1 ms task "t" runs at 1..4 ms, is paused at 4.5 ms, and a body removes it at
    7.5 ms (the change is applied right after the pass); the future ``remove`` returns
    is kept ("future"), dropped ("drop") or dropped with a done callback ("callback")."""
    vt = VirtualTime()
    sched = vt.scheduler()
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    kept: list[asyncio.Future[gridtick.TaskStats]] = []

    def changer() -> None:
        now = vt.now_ns() - (sched.epoch_ns or 0)
        if now == 4 * P + P // 2:
            sched.pause("t")
        elif now == 7 * P + P // 2:
            future = sched.remove("t")
            if keep == "future":
                kept.append(future)  # type: ignore[arg-type]
            elif keep == "callback":
                future.add_done_callback(lambda f: kept.append(f))  # type: ignore[arg-type]
            del future

    sched.add_cyclic(changer, period_ns=P, offset_ns=P // 2, name="changer", group="changes")
    with capture_logs() as logs:
        await sched.__aenter__()
        assert sched.epoch_ns is not None
        await vt.advance_to(sched.epoch_ns + 9 * P)
        await sched.__aexit__(None, None, None)
    removed = [e for e in logs if e["event"] == "task_removed"]
    return removed, (kept[0].result() if kept else None)


async def test_a_dropped_remove_future_logs_the_same_totals() -> None:
    """Removed with its future dropped, a task logs the same final totals as with it kept."""
    with_future, stats = await _removal("future")
    without, none = await _removal("drop")
    assert none is None and stats is not None
    assert (stats.cycles, stats.skipped_slots, stats.paused_slots) == (4, 0, 3)
    assert len(with_future) == len(without) == 1
    event = with_future[0]
    assert (event["cycles"], event["skipped_slots"], event["paused_slots"]) == (4, 0, 3)
    keys = ("task", "cycles", "skipped_slots", "paused_slots")
    assert {k: event[k] for k in keys} == {k: without[0][k] for k in keys}


async def test_a_dropped_future_with_a_done_callback_still_resolves() -> None:
    """A future dropped after ``add_done_callback`` still resolves, with the final stats."""
    logged, stats = await _removal("callback")
    assert stats is not None
    assert (stats.cycles, stats.skipped_slots, stats.paused_slots) == (4, 0, 3)
    assert logged[0]["cycles"] == 4


async def test_no_final_stats_are_made_for_a_future_no_one_holds(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The final TaskStats (the dearest part of a removal) is made only for a visible future."""
    made: list[str] = []
    stats = TaskTelemetry.stats

    def counting(self: TaskTelemetry, *args: Any, **kwargs: Any) -> gridtick.TaskStats:
        made.append(self.name)
        return stats(self, *args, **kwargs)

    monkeypatch.setattr(TaskTelemetry, "stats", counting)
    await _removal("drop")
    assert "t" not in made
    await _removal("future")
    assert made.count("t") == 1


class SlowTrigger(gridtick.Trigger):
    """A trigger whose detaching takes 50 µs of (virtual) loop time."""

    __slots__ = ("vt",)

    def __init__(self, vt: VirtualTime) -> None:
        super().__init__()
        self.vt = vt

    def _detach(self, scheduler: Any, task: Any) -> None:
        self.vt.consume(50_000)
        super()._detach(scheduler, task)


async def test_a_burst_of_changes_yields_to_the_next_slot_in_order() -> None:
    """Ten removals asked for in one pass at 1.5 ms, each 50 µs of loop work: those that
    fit before the fold budget (125 µs before slot 2) are applied at once, the rest after
    slot 2's runs started, in the order asked; slot 2 is not delayed."""
    vt = VirtualTime()
    sched = vt.scheduler()
    starts: list[int] = []
    sched.add_cyclic(lambda: starts.append(vt.now_ns()), period_ns=P, name="control")
    trigger = SlowTrigger(vt)
    names = [f"e{k}" for k in range(10)]
    for name in names:
        sched.add_event(lambda: None, trigger, name=name)

    def changer() -> None:
        if vt.now_ns() - (sched.epoch_ns or 0) == P + P // 2:
            for name in names:
                sched.remove(name)

    sched.add_cyclic(changer, period_ns=P, offset_ns=P // 2, name="changer", group="changes")
    with capture_logs() as logs:
        await sched.__aenter__()
        epoch = sched.epoch_ns
        assert epoch is not None
        await vt.advance_to(epoch + 3 * P)
        await sched.__aexit__(None, None, None)
    assert [t - epoch for t in starts] == [P, 2 * P, 3 * P]  # on time
    removed = [e for e in logs if e["event"] == "task_removed"]
    assert [e["task"] for e in removed] == names  # in the order asked
    # applied at 1.5 ms + 50 µs each while the next slot is at least 125 µs away
    at = [e["at_ns"] - epoch for e in removed]
    assert at[:8] == [P + P // 2 + 50_000 * k for k in range(8)]
    assert all(a >= 2 * P for a in at[8:])  # after slot 2's runs started
    assert sched.stats()["control"].lateness.max_ns == 0


async def test_a_burst_of_log_events_yields_to_the_next_slot_in_order() -> None:
    """Ten task_removed events queued at 1.5 ms, each 50 µs to write: those that fit
    before the fold budget are written at once, the rest after slot 2's runs started."""
    vt = VirtualTime()
    written: list[tuple[str, str, int]] = []

    def slow_writer(_: Any, __: str, event_dict: Any) -> Any:
        if event_dict["event"] == "task_removed":
            written.append((event_dict["event"], event_dict["task"], vt.now_ns()))
            vt.consume(50_000)
        return event_dict

    logger = structlog.wrap_logger(CapturingLogger(), processors=[slow_writer])
    sched = vt.scheduler(logger=logger)
    starts: list[int] = []
    sched.add_cyclic(lambda: starts.append(vt.now_ns()), period_ns=P, name="control")
    names = [f"e{k}" for k in range(10)]
    for name in names:
        sched.add_event(lambda: None, gridtick.Trigger(), name=name)

    def changer() -> None:
        if vt.now_ns() - (sched.epoch_ns or 0) == P + P // 2:
            for name in names:
                sched.remove(name)

    sched.add_cyclic(changer, period_ns=P, offset_ns=P // 2, name="changer", group="changes")
    await sched.__aenter__()
    epoch = sched.epoch_ns
    assert epoch is not None
    await vt.advance_to(epoch + 3 * P)
    await sched.__aexit__(None, None, None)
    assert [t - epoch for t in starts] == [P, 2 * P, 3 * P]  # on time
    assert [task for _, task, _ in written] == names  # in the order queued
    at = [t - epoch for _, _, t in written]
    assert at[:8] == [P + P // 2 + 50_000 * k for k in range(8)]
    assert all(a >= 2 * P for a in at[8:])  # after slot 2's runs started
