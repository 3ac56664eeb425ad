"""Why a wake was late: the host/loop split of the master timer's wakes."""

from __future__ import annotations

import asyncio
import time

import pytest
import uvloop
from structlog.testing import capture_logs

import gridtick
import gridtick.testing
from gridtick._wake._congestion import WakeJournal, split_wake

P = 1_000_000


@pytest.mark.parametrize(
    ("late", "expiry", "call", "ret", "host"),
    [
        (300, 1000, 500, 1100, 100),  # in select at expiry: 100 host, 200 behind callbacks
        (300, 1000, 1200, 1210, 10),  # busy at expiry: only the select itself is the host's
        (50, 1000, 900, 1050, 50),  # nothing ran ahead of the tick: all host
        (50, 1000, 900, 1200, 50),  # clock reads straddling: clamped to the lateness
        (50, 1000, 1100, 1090, 0),  # never negative
    ],
)
def test_split_wake(late: int, expiry: int, call: int, ret: int, host: int) -> None:
    """The host's part is from the later of expiry and select call to its return."""
    assert split_wake(late, expiry, call, ret) == host


@pytest.mark.realtime
def journal_of(expiries: list[int]) -> WakeJournal:
    journal = WakeJournal()
    for e in expiries:
        journal.add(e, e // 10, e // 100)  # distinct parts per tick
    return journal


@pytest.mark.parametrize(
    "asked",
    [
        [3000, 4000, 5000],  # consecutive ticks: one slice
        [2000, 4000, 6000, 8000],  # a task of twice the base period: a strided slice
        [2000, 3000, 6000],  # a skip between runs
        [7000],  # one run
        [500, 1000, 2000],  # a tick before the measurement began
        [9000, 13000, 14000],  # a rearm changed the tick spacing (13 000 not journaled)
    ],
)
def test_wake_journal_parts_are_exactly_the_asked_ticks(asked: list[int]) -> None:
    """Each journaled tick asked for gets its own parts, in order; the others are left out."""
    journal = journal_of(
        [1000, 2000, 3000, 4000, 5000, 6000, 7000, 8000, 9000, 10000, 12000, 14000]
    )
    kept = [e for e in asked if e in journal.order]
    assert journal.parts(asked) == (
        kept,
        [e // 10 for e in kept],
        [e // 100 for e in kept],
        [e // 10 + e // 100 for e in kept],
    )


def test_wake_journal_trim_keeps_the_later_ticks() -> None:
    """Trimming drops the ticks before the instant; the rest keep their parts."""
    journal = journal_of([1000, 2000, 3000, 4000])
    journal.trim(2500)
    assert (len(journal), journal.last_ns) == (2, 4000)
    assert journal.parts([2000, 3000, 4000]) == ([3000, 4000], [300, 400], [30, 40], [330, 440])
    journal.trim(5000)
    assert (len(journal), journal.last_ns) == (0, -1)


def test_busy_loop_is_reported_as_loop_congestion() -> None:
    """Callbacks blocking the loop for 2 ms make wakes late by the loop, not the host."""

    async def main() -> tuple[gridtick.WakeStats, list[dict[str, object]]]:
        sched = gridtick.Scheduler(congestion_threshold=0.0005)
        sched.add_cyclic(lambda: None, period_ns=P, name="t")
        loop = asyncio.get_running_loop()

        def hog() -> None:
            end = time.monotonic() + 0.002
            while time.monotonic() < end:
                pass
            handles.append(loop.call_later(0.005, hog))

        handles: list[asyncio.TimerHandle] = []
        with capture_logs() as logs:
            async with sched:
                hog()
                await asyncio.sleep(0.3)
                handles[-1].cancel()
        return sched.wake_stats(), logs

    stats, logs = asyncio.run(main())
    assert stats.split and stats.host is not None and stats.loop is not None
    assert stats.wakes >= 20  # fewer than ticks: a 2 ms hog merges them
    assert stats.congested_wakes >= 2  # one wake in three or so waits behind a hog
    assert stats.loop.max_ns >= 1_000_000
    congested = [e for e in logs if e["event"] == "loop_congested"]
    assert congested and int(congested[0]["loop_ns"]) > int(congested[0]["host_ns"])  # type: ignore[call-overload]
    stopped = next(e for e in logs if e["event"] == "scheduler_stopped")
    assert stopped["congested_wakes"] == stats.congested_wakes


@pytest.mark.realtime
def test_uvloop_has_no_split() -> None:
    """On uvloop the wakes' lateness is kept, the host/loop split is not available."""

    async def main() -> gridtick.WakeStats:
        sched = gridtick.Scheduler()
        sched.add_cyclic(lambda: None, period_ns=P, name="t")
        async with sched:
            await asyncio.sleep(0.05)
        return sched.wake_stats()

    stats = uvloop.run(main())
    assert (stats.split, stats.host, stats.loop, stats.wakes) == (False, None, None, 0)


async def _stalls(**virtual: object) -> tuple[gridtick.WakeStats, list[dict[str, object]]]:
    vt = gridtick.testing.VirtualTime(**virtual)  # type: ignore[arg-type]
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="tick")
    with capture_logs() as logs:
        await vt.run(sched, 100 * P)
    return sched.wake_stats(), logs


def _late_at(slot: int, late_ns: int, usual_ns: int) -> object:
    expiry = 1_000_000_000 + slot * P  # VirtualTime starts at 1 s; the epoch is the start
    return lambda e: late_ns if e == expiry else usual_ns


@pytest.mark.parametrize(
    ("virtual", "blocked", "parts", "host_stalls"),
    [
        # the host delivered slot 40's wake 2.5 ms late, the loop idle: the host's
        ({"wake_latency_ns": _late_at(40, 2_500_000, 20_000)}, 2_500_000, (2_500_000, 0), 1),
        # the wake, on time, waited 2.5 ms behind other callbacks: the loop's
        (
            {"wake_latency_ns": 20_000, "loop_delay_ns": _late_at(40, 2_500_000, 0)},
            2_520_000,
            (20_000, 2_500_000),
            0,
        ),
    ],
    ids=["host", "loop"],
)
@pytest.mark.asyncio
async def test_a_stall_is_the_host_s_when_its_host_part_is_at_least_half(
    virtual: dict[str, object], blocked: int, parts: tuple[int, int], host_stalls: int
) -> None:
    """One stall of two missed ticks: both parts logged, counted in wake_stats and at stop."""
    wakes, logs = await _stalls(**virtual)
    (stalled,) = [e for e in logs if e["event"] == "loop_stalled"]
    assert stalled["missed_ticks"] == 2 and stalled["blocked_ns"] == blocked
    assert (stalled["host_ns"], stalled["loop_ns"]) == parts
    assert (wakes.stalls, wakes.host_stalls) == (1, host_stalls)
    (stopped,) = [e for e in logs if e["event"] == "scheduler_stopped"]
    assert (stopped["loop_stalls"], stopped["host_stalls"]) == (1, host_stalls)


@pytest.mark.realtime
def test_uvloop_counts_stalls_but_not_whose() -> None:
    """Without the split a stall is counted; whose it was is not said (None, no fields)."""

    async def main() -> tuple[gridtick.WakeStats, list[dict[str, object]]]:
        sched = gridtick.Scheduler(log_window=None)
        sched.add_cyclic(lambda: time.sleep(0.004), period_ns=P, name="blocking")
        with capture_logs() as logs:
            await sched.run(0.05)
        return sched.wake_stats(), logs

    wakes, logs = uvloop.run(main())
    assert wakes.stalls >= 1 and wakes.host_stalls is None
    stalled = [e for e in logs if e["event"] == "loop_stalled"]
    assert stalled and all("host_ns" not in e for e in stalled)
    (stopped,) = [e for e in logs if e["event"] == "scheduler_stopped"]
    assert "host_stalls" not in stopped


@pytest.mark.asyncio
async def test_a_stall_through_a_precision_wake_is_split_against_the_armed_time() -> None:
    """With a 100 µs lead, the host part runs from the armed expiry, before the grid point."""
    armed = 1_000_000_000 + 40 * P - 100_000  # the timer expires 100 µs before the point
    vt = gridtick.testing.VirtualTime(
        wake_latency_ns=lambda e: 2_500_000 if e == armed else 20_000
    )
    sched = vt.scheduler(log_window=None, lead="100us")
    sched.add_cyclic(lambda: None, period_ns=P, name="tick")
    with capture_logs() as logs:
        await vt.run(sched, 100 * P)
    (stalled,) = [e for e in logs if e["event"] == "loop_stalled"]
    assert stalled["blocked_ns"] == 2_400_000  # after the grid point the tick was armed for
    assert (stalled["host_ns"], stalled["loop_ns"]) == (2_500_000, 0)
    assert (sched.wake_stats().stalls, sched.wake_stats().host_stalls) == (1, 1)
