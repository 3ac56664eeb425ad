"""The realtime timebase on virtual time: the grid on CLOCK_REALTIME and clock steps, exactly."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import structlog
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

import gridtick
from gridtick import CycleRecord
from gridtick._due._grid import GridTimer
from gridtick._wake._timebase import WallClock
from gridtick.testing import DEFAULT_REALTIME_START_NS, VirtualTime

P = 10_000_000  # 10 ms
MS = 1_000_000


async def _start(
    vt: VirtualTime, sched: gridtick.Scheduler, duration_ns: int
) -> asyncio.Task[None]:
    run = asyncio.get_running_loop().create_task(sched.run(duration_ns=duration_ns))
    await vt.settle()
    return run


def _events(logs: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [entry for entry in logs if entry["event"] == name]


@pytest.mark.asyncio
async def test_realtime_grid_is_anchored_on_the_realtime_origin() -> None:
    """Slots are at offset + k*period realtime ns; the first is the first after the start."""
    vt = VirtualTime(realtime_start_ns=DEFAULT_REALTIME_START_NS + 3 * MS)
    records: list[CycleRecord] = []
    sched = vt.scheduler(timebase="realtime", on_cycle=records.append, log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, offset_ns=2 * MS, name="t")
    with capture_logs() as logs:
        await vt.run(sched, 50 * MS)
    start = DEFAULT_REALTIME_START_NS + 3 * MS
    assert (sched.epoch_ns, sched.start_ns, sched.timebase) == (0, start, "realtime")
    first = DEFAULT_REALTIME_START_NS + P + 2 * MS  # the first 2 ms + k*10 ms after the start
    assert [r.nominal_ns for r in records] == [first + k * P for k in range(5)]
    assert [r.start_ns for r in records] == [r.nominal_ns for r in records]
    assert {r.lateness_ns for r in records} == {0}
    (started,) = _events(logs, "scheduler_started")
    assert (started["timebase"], started["epoch_ns"], started["start_ns"]) == (
        "realtime",
        0,
        start,
    )


@pytest.mark.asyncio
async def test_monotonic_scheduler_started_names_its_timebase() -> None:
    """The default timebase is monotonic, and scheduler_started says so."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with capture_logs() as logs:
        await vt.run(sched, 3 * P)
    (started,) = _events(logs, "scheduler_started")
    assert (started["timebase"], started["epoch_ns"]) == ("monotonic", sched.epoch_ns)
    assert sched.timebase == "monotonic" and sched.clock_steps == 0


@pytest.mark.asyncio
async def test_schedulers_with_different_sets_share_every_lattice() -> None:
    """Two realtime schedulers started 3 ms apart with different bases tick in phase."""
    vt = VirtualTime()
    a: list[CycleRecord] = []
    b: list[CycleRecord] = []
    one = vt.scheduler(timebase="realtime", on_cycle=a.append, log_window=None)
    one.add_cyclic(lambda: None, period_ns=P, name="t")
    one.add_cyclic(lambda: None, period_ns=4 * MS, name="u")  # base 2 ms
    two = vt.scheduler(timebase="realtime", on_cycle=b.append, log_window=None)
    two.add_cyclic(lambda: None, period_ns=P, name="t")  # base 10 ms
    run_one = await _start(vt, one, 100 * MS)
    await vt.advance(3 * MS)
    run_two = await _start(vt, two, 100 * MS)
    await vt.advance(200 * MS)
    await asyncio.gather(run_one, run_two)
    nominal_a = {r.nominal_ns for r in a if r.task == "t"}
    nominal_b = {r.nominal_ns for r in b}
    assert len(nominal_a & nominal_b) >= 9
    assert {n % P for n in nominal_a | nominal_b} == {0}


