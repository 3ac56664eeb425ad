"""The real dispatcher on virtual time: grid, barrier, skips and lateness anchoring, exactly."""

from __future__ import annotations

import itertools

import pytest

import gridtick
from gridtick import CycleRecord, DispatchMode
from gridtick.testing import VirtualTime

pytestmark = pytest.mark.asyncio

P = 1_000_000  # 1 ms


def lateness(records: list[CycleRecord], task: str | None = None) -> list[int]:
    return [r.lateness_ns for r in records if task is None or r.task == task]


async def test_grid_on_time(virtual_time: VirtualTime) -> None:
    """A 1 ms task for 10 ms with punctual wakes: 10 runs, lateness 0, nothing skipped."""
    records: list[CycleRecord] = []
    sched = virtual_time.scheduler(on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await virtual_time.run(sched, 10 * P)
    assert [r.slot for r in records] == list(range(10))
    assert lateness(records) == [0] * 10
    stats = sched.stats()["t"]
    assert (stats.cycles, stats.skipped_slots, stats.drift_ns_per_cycle) == (10, 0, 0.0)
    assert [r.start_ns - sched.epoch_ns for r in records] == [k * P for k in range(1, 11)]


async def test_legacy_slips_linearly() -> None:
    """LEGACY with a 100 µs wake delay: lateness grows by exactly 100 µs per cycle."""
    vt = VirtualTime(wake_latency_ns=100_000)
    records: list[CycleRecord] = []
    sched = vt.scheduler(mode=DispatchMode.LEGACY, on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt.run(sched, 20 * P)
    assert lateness(records) == [k * 100_000 for k in range(len(records))]
    assert len(records) == 18  # each period really lasts 1.1 ms
    assert sched.stats()["t"].drift_ns_per_cycle == pytest.approx(100_000)


async def test_grid_same_delay_does_not_drift() -> None:
    """GRID with the same 100 µs wake delay: constant lateness, zero drift, every slot run."""
    vt = VirtualTime(wake_latency_ns=100_000)
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt.run(sched, 20 * P)
    assert lateness(records) == [100_000] * 20
    assert sched.stats()["t"].drift_ns_per_cycle == 0.0


async def test_late_then_early_pair_spikes_once_and_heals() -> None:
    """One wake 700 µs late, the next punctual: one positive spike, no negative step."""
    vt = VirtualTime()
    vt.wake_latency_ns = lambda expiry: 700_000 if expiry == vt_epoch[0] + 4 * P else 0
    vt_epoch = [vt.now_ns()]
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt.run(sched, 10 * P)
    assert lateness(records) == [0, 0, 0, 700_000, 0, 0, 0, 0, 0, 0]


async def test_legacy_missed_period_stays_as_persistent_offset() -> None:
    """LEGACY: one wake a whole period late shifts every later cycle by +P, honestly."""
    vt = VirtualTime()
    start = vt.now_ns()
    vt.wake_latency_ns = lambda target: P if target == start + 3 * P else 0
    records: list[CycleRecord] = []
    sched = vt.scheduler(mode=DispatchMode.LEGACY, on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await vt.run(sched, 12 * P)
    assert lateness(records) == [0, 0, P] + [P] * 7  # 10 runs: the 3rd slot came late
    assert sched.stats()["t"].skipped_slots == 0  # LEGACY has no skip signal


async def test_grid_skip_realign_reanchors_through_skipped() -> None:
    """A run that takes 2.5 P: the slots it covered are skipped, counted, and lateness heals."""
    vt = VirtualTime()
    records: list[CycleRecord] = []
    runs = [0]

    def body() -> None:
        runs[0] += 1
        if runs[0] == 3:
            vt.consume(2 * P + P // 2)

    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(body, period_ns=P, name="t")
    await vt.run(sched, 10 * P)
    assert [(r.slot, r.skipped, r.lateness_ns) for r in records] == [
        (0, 0, 0),
        (1, 0, 0),
        (2, 0, 0),  # this run lasts 2.5 ms: slots 3 and 4 pass meanwhile
        (3, 0, 3 * P // 2),  # served at 5.5 ms on slot 4's point; reported against slot 3
        (5, 1, 0),  # slot 4 reported as skipped: re-anchored, healed
        (6, 0, 0),
        (7, 0, 0),
        (8, 0, 0),
        (9, 0, 0),
    ]
    stats = sched.stats()["t"]
    assert (stats.cycles, stats.skipped_slots, stats.overruns) == (9, 1, 1)
    assert stats.cycles + stats.skipped_slots == records[-1].slot + 1


async def test_late_first_dispatch_reported_once() -> None:
    """GRID: a first dispatch 2.3 P late reports its 0.3 P offset once; no skips counted."""
    vt = VirtualTime()
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    run = __import__("asyncio").get_running_loop().create_task(sched.run(duration_ns=10 * P))
    await vt.settle()
    vt.consume(2 * P + 300_000)  # the loop is blocked right after the start
    await vt.advance(8 * P)
    await run
    assert lateness(records)[:3] == [300_000, 0, 0]
    assert set(lateness(records)[1:]) == {0}
    assert sched.stats()["t"].skipped_slots == 0


async def test_at_most_one_submit_per_phase(virtual_time: VirtualTime) -> None:
    """A run that awaits 3.5 P is never submitted again before it finishes."""
    vt = virtual_time
    active = [0]
    peak = [0]
    records: list[CycleRecord] = []

    async def slow() -> None:
        active[0] += 1
        peak[0] = max(peak[0], active[0])
        await vt.sleep(3 * P + P // 2)
        active[0] -= 1

    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(slow, period_ns=P, name="slow")
    await vt.run(sched, 19 * P)
    assert peak[0] == 1
    # each barrier closes 3.5 ms after its run started; the next phase starts right there
    starts = [(r.start_ns - sched.epoch_ns) / P for r in records]
    assert starts == [1.0, 4.5, 8.0, 11.5, 15.0, 18.5]
    assert [r.skipped for r in records] == [0, 0, 2, 3, 2, 3]
    stats = sched.stats()["slow"]
    assert (stats.cycles, stats.overruns, stats.faults) == (6, 6, 0)
    # every slot up to the last one served (18 ms) is run or skipped, the final
    # realign's 2 abandoned slots included although no later run reported them
    assert stats.cycles + stats.skipped_slots == 18


async def test_barrier_groups_do_not_stall_each_other(virtual_time: VirtualTime) -> None:
    """A planner that awaits 5 P in its own group leaves the 1 ms control task untouched."""
    vt = virtual_time
    records: list[CycleRecord] = []

    async def planner() -> None:
        await vt.sleep(5 * P)

    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="control", group="control")
    sched.add_cyclic(planner, period_ns=2 * P, name="planner", group="planning")
    await vt.run(sched, 20 * P)
    control = sched.stats()["control"]
    assert (control.cycles, control.skipped_slots) == (20, 0)
    assert set(lateness(records, "control")) == {0}
    assert sched.stats()["planner"].skipped_slots > 0
    assert len(vt.timers) == 1


async def test_same_group_shares_the_barrier(virtual_time: VirtualTime) -> None:
    """In one group (a scan), a slow task holds the fast one back: it skips, counted."""
    vt = virtual_time

    async def slow() -> None:
        await vt.sleep(2 * P + P // 2)

    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=P, name="fast")
    sched.add_cyclic(slow, period_ns=4 * P, name="slow")
    await vt.run(sched, 14 * P)
    fast = [r for r in records if r.task == "fast"]
    starts = [(r.start_ns - sched.epoch_ns) / P for r in fast]
    assert starts == [1.0, 2.0, 3.0, 4.0, 6.5, 7.0, 8.0, 10.5, 11.0, 12.0]
    assert [r.skipped for r in fast] == [0, 0, 0, 0, 0, 1, 0, 0, 1, 0]
    stats = sched.stats()["fast"]
    assert stats.cycles + stats.skipped_slots == fast[-1].slot + 1 == 12


async def test_harmonic_and_coprime_periods_share_one_master_tick(
    virtual_time: VirtualTime,
) -> None:
    """2, 3 and 6 ms tasks tick from one 1 ms master timer, each on its own multiples."""
    vt = virtual_time
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    for ms in (2, 3, 6):
        sched.add_cyclic(lambda: None, period_ns=ms * P, name=f"t{ms}")
    assert sched.base_period_ns == P
    await vt.run(sched, 12 * P)
    starts = {
        name: [(r.start_ns - sched.epoch_ns) // P for r in records if r.task == name]
        for name in ("t2", "t3", "t6")
    }
    assert starts == {"t2": [2, 4, 6, 8, 10, 12], "t3": [3, 6, 9, 12], "t6": [6, 12]}
    assert len(vt.timers) == 1
    assert vt.timers[0].wakes == 12


async def test_offsets(virtual_time: VirtualTime) -> None:
    """An offset shifts a task's lattice: 4 ms period, 1.5 ms offset, base 0.5 ms."""
    vt = virtual_time
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)
    sched.add_cyclic(lambda: None, period_ns=4 * P, offset_ns=1_500_000, name="t")
    assert sched.base_period_ns == 500_000
    await vt.run(sched, 14 * P)
    assert [r.start_ns - sched.epoch_ns for r in records] == [5_500_000, 9_500_000, 13_500_000]
    assert set(lateness(records)) == {0}


async def test_cycle_argument(virtual_time: VirtualTime) -> None:
    """A task taking one argument gets a Cycle that matches its record."""
    vt = virtual_time
    cycles: list[gridtick.Cycle] = []
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)

    @sched.cyclic(period_ns=P)
    async def t(cycle: gridtick.Cycle) -> None:
        cycles.append(cycle)

    await vt.run(sched, 5 * P)
    assert [c.index for c in cycles] == [0, 1, 2, 3, 4]
    for cycle, record in zip(cycles, records, strict=True):
        assert (cycle.index, cycle.slot, cycle.nominal_ns, cycle.start_ns, cycle.lateness_ns) == (
            record.index,
            record.slot,
            record.nominal_ns,
            record.start_ns,
            record.lateness_ns,
        )
        assert cycle.period_ns == P


async def test_faulty_task_is_recorded_and_others_keep_their_grid(
    virtual_time: VirtualTime,
) -> None:
    """A task that raises: faulted cycles, index gap-free, the other task unaffected."""
    vt = virtual_time
    records: list[CycleRecord] = []
    sched = vt.scheduler(on_cycle=records.append)

    def bad() -> None:
        raise RuntimeError("boom")

    async def bad_async() -> None:
        await vt.sleep(10)
        raise KeyError("async boom")

    sched.add_cyclic(bad, period_ns=P, name="bad", group="a")
    sched.add_cyclic(bad_async, period_ns=P, name="bad_async", group="b")
    sched.add_cyclic(lambda: None, period_ns=P, name="good", group="c")
    with __import__("structlog").testing.capture_logs() as logs:
        await vt.run(sched, 5 * P)
    stats = sched.stats()
    assert (stats["bad"].cycles, stats["bad"].faults) == (5, 5)
    assert (stats["bad_async"].cycles, stats["bad_async"].faults) == (5, 5)
    assert (stats["good"].cycles, stats["good"].faults) == (5, 0)
    assert [r.index for r in records if r.task == "bad"] == [0, 1, 2, 3, 4]
    failed = [e for e in logs if e["event"] == "task_failed"]
    assert {e["task"] for e in failed} == {"bad", "bad_async"}
    assert all(isinstance(e["exc_info"], Exception) for e in failed)


async def test_event_fired_many_times_in_one_phase_runs_once(virtual_time: VirtualTime) -> None:
    """Three fires before the task runs merge into one run; a fire during a run adds one."""
    vt = virtual_time
    trigger = gridtick.Trigger()
    runs: list[int] = []

    async def on_event() -> None:
        runs.append(vt.now_ns())
        if len(runs) == 1:
            trigger.fire()  # fired while running: runs once more after the barrier
            trigger.fire()
            await vt.sleep(100)

    sched = vt.scheduler()
    sched.add_event(on_event, trigger, name="ev")
    run = __import__("asyncio").get_running_loop().create_task(sched.run())
    await vt.settle()
    trigger.fire()
    trigger.fire()
    trigger.fire()
    await vt.advance(1000)
    assert len(runs) == 2
    sched.stop()
    await run
    assert sched.stats()["ev"].cycles == 2


async def test_stop_closes_the_timer_and_scheduler_cannot_rerun(virtual_time: VirtualTime) -> None:
    """stop() is idempotent, closes the master timer; a closed scheduler refuses run()."""
    vt = virtual_time
    sched = vt.scheduler()
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    async with sched:
        await vt.advance(3 * P)
        sched.stop()
        sched.stop()
    assert vt.timers[0].closed
    assert sched.state is gridtick.SchedulerState.CLOSED
    with pytest.raises(gridtick.SchedulerStateError, match=r"state is closed"):
        await sched.run()


async def test_pending_skips_are_accounted_at_stop(virtual_time: VirtualTime) -> None:
    """Slots abandoned just before the last run still reach the final count."""
    vt = virtual_time
    runs = [0]

    def body() -> None:
        runs[0] += 1
        if runs[0] == 5:
            vt.consume(2 * P + P // 2)  # slots 6 and 7 pass; the run at 7.5 ms is the last

    sched = vt.scheduler()
    sched.add_cyclic(body, period_ns=P, name="t")
    await vt.run(sched, 7 * P + P // 2)
    stats = sched.stats()["t"]
    assert (stats.cycles, stats.skipped_slots) == (6, 1)  # served 1-5 and 7; 6 abandoned


async def test_dispatcher_error_fails_the_scheduler_loudly() -> None:
    """A broken injected clock fails run() with its error, logged; nothing hangs."""
    import structlog

    vt = VirtualTime()
    reads = [0]

    def flaky_clock() -> int:
        reads[0] += 1
        if reads[0] > 5:
            raise OSError("clock read failed")
        return vt.now_ns()

    sched = vt.scheduler(telemetry_clock=flaky_clock)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with structlog.testing.capture_logs() as logs, pytest.raises(OSError, match="clock read"):
        await vt.run(sched, 10 * P)
    assert sched.state is gridtick.SchedulerState.FAILED
    assert vt.timers[0].closed
    assert [e["event"] for e in logs if e["log_level"] == "error"] == ["scheduler_failed"]


async def test_readme_example(virtual_time: VirtualTime) -> None:
    """The README's virtual-time test works as written."""
    sched = virtual_time.scheduler()
    sched.add_cyclic(lambda: virtual_time.consume(2_500_000), period_ns=1_000_000, name="t")
    await virtual_time.run(sched, 10_000_000)
    assert sched.stats()["t"].skipped_slots > 0


async def test_windows_account_every_slot_including_the_final_skips() -> None:
    """Across cycle_window events, runs + skipped = slots elapsed, final skips included."""
    import structlog

    vt = VirtualTime()
    runs = [0]

    def body() -> None:
        runs[0] += 1
        if runs[0] in (3, 9):
            vt.consume(2 * P + P // 2)  # the second one is the last run before the stop

    sched = vt.scheduler(log_window=0.004)
    sched.add_cyclic(body, period_ns=P, name="t")
    with structlog.testing.capture_logs() as logs:
        await vt.run(sched, 11 * P + P // 2)
    windows = [e for e in logs if e["event"] == "cycle_window"]
    assert len(windows) > 1
    for prev, nxt in itertools.pairwise(windows):
        assert nxt["first_index"] == prev["last_index"] + 1
    run_or_skipped = sum(w["cycles"] + w["skipped"] for w in windows)
    assert run_or_skipped == windows[-1]["last_slot"] - windows[0]["first_slot"] + 1
    stats = sched.stats()["t"]
    assert stats.cycles + stats.skipped_slots == run_or_skipped


async def test_anomalies_are_throttled_without_windows(virtual_time: VirtualTime) -> None:
    """With log_window=None a failing task still logs again after the throttle interval."""
    import structlog

    vt = virtual_time

    def bad() -> None:
        raise RuntimeError("boom")

    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(bad, period_ns=4_000_000_000, name="bad")  # one run every 4 s
    with structlog.testing.capture_logs() as logs:
        await vt.run(sched, 24_000_000_000)
    failed = [e for e in logs if e["event"] == "task_failed"]
    assert sched.stats()["bad"].faults == 6
    assert [e["index"] for e in failed] == [0, 3]  # runs at 4 s and 16 s (>= 10 s later)
