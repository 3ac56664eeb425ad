"""The live task set on virtual time: add, remove, pause, resume, reschedule, exactly."""

from __future__ import annotations

import asyncio
import concurrent.futures
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from structlog.testing import capture_logs

import gridtick
from gridtick import ConfigurationError, SchedulerStateError
from gridtick.testing import VirtualTime

pytestmark = pytest.mark.asyncio

P = 1_000_000  # 1 ms


class Runs:
    """Records, per task, the start instants relative to the epoch, in ms (as floats)."""

    def __init__(self, vt: VirtualTime) -> None:
        self.vt = vt
        self.at: dict[str, list[float]] = {}
        self.epoch = 0

    def body(self, name: str):  # type: ignore[no-untyped-def]
        def run() -> None:
            self.at.setdefault(name, []).append((self.vt.now_ns() - self.epoch) / P)

        return run


async def started(vt: VirtualTime, sched: gridtick.Scheduler) -> None:
    await sched.__aenter__()
    await vt.settle()


async def test_issue_example_add_pause_resume_retime() -> None:
    """1 ms task; 2 ms task added at 5.3 runs at 6, 8, 10; paused at 12.5, resumed at 16.5
    it runs at 12 then 18 with 2 paused slots; re-timed to 3 ms at 20.5 it runs at 21, 24, 27."""
    vt = VirtualTime()
    runs = Runs(vt)
    sched = vt.scheduler()
    sched.add_cyclic(runs.body("fast"), period_ns=P, name="fast")
    await started(vt, sched)
    assert sched.epoch_ns is not None
    epoch = runs.epoch = sched.epoch_ns
    await vt.advance_to(epoch + 5_300_000)
    sched.add_cyclic(runs.body("slow"), period_ns=2 * P, name="slow")
    await vt.advance_to(epoch + 12_500_000)
    sched.pause("slow")
    assert sched.stats()["slow"].paused
    await vt.advance_to(epoch + 16_500_000)
    sched.resume("slow")
    await vt.advance_to(epoch + 20_500_000)
    sched.reschedule("slow", period_ns=3 * P)
    await vt.advance_to(epoch + 27_000_000)
    await sched.__aexit__(None, None, None)
    assert runs.at["slow"] == [6, 8, 10, 12, 18, 20, 21, 24, 27]
    assert runs.at["fast"] == [float(k) for k in range(1, 28)]
    slow = sched.stats()["slow"]
    assert (slow.cycles, slow.skipped_slots, slow.paused_slots, slow.segment) == (9, 0, 2, 1)
    assert slow.period_ns == 3 * P
    assert slow.lateness.max_ns == 0  # every run on its own lattice, never late
    assert sched.stats()["fast"].skipped_slots == 0


async def test_base_period_change_rearms_the_timer_on_the_same_epoch() -> None:
    """Adding a 1 ms task to a 4 ms set re-arms the master timer at the next 1 ms boundary."""
    vt = VirtualTime()
    runs = Runs(vt)
    sched = vt.scheduler()
    sched.add_cyclic(runs.body("slow"), period_ns=4 * P, name="slow")
    await started(vt, sched)
    epoch = runs.epoch = sched.epoch_ns or 0
    timer = vt.timers[-1]
    assert timer.armings == [(epoch + 4 * P, 4 * P)]
    await vt.advance_to(epoch + 4_500_000)
    sched.add_cyclic(runs.body("fast"), period_ns=P, name="fast")
    assert timer.armings[-1] == (epoch + 5 * P, P)
    await vt.advance_to(epoch + 8_200_000)
    fut = sched.remove("fast")
    assert timer.armings[-1] == (epoch + 12 * P, 4 * P)  # coarser again
    await vt.advance_to(epoch + 12 * P)
    await sched.__aexit__(None, None, None)
    assert runs.at["fast"] == [5, 6, 7, 8]
    assert runs.at["slow"] == [4, 8, 12]
    stats = await fut  # type: ignore[misc]
    assert (stats.cycles, stats.skipped_slots) == (4, 0)