@pytest.mark.asyncio
async def test_forward_step_skips_exactly_the_slots_jumped_over() -> None:
    """+250 ms mid-slot on a 10 ms task: the 25 slots jumped over are skipped, counted, logged."""
    vt = VirtualTime()
    records: list[CycleRecord] = []
    sched = vt.scheduler(timebase="realtime", on_cycle=records.append, log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with capture_logs() as logs:
        run = await _start(vt, sched, 1000 * MS)
        await vt.advance(55 * MS)  # slots 10..50 ms served
        vt.step_realtime(250 * MS)  # the clock reads 305 ms: 60..300 ms jumped over
        await vt.advance(20 * MS)
        sched.stop()
        await run
    t0 = DEFAULT_REALTIME_START_NS
    assert [r.nominal_ns - t0 for r in records] == [k * P for k in (1, 2, 3, 4, 5, 31, 32)]
    assert [r.slot for r in records] == [0, 1, 2, 3, 4, 30, 31]
    assert [r.skipped for r in records] == [0, 0, 0, 0, 0, 25, 0]
    assert {r.lateness_ns for r in records} == {0}  # the jumped slots never show as lateness
    assert records[5].jitter_ns == 0  # on the realtime grid, the first run after the step
    assert sched.stats()["t"].skipped_slots == 25
    (stepped,) = _events(logs, "clock_stepped")
    assert stepped["step_ns"] == 250 * MS
    assert stepped["at_ns"] == t0 + 305 * MS
    assert stepped["slots_skipped"] == 25
    assert stepped["next_slot_ns"] == t0 + 310 * MS
    assert stepped["runs_in_flight"] == 0
    (skip,) = _events(logs, "slot_skipped")
    assert (skip["skipped"], skip["slot"]) == (25, 30)
    assert sched.clock_steps == 1
    assert _events(logs, "scheduler_stopped")[0]["clock_steps"] == 1


@pytest.mark.asyncio
async def test_backward_step_runs_no_slot_twice() -> None:
    """-250 ms on a 10 ms task: the grid holds for its next unserved slot; nothing repeats."""
    vt = VirtualTime()
    records: list[CycleRecord] = []
    sched = vt.scheduler(timebase="realtime", on_cycle=records.append, log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with capture_logs() as logs:
        run = await _start(vt, sched, 10_000 * MS)
        await vt.advance(55 * MS)
        mono_step = vt.clock.now_ns()
        vt.step_realtime(-250 * MS)  # the clock reads -195 ms: slots up to 50 ms come again
        await vt.advance(240 * MS)
        assert len(records) == 5  # held: the clock is back before the next unserved slot
        await vt.advance(30 * MS)
        sched.stop()
        await run
    t0 = DEFAULT_REALTIME_START_NS
    nominal = [r.nominal_ns - t0 for r in records]
    assert nominal == [k * P for k in (1, 2, 3, 4, 5, 6, 7)]
    assert len(set(nominal)) == len(nominal)
    assert [r.slot for r in records] == list(range(7))
    assert {r.skipped for r in records} == {0}
    assert {r.lateness_ns for r in records} == {0}  # on time against the clock after the step
    (stepped,) = _events(logs, "clock_stepped")
    assert (stepped["step_ns"], stepped["slots_skipped"]) == (-250 * MS, 0)
    assert stepped["at_ns"] == t0 - 195 * MS
    assert stepped["monotonic_ns"] == mono_step
    assert stepped["next_slot_ns"] == t0 + 60 * MS
    assert sched.stats()["t"].skipped_slots == 0


@pytest.mark.asyncio
async def test_step_back_then_forward_again_serves_each_slot_once() -> None:
    """Back 250 ms, then forward 250 ms: slots served before are neither rerun nor skipped."""
    vt = VirtualTime()
    records: list[CycleRecord] = []
    sched = vt.scheduler(timebase="realtime", on_cycle=records.append, log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    run = await _start(vt, sched, 10_000 * MS)
    await vt.advance(55 * MS)
    vt.step_realtime(-250 * MS)
    await vt.advance(100 * MS)  # the clock reads -95 ms: still held
    vt.step_realtime(250 * MS)  # reads 155 ms: slots 60..150 ms were never served: skipped
    await vt.advance(20 * MS)
    sched.stop()
    await run
    nominal = [(r.nominal_ns - DEFAULT_REALTIME_START_NS) // P for r in records]
    assert nominal == [1, 2, 3, 4, 5, 16, 17]
    assert [r.skipped for r in records] == [0, 0, 0, 0, 0, 10, 0]
    assert sched.stats()["t"].skipped_slots == 10


@pytest.mark.asyncio
async def test_step_during_a_run_in_flight() -> None:
    """A step while a run awaits: exec_ns is what the run really took; skips counted after it."""
    vt = VirtualTime()
    records: list[CycleRecord] = []

    async def body() -> None:
        await vt.sleep(4 * MS)

    sched = vt.scheduler(timebase="realtime", on_cycle=records.append, log_window=None)
    sched.add_cyclic(body, period_ns=P, name="t")
    with capture_logs() as logs:
        run = await _start(vt, sched, 10_000 * MS)
        await vt.advance(12 * MS)  # the run of slot 10 ms is in flight until 14 ms
        vt.step_realtime(250 * MS)  # reads 262 ms: 20..260 ms jumped over
        await vt.advance(20 * MS)  # the run of slot 280 ms is in flight until 284 ms
        vt.step_realtime(-100 * MS)  # reads 182 ms: held for slot 290 ms
        await vt.advance(133 * MS)  # 290, 300 and 310 ms served, nothing in flight
        sched.stop()
        await run
    t0 = DEFAULT_REALTIME_START_NS
    assert [r.exec_ns for r in records] == [4 * MS] * 6  # never 254 ms, never -96 ms
    assert not any(r.overrun for r in records)
    assert [(r.nominal_ns - t0) // P for r in records] == [1, 27, 28, 29, 30, 31]
    assert [r.skipped for r in records] == [0, 25, 0, 0, 0, 0]
    assert {r.lateness_ns for r in records} == {0}
    assert [r.end_ns - t0 for r in records[:3]] == [14 * MS, 274 * MS, 284 * MS]  # start's clock
    steps = _events(logs, "clock_stepped")
    assert [(s["step_ns"], s["runs_in_flight"], s["slots_skipped"]) for s in steps] == [
        (250 * MS, 1, 25),
        (-100 * MS, 1, 0),
    ]


@pytest.mark.asyncio
async def test_forward_step_counts_per_task_and_leaves_paused_tasks_paused() -> None:
    """A forward step skips on every lattice (once per task); a paused task counts paused slots."""
    vt = VirtualTime()
    sched = vt.scheduler(timebase="realtime", log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="a")
    sched.add_cyclic(lambda: None, period_ns=P, name="b")
    sched.add_cyclic(lambda: None, period_ns=5 * MS, offset_ns=1 * MS, name="c")
    sched.add_cyclic(lambda: None, period_ns=P, name="p")
    with capture_logs() as logs:
        run = await _start(vt, sched, 10_000 * MS)
        await vt.advance(20 * MS)
        sched.pause("p")
        await vt.advance(1 * MS)  # 21 ms
        vt.step_realtime(100 * MS)  # reads 121 ms
        await vt.advance(1 * MS)
        sched.resume("p")
        await vt.advance(30 * MS)
        sched.stop()
        await run
    stats = sched.stats()
    # a, b: 30..120 ms jumped (10 slots); c: 26..121 ms (20 slots)
    assert [stats[n].skipped_slots for n in "abc"] == [10, 10, 20]
    assert stats["p"].skipped_slots == 0 and stats["p"].paused_slots == 10
    assert _events(logs, "clock_stepped")[0]["slots_skipped"] == 40


@pytest.mark.asyncio
async def test_a_task_added_after_a_step_joins_the_realtime_lattice() -> None:
    """A task added after a step starts on its lattice of the stepped clock."""
    vt = VirtualTime()
    records: list[CycleRecord] = []
    sched = vt.scheduler(timebase="realtime", on_cycle=records.append, log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    run = await _start(vt, sched, 10_000 * MS)
    await vt.advance(15 * MS)
    vt.step_realtime(-7 * MS)
    await vt.advance(1 * MS)
    sched.add_cyclic(lambda: None, period_ns=4 * MS, name="u")
    await vt.advance(40 * MS)
    sched.stop()
    await run
    late = [r for r in records if r.task == "u"]
    assert late and {r.nominal_ns % (4 * MS) for r in late} == {0}
    assert {r.lateness_ns for r in records} == {0}


# -- the pure parts


def test_grid_skip_through_counts_served_lattices_only() -> None:
    """skip_through moves due lattices past now; only served ones count skipped slots."""
    grid = GridTimer(0, [10, 10])
    grid.take_due(10)
    assert grid.add(20, after_ns=10) == 2  # not served yet: its first slot is 20
    assert grid.skip_through(55) == 8  # tasks 0 and 1: slots 20..50 each; task 2: none
    assert [grid.next_of(i) for i in range(3)] == [60, 60, 60]
    due = grid.take_due(60)
    assert [(d.task, d.skipped, d.nominal_ns) for d in due] == [(0, 4, 60), (1, 4, 60), (2, 0, 60)]
    assert grid.skip_through(59) == 0  # nothing due: nothing moves


def test_wall_clock_measures_steps_by_the_monotonic_reference() -> None:
    """The view is monotonic + offset; a re-measure returns the step exactly."""
    vt = VirtualTime()
    wall = WallClock(vt.realtime.now_ns, vt.realtime.monotonic_ns)
    assert wall.now_ns() == vt.realtime.now_ns()
    vt.step_realtime(-123)
    assert wall.now_ns() == vt.realtime.now_ns() + 123  # unchanged until re-measured
    assert wall.remeasure() == -123
    assert wall.now_ns() == vt.realtime.now_ns()


def test_wall_clock_is_never_behind_the_realtime_clock() -> None:
    """With reads that take time, the offset errs late by at most the tightest read gap."""
    ticks = iter(range(0, 10_000, 7))
    real_offset = 1_000_000

    def mono() -> int:
        return next(ticks)

    def real() -> int:
        return next(ticks) + real_offset

    wall = WallClock(real, mono)
    assert real_offset <= wall.offset_ns <= real_offset + 7


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    lattices=st.lists(st.tuples(st.integers(1, 6), st.integers(0, 5)), min_size=1, max_size=4).map(
        lambda ls: [(p * 10, (o % p) * 10) for p, o in ls]
    ),
    moves=st.lists(st.tuples(st.booleans(), st.integers(-80, 200)), min_size=1, max_size=25),
)
def test_grid_accounts_every_slot_across_steps(
    lattices: list[tuple[int, int]], moves: list[tuple[bool, int]]
) -> None:
    """Across any steps, no slot is served twice and served + skipped account for all."""
    grid = GridTimer(0, [])
    for period, offset in lattices:
        grid.add(period, offset, after_ns=1000)
    now = 1000
    served: dict[int, list[int]] = {i: [] for i in range(len(lattices))}
    skipped = dict.fromkeys(served, 0)
    for step, delta in moves:
        if step and delta > 0:  # a forward clock step
            now += delta
            grid.skip_through(now)
        else:  # time passes (or a backward step: the grid just holds)
            now = max(now + delta, 1)
        for due in grid.take_due(now):
            served[due.task].append(due.nominal_ns)
            skipped[due.task] += due.skipped
    for task, carry in grid.take_pending_skips():
        skipped[task] += carry
    for task, nominal in served.items():
        assert nominal == sorted(set(nominal))  # strictly increasing: never twice
        if nominal:
            period = lattices[task][0]
            slots = (grid.next_of(task) - nominal[0]) // period
            assert len(nominal) + skipped[task] == slots


@pytest.mark.asyncio
async def test_a_stepped_log_audits_cleanly(tmp_path: Path) -> None:
    """The JSON log of a run with a forward and a backward step: every slot accounted."""
    path = tmp_path / "stepped.jsonl"
    vt = VirtualTime()
    with path.open("w") as out:
        log = structlog.wrap_logger(
            structlog.WriteLogger(out),
            processors=[structlog.processors.add_log_level, structlog.processors.JSONRenderer()],
        )
        sched = vt.scheduler(timebase="realtime", logger=log, log_cycles=True, log_window=0.1)
        sched.add_cyclic(lambda: None, period="10ms", name="t")
        sched.add_cyclic(lambda: None, period="4ms", name="u")
        run = await _start(vt, sched, 1000 * MS)
        await vt.advance(205 * MS)
        vt.step_realtime(250 * MS)
        await vt.advance(100 * MS)
        vt.step_realtime(-300 * MS)
        await vt.advance(2000 * MS)
        await run
    report = tmp_path / "audit.json"
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", str(path), "--json", str(report)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert audit.returncode == 0, audit.stdout + audit.stderr
    tasks = {t["task"]: t for t in json.loads(report.read_text())["tasks"]}
    # t: 210..450 ms jumped (25 slots); u: 208..452 ms (62 slots); 1 s of realtime each
    assert [tasks[n]["slot_accounting"] for n in "tu"] == [
        {
            "status": "ok",
            "run": 75,
            "skipped": 25,
            "paused": 0,
            "elapsed": 100,
            "breaks": 0,
            "problem": None,
        },
        {
            "status": "ok",
            "run": 188,
            "skipped": 62,
            "paused": 0,
            "elapsed": 250,
            "breaks": 0,
            "problem": None,
        },
    ]
