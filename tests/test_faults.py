"""Fault and overrun policies, on virtual time, exactly."""

from __future__ import annotations

import asyncio
import itertools
import time

import pytest
import structlog

import gridtick
from gridtick import CycleRecord
from gridtick.testing import VirtualTime

P = 1_000_000


def failing_until(limit: int, runs: list[int]) -> object:
    def body() -> None:
        runs.append(len(runs))
        if len(runs) <= limit:
            raise RuntimeError(f"fault {len(runs)}")

    return body


@pytest.mark.asyncio
async def test_continue_is_the_default(virtual_time: VirtualTime) -> None:
    """A failing task keeps its grid; faults counted; consecutive count resets on success."""
    runs: list[int] = []
    sched = virtual_time.scheduler()
    sched.add_cyclic(failing_until(3, runs), period_ns=P, name="t")
    await virtual_time.run(sched, 6 * P)
    stats = sched.stats()["t"]
    assert (stats.cycles, stats.faults, stats.consecutive_faults, stats.fault_state) == (
        6,
        3,
        0,
        "ok",
    )


@pytest.mark.asyncio
async def test_disable_after_consecutive_faults_and_clear(virtual_time: VirtualTime) -> None:
    """'disable' takes the task out after max_faults in a row; its slots count as skipped."""
    vt = virtual_time
    runs: list[int] = []
    sched = vt.scheduler()
    sched.add_cyclic(
        failing_until(100, runs), period_ns=P, name="t", on_fault="disable", max_faults=2
    )
    with structlog.testing.capture_logs() as logs:
        async with sched:
            await vt.advance(5 * P)
            stats = sched.stats()["t"]
            assert (len(runs), stats.fault_state, stats.cycles, stats.skipped_slots) == (
                2,
                "disabled",
                2,
                3,  # slots 3, 4 and 5 while disabled
            )
            sched.clear_fault("t")
            await vt.advance(2 * P)
            sched.stop()
    stats = sched.stats()["t"]
    assert len(runs) == 4  # back in service after clear_fault, and faulting again
    assert stats.fault_state == "disabled"
    assert stats.cycles + stats.skipped_slots == 7
    assert [e["event"] for e in logs if e["event"] in ("task_disabled", "fault_cleared")] == [
        "task_disabled",
        "fault_cleared",
        "task_disabled",
    ]


@pytest.mark.asyncio
async def test_stop_policy_stops_and_raises(virtual_time: VirtualTime) -> None:
    """'stop': the first fault stops the scheduler; run() raises TaskFailedError from it."""
    runs: list[int] = []
    sched = virtual_time.scheduler()
    sched.add_cyclic(failing_until(1, runs), period_ns=P, name="t", on_fault="stop", group="a")
    sched.add_cyclic(lambda: None, period_ns=P, name="other", group="b")
    with pytest.raises(gridtick.TaskFailedError, match=r"task 't' failed") as info:
        await virtual_time.run(sched, 10 * P)
    assert isinstance(info.value.__cause__, RuntimeError)
    assert sched.state is gridtick.SchedulerState.CLOSED
    assert sched.stats()["t"].cycles == 1
    assert virtual_time.timers[0].closed


@pytest.mark.asyncio
async def test_fault_handler_runs_in_place_until_cleared(virtual_time: VirtualTime) -> None:
    """A handler stands in for the faulted task, on its grid, once per slot, until cleared."""
    vt = virtual_time
    log: list[str] = []

    def body() -> None:
        log.append("body")
        if log.count("body") == 2:
            raise RuntimeError("boom")

    async def safe_state(cycle: gridtick.Cycle) -> None:
        log.append(f"handler@{cycle.slot}")

    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(body, period_ns=P, name="t", on_fault=safe_state)
    async with sched:
        await vt.advance(4 * P)
        assert sched.stats()["t"].fault_state == "faulted"
        sched.clear_fault("t")
        await vt.advance(2 * P)
        sched.stop()
    assert log == ["body", "body", "handler@2", "handler@3", "body", "body"]
    assert [r.slot for r in records] == [0, 1, 2, 3, 4, 5]
    assert sched.stats()["t"].fault_state == "ok"


