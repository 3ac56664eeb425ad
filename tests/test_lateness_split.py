"""Why each task is late: its runs' lateness split into host, loop and dispatch parts."""

from __future__ import annotations

import asyncio
import json
import pickle
import time
from typing import Any

import pytest
import uvloop
from structlog.testing import capture_logs

import gridtick
import gridtick.testing
from gridtick._core import _upkeep
from gridtick.testing import VirtualTime
from helpers import NullLogger

P = 1_000_000


def split_of(sched: gridtick.Scheduler, name: str) -> gridtick.LatenessSplit:
    split = sched.stats()[name].lateness_split
    assert split is not None
    return split


@pytest.mark.asyncio
async def test_each_run_inherits_its_ticks_split_and_the_rest_is_dispatch() -> None:
    """30 µs host latency, 200 µs of other callbacks, a 100 µs task first: exact parts."""
    vt = VirtualTime(wake_latency_ns=30_000, loop_delay_ns=200_000)
    sched = vt.scheduler(logger=NullLogger(), log_window=None)
    sched.add_cyclic(lambda: vt.consume(100_000), period_ns=P, name="first")
    sched.add_cyclic(lambda: None, period_ns=P, name="second")
    sched.add_cyclic(lambda: None, period_ns=2 * P, name="slow")
    await vt.run(sched, 100 * P)
    stats = sched.stats()
    expected = {  # name: (runs, dispatch): the second and the slow one wait for the first
        "first": (100, 0),
        "second": (100, 100_000),
        "slow": (50, 100_000),
    }
    for name, (runs, dispatch) in expected.items():
        split = stats[name].lateness_split
        assert split == gridtick.LatenessSplit(
            cycles=runs,
            host_mean_ns=30_000,
            loop_mean_ns=200_000,
            dispatch_mean_ns=dispatch,
            host_max_ns=30_000,
            loop_max_ns=200_000,
        )
        assert split.dominant == "loop"
        assert stats[name].lateness.mean_ns == 30_000 + 200_000 + dispatch
    wakes = sched.wake_stats()
    assert wakes.split and wakes.host is not None and wakes.loop is not None
    assert (wakes.wakes, wakes.host.mean_ns, wakes.loop.mean_ns) == (100, 30_000, 200_000)


@pytest.mark.asyncio
async def test_merged_ticks_are_split_each_against_its_own_expiry() -> None:
    """A body holding the loop 2.5 ms: the late run's slot owes its 1.5 ms to the loop."""
    vt = VirtualTime()

    def body(cycle: gridtick.Cycle) -> None:
        if cycle.index == 2:
            vt.consume(2_500_000)  # from tick 3 to tick 5.5: ticks 4 and 5 merge

    sched = vt.scheduler(logger=NullLogger(), log_window=None)
    sched.add_cyclic(body, period_ns=P, name="t")
    await vt.run(sched, 10 * P)
    stats = sched.stats()["t"]
    # run 3 is served at 5.5 ms for its slot at 4 ms (the abandoned slot is reported with
    # run 4): 1.5 ms late, all of it the loop's; every other run is on time
    assert (stats.cycles, stats.skipped_slots, stats.lateness.max_ns) == (9, 1, 1_500_000)
    split = stats.lateness_split
    assert split is not None
    assert (split.cycles, split.loop_max_ns, split.host_max_ns) == (9, 1_500_000, 0)
    assert split.loop_mean_ns == stats.lateness.mean_ns == (1_500_000 + 4) // 9
    assert split.dispatch_mean_ns == 0


@pytest.mark.asyncio
async def test_a_run_before_its_ticks_wake_never_gets_a_negative_dispatch_part() -> None:
    """A barrier closing between expiry and wake starts the run early: host part <= lateness."""
    vt = VirtualTime(wake_latency_ns=50_000)

    async def body() -> None:
        await vt.sleep(P - 30_000)  # ends 20 µs after the next expiry, 30 µs before its wake

    sched = vt.scheduler(logger=NullLogger(), log_window=None)
    sched.add_cyclic(body, period_ns=P, name="t")
    await vt.run(sched, 20 * P)
    stats = sched.stats()["t"]
    # runs alternate: 50 µs late at a wake, 20 µs late when the barrier closes first
    assert (stats.lateness.min_ns, stats.lateness.max_ns) == (20_000, 50_000)
    # the last run's tick is never woken for (the run ended first): 19 of 20 split,
    # 10 x 50 µs + 9 x 20 µs, all of it the host's (the wake latency), none negative
    assert stats.lateness_split == gridtick.LatenessSplit(19, 35_789, 0, 0, 50_000, 0)


