"""Threads and several schedulers: thread-safe fires, one loop per thread, fd triggers."""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import Callable

import pytest

import gridtick
from gridtick import CycleRecord
from gridtick.testing import VirtualTime
from helpers import LoopFactory, NullLogger, loop_factories

MS = 1_000_000


async def noop() -> None:
    pass


async def wait_for(condition: Callable[[], bool], timeout: float) -> bool:
    """Poll ``condition`` on the running loop for at most ``timeout`` seconds."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not condition() and loop.time() < deadline:
        await asyncio.sleep(0.001)
    return condition()


@pytest.mark.realtime
@pytest.mark.parametrize("factory", loop_factories())
def test_fire_threadsafe_hammered_from_eight_threads(factory: LoopFactory) -> None:
    """16 000 thread-safe fires from 8 threads: no error, no lost wake, merged, one in flight."""
    threads_n, fires_each = 8, 2000
    total = threads_n * fires_each
    trigger = gridtick.Trigger("hammer")
    sched = gridtick.Scheduler(logger=NullLogger(), log_window=None)
    lock = threading.Lock()
    fired = [0]  # bumped before each fire, under the lock
    seen, runs, active, peak = [0], [0], [0], [0]
    errors: list[BaseException] = []

    async def on_fire() -> None:
        active[0] += 1
        peak[0] = max(peak[0], active[0])
        runs[0] += 1
        seen[0] = max(seen[0], fired[0])
        if runs[0] % 3 == 0:
            await asyncio.sleep(0)  # some runs suspend: fires land while one is in flight
        active[0] -= 1

    sched.add_event(on_fire, trigger, name="ev")
    sched.add_cyclic(noop, period=0.001, name="tick")

    def hammer() -> None:
        try:
            for i in range(fires_each):
                with lock:
                    fired[0] += 1
                trigger.fire_threadsafe()
                if i % 20 == 0:
                    time.sleep(0.002)  # spread the fires over a few hundred ticks
        except BaseException as exc:  # reported by the assertion below
            errors.append(exc)

    async def main() -> None:
        async with sched:
            threads = [threading.Thread(target=hammer) for _ in range(threads_n)]
            for thread in threads:
                thread.start()
            await asyncio.to_thread(lambda: [thread.join() for thread in threads])
            assert await wait_for(lambda: seen[0] == total, timeout=1.0), (seen, runs)

    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(main())
    assert errors == []
    assert fired[0] == total
    assert seen[0] == total  # a run started after the very last fire
    assert 1 <= runs[0] <= total
    assert peak[0] == 1
    stats = sched.stats()["ev"]
    assert (stats.cycles, stats.faults) == (runs[0], 0)
    assert sched.stats()["tick"].cycles >= 50  # the grid kept ticking meanwhile (~200 ms)
    assert sched.state is gridtick.SchedulerState.CLOSED


@pytest.mark.asyncio
async def test_schedulers_sharing_a_loop_keep_their_own_grids_and_stats() -> None:
    """Two schedulers on one loop and clock: own epochs, timers, skips and stats; one trigger."""
    vt = VirtualTime()
    records: dict[str, list[CycleRecord]] = {"a": [], "b": []}
    trigger = gridtick.Trigger("shared")
    fired: dict[str, int] = {"a": 0, "b": 0}
    a = vt.scheduler(name="a", on_cycle=records["a"].append, log_window=None)
    b = vt.scheduler(name="b", on_cycle=records["b"].append, log_window=None)
    a_runs = [0]

    async def slow_sometimes() -> None:
        a_runs[0] += 1
        if a_runs[0] % 3 == 0:
            await vt.sleep(5 * MS // 2)  # A skips; B must not notice

    def on_event(name: str) -> Callable[[], None]:
        def event() -> None:
            fired[name] += 1

        return event

    a.add_cyclic(slow_sometimes, period_ns=MS, name="t")
    b.add_cyclic(lambda: None, period_ns=3 * MS // 2, offset_ns=MS // 2, name="t")
    a.add_event(on_event("a"), trigger, name="ev")
    b.add_event(on_event("b"), trigger, name="ev")
    loop = asyncio.get_running_loop()
    run_a = loop.create_task(a.run(duration_ns=10 * MS))
    await vt.settle()
    await vt.advance(300_000)
    run_b = loop.create_task(b.run(duration_ns=20 * MS))
    await vt.settle()
    assert a.epoch_ns is not None and b.epoch_ns is not None
    assert b.epoch_ns - a.epoch_ns == 300_000
    await vt.advance(2 * MS)
    trigger.fire()
    while not (run_a.done() and run_b.done()):
        await vt.advance(MS // 2)
    await run_a
    await run_b
    assert [timer.closed for timer in vt.timers] == [True, True], vt.timers
    assert fired == {"a": 1, "b": 1}
    b_starts = [r.start_ns - b.epoch_ns for r in records["b"] if r.task == "t"]
    assert b_starts == [MS // 2 + k * 3 * MS // 2 for k in range(1, 14)]  # to 20 ms
    assert {r.lateness_ns for r in records["b"] if r.task == "t"} == {0}
    a_records = [r for r in records["a"] if r.task == "t"]
    assert {(r.nominal_ns - a.epoch_ns) % MS for r in a_records} == {0}  # A's grid, not B's
    assert min(r.lateness_ns for r in a_records) == 0
    sa, sb = a.stats()["t"], b.stats()["t"]
    assert sa.skipped_slots > 0 and sb.skipped_slots == 0
    assert (sa.cycles, sb.cycles) == (len(a_records), 13)
    assert sa.period_ns == MS and sb.period_ns == 3 * MS // 2


@pytest.mark.realtime
@pytest.mark.parametrize("factory", loop_factories())
def test_one_scheduler_per_thread_each_with_its_own_loop(factory: LoopFactory) -> None:
    """Four threads, each asyncio.run of a 1 ms aligned scheduler for 0.5 s: all hold the grid."""
    threads_n, cycles = 4, 500
    results: dict[int, gridtick.TaskStats] = {}
    epochs: dict[int, int | None] = {}
    errors: list[BaseException] = []

    def worker(i: int) -> None:
        try:
            sched = gridtick.Scheduler(
                name=f"thread{i}", align=True, logger=NullLogger(), log_window=None
            )
            sched.add_cyclic(noop, period=0.001, name="t")
            with asyncio.Runner(loop_factory=factory) as runner:
                runner.run(sched.run(duration=cycles / 1000))
            results[i], epochs[i] = sched.stats()["t"], sched.epoch_ns
        except BaseException as exc:  # reported by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(threads_n)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=10)
    assert errors == []
    assert sorted(results) == list(range(threads_n))
    for i, stats in results.items():
        epoch = epochs[i]
        assert epoch is not None and epoch % MS == 0  # align=True: in phase across threads
        # no slot past the end is ever served; slots before a late first dispatch (four
        # loops contending for the GIL on two cores) are not counted, by the grid's rules
        assert cycles // 2 <= stats.cycles + stats.skipped_slots <= cycles, stats
        assert stats.faults == 0
        assert abs(stats.drift_ns_per_cycle) < 5_000, stats
        assert stats.lateness.p50_ns < 2 * MS, stats


@pytest.mark.realtime
@pytest.mark.parametrize("factory", loop_factories())
def test_fd_trigger_runs_once_per_readable_burst_and_reads_everything(
    factory: LoopFactory,
) -> None:
    """A pipe written from a thread: one run per burst, every byte read, rapid writes merged."""
    bursts, rapid = 50, 200
    r, w = os.pipe()
    os.set_blocking(r, False)
    received = bytearray()
    runs = [0]
    ack = threading.Event()
    errors: list[BaseException] = []
    sched = gridtick.Scheduler(logger=NullLogger(), log_window=None)

    def on_readable() -> None:
        runs[0] += 1
        while True:
            try:
                chunk = os.read(r, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            received.extend(chunk)
        ack.set()

    sched.add_event(on_readable, r, name="pipe")
    sched.add_cyclic(noop, period=0.001, name="tick")
    payloads = [bytes([k % 256]) * (1 + k % 7) for k in range(bursts)]
    rapid_payload = b"r" * 3

    def writer() -> None:
        try:
            for payload in payloads:  # one burst at a time: wait until it was read
                os.write(w, payload)
                if not ack.wait(timeout=2.0):
                    raise TimeoutError("burst not read")
                ack.clear()
            runs_after_bursts.append(runs[0])
            for _ in range(rapid):  # then as fast as possible
                os.write(w, rapid_payload)
        except BaseException as exc:  # reported by the assertion below
            errors.append(exc)

    expected = b"".join(payloads) + rapid_payload * rapid
    runs_after_bursts: list[int] = []

    async def main() -> None:
        async with sched:
            thread = threading.Thread(target=writer)
            thread.start()
            await asyncio.to_thread(thread.join)
            assert await wait_for(lambda: len(received) == len(expected), timeout=1.0)
            await asyncio.sleep(0.01)  # no run without data

    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            runner.run(main())
    finally:
        os.close(r)
        os.close(w)
    assert errors == []
    assert bytes(received) == expected
    assert runs_after_bursts == [bursts]  # exactly one run per burst, none spurious
    assert bursts + 1 <= runs[0] <= bursts + rapid
    stats = sched.stats()["pipe"]
    assert (stats.cycles, stats.faults) == (runs[0], 0)