@pytest.mark.asyncio
async def test_budget_overrun_counted_and_cancelled(virtual_time: VirtualTime) -> None:
    """A run past its budget is an overrun; on_overrun='cancel' cancels it at the next tick."""
    vt = virtual_time
    finished: list[int] = []

    async def slow() -> None:
        await vt.sleep(3 * P)
        finished.append(1)

    sched = vt.scheduler()
    sched.add_cyclic(slow, period_ns=4 * P, name="slow", budget_ns=P + P // 2, on_overrun="cancel")
    await vt.run(sched, 8 * P)
    stats = sched.stats()["slow"]
    assert finished == []  # both runs (4 and 8 ms) were cancelled 1.5 ms after their start
    assert (stats.cycles, stats.overruns, stats.faults) == (2, 2, 0)
    assert stats.exec_time.max_ns == P + P // 2


@pytest.mark.asyncio
async def test_event_task_and_legacy_runs_are_cancelled_too() -> None:
    """The overrun cancel works for an event task alone in its group and in LEGACY."""
    for mode in (gridtick.DispatchMode.GRID, gridtick.DispatchMode.LEGACY):
        vt = VirtualTime()
        finished: list[str] = []
        trigger = gridtick.Trigger()

        async def slow(label: str, vt: VirtualTime = vt, finished: list[str] = finished) -> None:
            await vt.sleep(5 * P)
            finished.append(label)

        sched = vt.scheduler(mode=mode, stop_timeout=0.01)
        sched.add_event(
            lambda: slow("event"), trigger, name="ev", budget_ns=P, on_overrun="cancel"
        )
        sched.add_cyclic(lambda: slow("cyclic"), period_ns=2 * P, name="cy", on_overrun="cancel")
        async with sched:
            trigger.fire()
            await vt.advance(12 * P)
            sched.stop()  # a run in flight now is cancelled by the stop, not an overrun
        stats = sched.stats()
        assert finished == [], mode
        assert stats["ev"].overruns == 1
        assert stats["cy"].cycles >= 3
        # every run was cancelled at its period, but one still in flight at the stop
        assert stats["cy"].cycles - 1 <= stats["cy"].overruns <= stats["cy"].cycles


@pytest.mark.asyncio
@pytest.mark.parametrize("coroutine", [False, True], ids=["plain", "coroutine"])
async def test_budget_without_cancel_only_counts(
    virtual_time: VirtualTime, coroutine: bool
) -> None:
    """With a budget and the default policy, long runs finish and are counted as overruns."""
    vt = virtual_time

    def body() -> None:
        vt.consume(P // 2)

    async def async_body() -> None:
        vt.consume(P // 2)

    sched = vt.scheduler()
    sched.add_cyclic(async_body if coroutine else body, period_ns=P, name="t", budget_ns=P // 4)
    await vt.run(sched, 4 * P)
    stats = sched.stats()["t"]
    assert (stats.overruns, stats.skipped_slots) == (4, 0)


@pytest.mark.asyncio
async def test_loop_stalled_is_logged(virtual_time: VirtualTime) -> None:
    """Merged ticks (a blocked loop) log loop_stalled with how long the loop was blocked."""
    vt = virtual_time
    sched = vt.scheduler()
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with structlog.testing.capture_logs() as logs:
        async with sched:
            await vt.advance(2 * P)
            vt.consume(3 * P + 200_000)  # the loop is blocked past three ticks
            await vt.advance(P)
            sched.stop()
    stalls = [e for e in logs if e["event"] == "loop_stalled"]
    assert len(stalls) == 1
    assert (stalls[0]["missed_ticks"], stalls[0]["blocked_ns"]) == (2, 2 * P + 200_000)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"on_fault": "explode"}, r"^`on_fault` must be one of 'continue', 'disable', 'stop'"),
        ({"on_fault": 3}, r"^`on_fault` must be one of"),
        ({"on_fault": lambda a, b: None}, r"^`on_fault` must take no argument or one"),
        ({"max_faults": 0}, r"^`max_faults` must be an int >= 1 \(got 0\)$"),
        ({"budget": -1}, r"^`budget` must be positive \(got -1\)$"),
        ({"budget": 0.001, "budget_ns": 5}, r"^give at most one of `budget` and `budget_ns`"),
        ({"on_overrun": "kill"}, r"^`on_overrun` must be one of 'continue', 'cancel'"),
    ],
)
def test_bad_policy_options(kwargs: dict[str, object], message: str) -> None:
    """Bad fault and overrun options are refused; nothing registered."""
    sched = gridtick.Scheduler()
    with pytest.raises(gridtick.ConfigurationError, match=message):
        sched.add_cyclic(lambda: None, period_ns=P, name="t", **kwargs)  # type: ignore[arg-type]
    assert sched.task_names == []