async def test_removed_task_never_runs_again_and_name_starts_fresh() -> None:
    """After remove() the task never runs; a re-added name is a new task, fresh stats."""
    vt = VirtualTime()
    runs = Runs(vt)
    sched = vt.scheduler()
    sched.add_cyclic(runs.body("a"), period_ns=P, name="a")
    await started(vt, sched)
    epoch = runs.epoch = sched.epoch_ns or 0
    await vt.advance_to(epoch + 3 * P)
    future = sched.remove("a")
    assert isinstance(future, asyncio.Future)
    assert "a" not in sched.stats()
    final = await future
    assert final.cycles == 3
    sched.add_cyclic(runs.body("a2"), period_ns=P, name="a")
    await vt.advance_to(epoch + 5 * P)
    await sched.__aexit__(None, None, None)
    assert runs.at["a"] == [1, 2, 3]
    assert runs.at["a2"] == [4, 5]
    assert sched.stats()["a"].cycles == 2


async def test_remove_waits_for_the_run_in_flight_or_cancels_it() -> None:
    """The future resolves after the run in flight; cancel=True cancels it (not a fault)."""
    vt = VirtualTime()
    sched = vt.scheduler()
    finished: list[str] = []

    async def slow(name: str) -> None:
        try:
            await vt.sleep(3 * P // 2)
            finished.append(name)
        except asyncio.CancelledError:
            finished.append(f"{name} cancelled")
            raise

    sched.add_cyclic(lambda: slow("keep"), period_ns=4 * P, name="keep")
    sched.add_cyclic(lambda: slow("cut"), period_ns=4 * P, name="cut", group="other")
    await started(vt, sched)
    epoch = sched.epoch_ns or 0
    await vt.advance_to(epoch + 4 * P + P // 2)  # both runs in flight
    keep, cut = sched.remove("keep"), sched.remove("cut", cancel=True)
    await vt.settle()
    assert cut.done() and not keep.done()
    assert finished == ["cut cancelled"]
    await vt.advance_to(epoch + 6 * P)
    assert keep.done()
    await sched.__aexit__(None, None, None)
    assert finished == ["cut cancelled", "keep"]
    assert (keep.result().cycles, keep.result().faults) == (1, 0)
    assert (cut.result().cycles, cut.result().faults) == (1, 0)


async def test_reschedule_waits_for_the_run_in_flight() -> None:
    """A re-timing asked for during a run takes effect on the first new slot after it."""
    vt = VirtualTime()
    starts: list[float] = []
    sched = vt.scheduler()

    async def body() -> None:
        starts.append((vt.now_ns() - (sched.epoch_ns or 0)) / P)
        if len(starts) == 1:
            await vt.sleep(2_500_000)

    sched.add_cyclic(body, period_ns=5 * P, name="t")
    await started(vt, sched)
    epoch = sched.epoch_ns or 0
    await vt.advance_to(epoch + 5 * P + 100_000)  # in flight until 7.5 ms
    sched.reschedule("t", period_ns=2 * P)
    await vt.advance_to(epoch + 12 * P)
    await sched.__aexit__(None, None, None)
    assert starts == [5, 8, 10, 12]  # first 2 ms slot after 7.5 ms is 8 ms
    assert sched.stats()["t"].segment == 1


async def test_reschedule_of_a_paused_task_keeps_it_paused() -> None:
    """Paused, re-timed, still paused; resumed, it runs on its new lattice."""
    vt = VirtualTime()
    runs = Runs(vt)
    sched = vt.scheduler()
    sched.add_cyclic(runs.body("t"), period_ns=P, name="t")
    await started(vt, sched)
    epoch = runs.epoch = sched.epoch_ns or 0
    await vt.advance_to(epoch + 2 * P)
    sched.pause("t")
    sched.pause("t")  # a no-op
    await vt.advance_to(epoch + 3_500_000)
    sched.reschedule("t", period_ns=2 * P)
    await vt.advance_to(epoch + 7 * P)
    assert runs.at["t"] == [1, 2]
    assert sched.stats()["t"].paused
    sched.resume("t")
    sched.resume("t")  # a no-op
    await vt.advance_to(epoch + 10 * P)
    await sched.__aexit__(None, None, None)
    assert runs.at["t"] == [1, 2, 8, 10]
    stats = sched.stats()["t"]
    # old lattice: 3 ms paused; the new segment's 4 and 6 ms come before its first run
    # (at 8 ms), so like skips before a first run they do not count
    assert (stats.paused_slots, stats.skipped_slots, stats.cycles, stats.segment) == (1, 0, 4, 1)


async def test_events_logged_with_first_slots() -> None:
    """task_added / paused / resumed / rescheduled / removed carry integer ns fields."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="base")
    with capture_logs() as logs:
        await started(vt, sched)
        epoch = sched.epoch_ns or 0
        await vt.advance_to(epoch + 1_500_000)
        sched.add_cyclic(lambda: None, period_ns=2 * P, name="t")
        await vt.advance_to(epoch + 2_500_000)
        sched.pause("t")
        await vt.advance_to(epoch + 6_500_000)
        sched.resume("t")
        sched.reschedule("t", period_ns=3 * P, offset_ns=P)
        await vt.advance_to(epoch + 8 * P)
        sched.remove("t")
        await sched.__aexit__(None, None, None)
    events = {e["event"]: e for e in logs if e["event"].startswith("task_")}
    assert events["task_added"]["first_slot_ns"] == epoch + 2 * P
    assert events["task_paused"]["first_slot_ns"] == epoch + 4 * P
    assert events["task_resumed"]["first_slot_ns"] == epoch + 8 * P
    assert events["task_resumed"]["paused_slots"] == 2  # 4 and 6 ms
    assert events["task_rescheduled"]["first_slot_ns"] == epoch + 7 * P
    assert events["task_rescheduled"]["segment"] == 1
    assert events["task_removed"]["cycles"] == 2  # 2 ms and 7 ms
    assert events["task_removed"]["paused_slots"] == 2


async def test_reschedule_to_the_same_lattice_changes_nothing() -> None:
    """A reschedule to the period and offset a task has is no change: no new segment, no
    event, the same runs; a real change afterwards still starts segment 1."""
    vt = VirtualTime()
    runs = Runs(vt)
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(runs.body("t"), period_ns=2 * P, offset_ns=P, name="t")
    with capture_logs() as logs:
        await started(vt, sched)
        epoch = runs.epoch = sched.epoch_ns or 0
        await vt.advance_to(epoch + 4_500_000)
        sched.reschedule("t", period="2ms")  # the offset kept: the same lattice
        sched.reschedule("t", period_ns=2 * P, offset="1ms")
        await vt.advance_to(epoch + 8_500_000)
        assert sched.stats()["t"].segment == 0
        sched.reschedule("t", period_ns=3 * P, offset_ns=0)
        await vt.advance_to(epoch + 12_500_000)
        await sched.__aexit__(None, None, None)
    assert runs.at["t"] == [3.0, 5.0, 7.0, 9.0, 12.0]  # 1 ms is before the first slot
    rescheduled = [e for e in logs if e["event"] == "task_rescheduled"]
    assert [(e["period_ns"], e["segment"]) for e in rescheduled] == [(3 * P, 1)]
    assert sched.stats()["t"].segment == 1


async def test_bad_changes_leave_the_scheduler_as_it_was() -> None:
    """Unknown name, bad period, duplicate, too fine a base: clear errors, nothing changed."""
    vt = VirtualTime()
    sched = vt.scheduler()
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    await started(vt, sched)
    timer = vt.timers[-1]
    before = (sched.task_names, sched.base_period_ns, list(timer.armings))
    with pytest.raises(
        ConfigurationError, match=r"^`name` must be a registered task \(got 'x'\)$"
    ):
        sched.remove("x")
    with pytest.raises(ConfigurationError, match=r"^`name` must be a registered task"):
        sched.pause("x")
    with pytest.raises(ConfigurationError, match=r"^`period` must be positive \(got -1\)$"):
        sched.reschedule("t", period=-1)
    with pytest.raises(ConfigurationError, match=r"^`name` must be unique"):
        sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with pytest.raises(
        ConfigurationError,
        match=r"^`period_ns` would make the base period .* 50000 ns, below `min_base_period` "
        r"100000 ns \(got period_ns=50000\)$",
    ):
        sched.add_cyclic(lambda: None, period_ns=50_000, name="u")
    with pytest.raises(ConfigurationError, match=r"below `min_base_period`"):
        sched.reschedule("t", period_ns=30_000)
    assert (sched.task_names, sched.base_period_ns, timer.armings) == before
    await sched.__aexit__(None, None, None)
    with pytest.raises(SchedulerStateError, match=r"state is closed"):
        sched.remove("t")


async def test_changes_from_another_thread() -> None:
    """From a thread: errors raise there, changes apply on the loop, remove gives a
    concurrent future."""
    vt = VirtualTime()
    runs = Runs(vt)
    sched = vt.scheduler()
    sched.add_cyclic(runs.body("t"), period_ns=P, name="t")
    await started(vt, sched)
    epoch = runs.epoch = sched.epoch_ns or 0
    await vt.advance_to(epoch + 2 * P)
    out: dict[str, object] = {}

    def worker() -> None:
        try:
            sched.remove("nope")
        except ConfigurationError as exc:
            out["error"] = str(exc)
        sched.add_cyclic(runs.body("u"), period_ns=2 * P, name="u")
        out["future"] = sched.remove("t")

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    future = out["future"]
    assert isinstance(future, concurrent.futures.Future)
    await vt.advance_to(epoch + 6 * P)
    await sched.__aexit__(None, None, None)
    assert out["error"] == "`name` must be a registered task (got 'nope')"
    assert future.result(timeout=1).cycles == 2
    assert runs.at["t"] == [1, 2]
    assert runs.at["u"] == [4, 6]


async def test_event_task_added_and_removed_live() -> None:
    """An event task added while running fires; removed, its trigger wakes nothing."""
    vt = VirtualTime()
    sched = vt.scheduler()
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    trigger = gridtick.Trigger()
    hits: list[int] = []
    await started(vt, sched)
    sched.add_event(lambda: hits.append(1), trigger, name="e")
    await vt.settle()
    trigger.fire()
    await vt.settle()
    assert hits == [1]
    await sched.remove("e")  # type: ignore[misc]
    trigger.fire()
    await vt.settle()
    await sched.__aexit__(None, None, None)
    assert hits == [1]


async def test_a_body_removing_another_task_in_its_pass() -> None:
    """A body removing a task due later in the same pass: that task does not run."""
    vt = VirtualTime()
    ran: list[str] = []
    sched = vt.scheduler()

    def first() -> None:
        ran.append("first")
        if len(ran) == 1:
            sched.remove("second")

    sched.add_cyclic(first, period_ns=P, name="first")
    sched.add_cyclic(lambda: ran.append("second"), period_ns=P, name="second")
    await started(vt, sched)
    await vt.advance(3 * P)
    await sched.__aexit__(None, None, None)
    assert ran == ["first", "first", "first"]


async def test_scheduler_stopped_counts_buffered_runs() -> None:
    """scheduler_stopped's cycles include runs still buffered (no window flushed them)."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with capture_logs() as logs:
        await vt.run(sched, 20 * P)
    stopped = next(e for e in logs if e["event"] == "scheduler_stopped")
    assert stopped["cycles"] == sched.stats()["t"].cycles == 20


@pytest.mark.parametrize("log_cycles", [False, True])
async def test_every_live_change_passes_the_audit(tmp_path: Path, log_cycles: bool) -> None:
    """A real log of adds, pauses (before and after a re-timing), re-timings, removal and
    re-adding, with windows and per-run events: `gridtick audit` accounts every slot."""
    import structlog

    log = tmp_path / "live.jsonl"
    with open(log, "w", encoding="utf-8") as f:
        logger = structlog.wrap_logger(
            structlog.WriteLogger(f),
            processors=[structlog.processors.add_log_level, structlog.processors.JSONRenderer()],
        )
        start = 1_000_000_000  # the virtual clock's start: the epoch, in ms 1000
        vt = VirtualTime(
            start,
            # a late wake every 37 ms, and a 6 ms stall across the re-timing at 90 ms, so
            # the old segment ends with slots left unserved
            wake_latency_ns=lambda e: (
                6_000_000
                if e // P == start // P + 86
                else 1_500_000
                if e // P % 37 == 0
                else 20_000
            ),
        )
        sched = vt.scheduler(logger=logger, log_window=0.01, log_cycles=log_cycles)
        sched.add_cyclic(lambda: None, period_ns=P, name="control")
        await started(vt, sched)
        epoch = sched.epoch_ns or 0
        steps = [
            (5, lambda: sched.add_cyclic(lambda: None, period="2ms", name="a")),
            (30, lambda: sched.pause("a")),
            (45, lambda: sched.reschedule("a", period="3ms")),  # paused: stays paused
            (60, lambda: sched.resume("a")),
            (90, lambda: sched.reschedule("a", period="5ms", offset="1ms")),
            (120, lambda: sched.remove("a")),
            (121, lambda: sched.add_cyclic(lambda: None, period="4ms", name="a")),
            (150, lambda: sched.pause("a")),
            (170, lambda: sched.resume("a")),
        ]
        for at_ms, change in steps:
            await vt.advance_to(epoch + at_ms * P + P // 3)
            change()
        await vt.advance_to(epoch + 200 * P)
        await sched.__aexit__(None, None, None)
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", str(log)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert audit.returncode == 0, audit.stdout + audit.stderr


async def test_fd_event_task_added_and_removed_live() -> None:
    """An fd-triggered task added while running runs when its fd is readable; removed, the
    fd is no longer watched (its data stays unread)."""
    import socket

    vt = VirtualTime()
    sched = vt.scheduler()
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    a, b = socket.socketpair()
    a.setblocking(False)
    got: list[bytes] = []
    try:
        await started(vt, sched)
        sched.add_event(lambda: got.append(a.recv(16)), a, name="reader")
        b.send(b"one")
        for _ in range(20):
            await vt.settle()
            if got:
                break
        assert got == [b"one"]
        await sched.remove("reader")  # type: ignore[misc]
        b.send(b"two")
        for _ in range(20):
            await vt.settle()
        await sched.__aexit__(None, None, None)
        assert got == [b"one"]
        assert a.recv(16) == b"two"
    finally:
        a.close()
        b.close()


async def _changer_run(
    consume_ns: int, then: str | None = None
) -> tuple[Runs, gridtick.Scheduler]:
    """A 1 ms control task (slots 1, 2, ... ms); at 1.5 ms a body adds "new" (1 ms) and
    keeps the loop for ``consume_ns``; ``then`` at 1.97 ms, from the test (not a pass):
    "remove" or "stop"."""
    vt = VirtualTime()
    runs = Runs(vt)
    sched = vt.scheduler()
    sched.add_cyclic(runs.body("control"), period_ns=P, name="control")

    def changer() -> None:
        runs.body("changer")()
        if len(runs.at["changer"]) == 1:
            sched.add_cyclic(runs.body("new"), period_ns=P, name="new")
            vt.consume(consume_ns)

    sched.add_cyclic(changer, period_ns=P, offset_ns=P // 2, name="changer", group="changes")
    await started(vt, sched)
    assert sched.epoch_ns is not None
    runs.epoch = sched.epoch_ns
    await vt.advance_to(sched.epoch_ns + 1_970_000)
    if then == "remove":
        final = sched.remove("new")
        await vt.advance_to(sched.epoch_ns + 4 * P)
        assert (await final).cycles == 0  # type: ignore[misc]
    elif then != "stop":
        await vt.advance_to(sched.epoch_ns + 4 * P)
    await sched.__aexit__(None, None, None)
    return runs, sched


async def test_a_change_from_a_pass_near_the_next_slot_waits_for_its_runs() -> None:
    """A change asked for 50 µs before the next slot is applied after that slot's runs
    started (the slot is not delayed); with time to spare it is applied right away."""
    runs, sched = await _changer_run(consume_ns=450_000)
    assert runs.at["control"] == [1, 2, 3, 4]  # on time: the add did not run into slot 2
    assert runs.at["new"] == [3, 4]  # added after slot 2 started: first slot 3
    assert sched.stats()["control"].lateness.max_ns == 0
    runs, _ = await _changer_run(consume_ns=0)
    assert runs.at["new"] == [2, 3, 4]  # applied at 1.5 ms: first slot 2


async def test_a_held_change_keeps_its_order_and_is_applied_at_stop() -> None:
    """A change asked for while one is held goes after it; a held change is applied at stop."""
    runs, sched = await _changer_run(consume_ns=450_000, then="remove")
    assert "new" not in runs.at and "new" not in sched.stats()  # added, then removed
    with capture_logs() as logs:
        runs, sched = await _changer_run(consume_ns=450_000, then="stop")
    assert "new" in sched.stats() and "new" not in runs.at  # registered, never ran
    assert [e["event"] for e in logs].count("scheduler_stopped") == 1