@pytest.mark.asyncio
async def test_cycle_window_carries_the_windows_split() -> None:
    """Each cycle_window has the split of its own runs: cycles and mean parts."""
    vt = VirtualTime(wake_latency_ns=10_000, loop_delay_ns=lambda e: 50_000 if e // P % 2 else 0)
    sched = vt.scheduler(log_window=0.01)
    sched.add_cyclic(lambda: vt.consume(20_000), period_ns=P, name="a")
    sched.add_cyclic(lambda: None, period_ns=P, name="b")
    with capture_logs() as logs:
        await vt.run(sched, 30 * P, step_ns=P)
    windows = [e for e in logs if e["event"] == "cycle_window" and e["task"] == "b"]
    assert sum(w["cycles"] for w in windows) == 30
    assert [w["split_cycles"] for w in windows] == [w["cycles"] for w in windows]
    for w in windows:
        assert w["lateness_host_mean_ns"] == 10_000
        assert w["lateness_dispatch_mean_ns"] == 20_000  # behind a's 20 µs
        # ticks alternate between 50 µs of other callbacks and none
        assert abs(w["lateness_loop_mean_ns"] - 25_000) <= 50_000 // w["cycles"]
        assert w["lateness_mean_ns"] == (
            w["lateness_host_mean_ns"]
            + w["lateness_loop_mean_ns"]
            + w["lateness_dispatch_mean_ns"]
        )


@pytest.mark.asyncio
async def test_a_slow_task_keeps_its_split_while_the_journal_is_trimmed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The journal stays short; a task whose runs wait long in its buffer loses none."""
    monkeypatch.setattr(_upkeep, "_JOURNAL_KEEP", 16)
    vt = VirtualTime(wake_latency_ns=7_000)
    sched = vt.scheduler(logger=NullLogger(), log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="fast")
    sched.add_cyclic(lambda: None, period_ns=40 * P, name="slow")
    longest = 0

    async def watch() -> None:
        nonlocal longest
        while True:
            await vt.sleep(P)
            longest = max(longest, len(sched._wakes.journal))

    watcher = asyncio.get_running_loop().create_task(watch())
    await vt.run(sched, 2000 * P)
    watcher.cancel()
    stats = sched.stats()
    for name, runs in (("fast", 2000), ("slow", 50)):
        assert stats[name].lateness_split == gridtick.LatenessSplit(runs, 7_000, 0, 0, 7_000, 0)
    assert longest <= 2 * 16 + 256  # trimmed when the wakes are folded (every 256)


@pytest.mark.asyncio
async def test_no_split_where_the_wakes_are_not_measured() -> None:
    """LEGACY, event tasks and an injected clock without a probe have no split (None)."""
    vt = VirtualTime()
    legacy = vt.scheduler(logger=NullLogger(), mode=gridtick.DispatchMode.LEGACY)
    legacy.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt.run(legacy, 5 * P)
    assert legacy.stats()["t"].lateness_split is None

    vt2 = VirtualTime()

    def no_probe() -> gridtick.testing.VirtualMasterTimer:
        timer = vt2.master_timer()
        del timer.probe  # a timer of an injected clock that offers none
        return timer

    plain = vt2.scheduler(logger=NullLogger(), timer=no_probe)
    plain.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt2.run(plain, 5 * P)
    assert plain.stats()["t"].lateness_split is None
    assert not plain.wake_stats().split

    vt3 = VirtualTime()
    events = vt3.scheduler(logger=NullLogger())
    events.add_cyclic(lambda: None, period_ns=P, name="t")
    trigger = gridtick.Trigger()
    events.add_event(lambda: None, trigger, name="e")
    run = asyncio.get_running_loop().create_task(events.run(duration_ns=5 * P))
    await vt3.advance(P // 2)
    trigger.fire()
    await vt3.advance(5 * P)
    await run
    assert events.stats()["e"].cycles == 1
    assert events.stats()["e"].lateness_split is None
    assert events.stats()["t"].lateness_split is not None


def test_lateness_split_values() -> None:
    """LatenessSplit names its largest part, pickles (a Worker sends it) and is JSON."""
    split = gridtick.LatenessSplit(10, 5, 300, 20, 9, 800)
    assert split.dominant == "loop"
    assert gridtick.LatenessSplit(0, 0, 0, 0, 0, 0).dominant is None
    assert gridtick.LatenessSplit(3, 50, 10, 60, 70, 20).dominant == "dispatch"
    assert pickle.loads(pickle.dumps(split)) == split
    d = split.to_dict()
    assert (
        json.loads(json.dumps(d))
        == d
        == {
            "cycles": 10,
            "host_mean_ns": 5,
            "loop_mean_ns": 300,
            "dispatch_mean_ns": 20,
            "host_max_ns": 9,
            "loop_max_ns": 800,
        }
    )


@pytest.mark.realtime
def test_a_busy_loop_makes_tasks_loop_bound() -> None:
    """Callbacks of 300 µs back to back (a saturated service): every run is split, the
    parts add up to its lateness and some ticks waited behind a callback.

    Back to back, not with gaps: a ``call_later`` of 100 µs waits in ``epoll`` rounded
    up to 1 ms, or until the tick's own wake, after whose callback the timer then runs,
    so the gaps could line up with the ticks and no tick would wait (seen on 3.13).
    Which part dominates is not asserted: on a loaded host the wake latency itself can
    outgrow the callbacks (the exact cases are the virtual-time tests above).
    """

    async def main() -> gridtick.TaskStats:
        sched = gridtick.Scheduler(logger=NullLogger(), log_window=None)
        sched.add_cyclic(lambda: None, period_ns=P, name="t")
        loop = asyncio.get_running_loop()
        handles: list[asyncio.Handle] = []

        def hog() -> None:
            end = time.monotonic() + 0.0003
            while time.monotonic() < end:
                pass
            handles.append(loop.call_soon(hog))

        async with sched:
            hog()
            await asyncio.sleep(0.5)
            handles[-1].cancel()
        return sched.stats()["t"]

    stats = asyncio.run(main())
    split = stats.lateness_split
    assert split is not None
    assert split.cycles == stats.cycles  # every tick of the run is journaled
    parts = split.host_mean_ns + split.loop_mean_ns + split.dispatch_mean_ns
    assert abs(parts - stats.lateness.mean_ns) <= 2  # each mean rounded once
    assert split.loop_max_ns >= 100_000


@pytest.mark.realtime
def test_uvloop_tasks_have_no_split() -> None:
    """On uvloop the selector cannot be probed: the tasks' split is None, not zeros."""

    async def main() -> dict[str, Any]:
        sched = gridtick.Scheduler(logger=NullLogger())
        sched.add_cyclic(lambda: None, period_ns=P, name="t")
        async with sched:
            await asyncio.sleep(0.05)
        return sched.stats()

    stats = uvloop.run(main())
    assert stats["t"].cycles > 0
    assert stats["t"].lateness_split is None


@pytest.mark.asyncio
async def test_with_a_lead_the_runs_parts_are_capped_at_their_lateness() -> None:
    """lead 100 µs, 30 µs host, 200 µs of callbacks: the runs are 130 µs late, the timer
    230 µs; the runs' parts are host 30 µs, then loop 100 µs (the lead absorbed the rest)."""
    vt = VirtualTime(wake_latency_ns=30_000, loop_delay_ns=200_000)
    sched = vt.scheduler(logger=NullLogger(), log_window=None, lead="100us")
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt.run(sched, 50 * P)
    stats = sched.stats()["t"]
    assert (stats.cycles, stats.lateness.mean_ns) == (50, 130_000)
    assert stats.lateness_split == gridtick.LatenessSplit(
        cycles=49,  # the first run anchors the task (SPEC §5): not split
        host_mean_ns=30_000,
        loop_mean_ns=100_000,
        dispatch_mean_ns=0,
        host_max_ns=30_000,
        loop_max_ns=100_000,
    )
    wakes = sched.wake_stats()  # the timer's own wakes, against the armed time
    assert wakes.host is not None and wakes.loop is not None
    assert (wakes.host.mean_ns, wakes.loop.mean_ns) == (30_000, 200_000)