def test_clear_fault_unknown_task() -> None:
    """clear_fault names the unknown task."""
    with pytest.raises(gridtick.ConfigurationError, match=r"^`name` must be a registered task"):
        gridtick.Scheduler().clear_fault("nope")


@pytest.mark.asyncio
async def test_cancelling_run_task_stops_cleanly(virtual_time: VirtualTime) -> None:
    """Cancelling the task that runs sched.run() closes the timer and the scheduler."""
    vt = virtual_time
    sched = vt.scheduler()
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    run = asyncio.get_running_loop().create_task(sched.run())
    await vt.advance(3 * P)
    run.cancel()
    with pytest.raises(asyncio.CancelledError):
        await run
    assert vt.timers[0].closed
    assert sched.state is gridtick.SchedulerState.CLOSED
    assert sched.stats()["t"].cycles == 3


@pytest.mark.asyncio
async def test_stop_awaits_in_flight_runs_then_cancels_them() -> None:
    """At stop, runs in flight get stop_timeout to finish, then are cancelled: no fault."""
    vt = VirtualTime()
    finished: list[str] = []
    done = asyncio.Event()

    async def forever() -> None:
        await asyncio.Event().wait()

    async def finishes_soon() -> None:
        await done.wait()
        finished.append("soon")

    sched = vt.scheduler(stop_timeout=0.2)
    sched.add_cyclic(forever, period_ns=P, name="forever", group="a")
    sched.add_cyclic(finishes_soon, period_ns=P, name="soon", group="b")
    async with sched:
        await vt.advance(P)
        asyncio.get_running_loop().call_later(0.02, done.set)  # within the stop timeout
        started = time.monotonic()
        sched.stop()  # both runs are in flight
    waited = time.monotonic() - started
    stats = sched.stats()
    assert finished == ["soon"]
    assert 0.15 <= waited < 2  # waited for the other one up to stop_timeout
    assert (stats["forever"].cycles, stats["forever"].faults) == (1, 0)
    assert (stats["soon"].cycles, stats["soon"].faults) == (1, 0)
    assert sched.state is gridtick.SchedulerState.CLOSED


@pytest.mark.asyncio
async def test_disabled_slots_reach_the_next_record() -> None:
    """Slots skipped while disabled are reported with the next run: slot = prev + 1 + skipped."""
    vt = VirtualTime()
    runs: list[int] = []
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(
        failing_until(2, runs), period_ns=P, name="t", on_fault="disable", max_faults=2
    )
    async with sched:
        await vt.advance(5 * P)
        sched.clear_fault("t")
        await vt.advance(3 * P)
        sched.stop()
    assert [(r.slot, r.skipped) for r in records] == [(0, 0), (1, 0), (5, 3), (6, 0), (7, 0)]
    for prev, nxt in itertools.pairwise(records):
        assert nxt.slot == prev.slot + 1 + nxt.skipped


def test_keyboard_interrupt_in_a_body_is_recorded_then_propagates() -> None:
    """A KeyboardInterrupt raised by a task ends the loop, but its run is still accounted."""
    vt = VirtualTime()
    runs: list[int] = []

    def body() -> None:
        runs.append(1)
        if len(runs) == 3:
            raise KeyboardInterrupt

    sched = vt.scheduler()
    sched.add_cyclic(body, period_ns=P, name="t")
    with pytest.raises(KeyboardInterrupt):
        asyncio.run(vt.run(sched, 10 * P))
    stats = sched.stats()["t"]
    assert (stats.cycles, stats.faults) == (3, 1)
    assert sched.state is gridtick.SchedulerState.CLOSED


@pytest.mark.asyncio
async def test_stall_threshold_logs_a_late_wake_without_merged_ticks() -> None:
    """With stall_threshold, a wake 600 µs late (no tick merged) logs loop_stalled."""
    vt = VirtualTime()
    start = vt.now_ns()
    vt.wake_latency_ns = lambda expiry: 600_000 if expiry == start + 3 * P else 0
    sched = vt.scheduler(stall_threshold=0.0005)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with structlog.testing.capture_logs() as logs:
        await vt.run(sched, 6 * P)
    stalls = [e for e in logs if e["event"] == "loop_stalled"]
    assert [(s["missed_ticks"], s["blocked_ns"]) for s in stalls] == [(0, 600_000)]
