"""Real-time options: timer slack, SCHED_FIFO, affinity, garbage collector."""

from __future__ import annotations

import gc
import os

import pytest

import gridtick
from gridtick._wake import _realtime
from gridtick.testing import VirtualTime

P = 1_000_000


@pytest.mark.asyncio
async def test_timer_slack_set_while_running_and_restored() -> None:
    """The dispatch thread runs with 1 µs timer slack and gets its old slack back at stop."""
    before = _realtime.timer_slack_ns()
    if before is None:
        pytest.skip("prctl(PR_GET_TIMERSLACK) is not available on this platform")
    seen: list[int | None] = []
    vt = VirtualTime()
    sched = vt.scheduler()
    sched.add_cyclic(lambda: seen.append(_realtime.timer_slack_ns()), period_ns=P, name="t")
    await vt.run(sched, 2 * P)
    assert seen == [1000, 1000]
    assert _realtime.timer_slack_ns() == before


@pytest.mark.asyncio
async def test_gc_idle_collects_outside_phases_and_restores() -> None:
    """gc='idle' disables automatic collection while running and re-enables it at stop."""
    assert gc.isenabled()
    states: list[bool] = []
    vt = VirtualTime()
    sched = vt.scheduler(gc="idle")

    def body() -> None:
        states.append(gc.isenabled())
        for _ in range(500):  # garbage with reference cycles
            a: list[object] = []
            a.append(a)

    sched.add_cyclic(body, period_ns=P, name="t")
    collections_before = gc.get_stats()[0]["collections"]
    await vt.run(sched, 10 * P)
    assert states == [False] * 10
    assert gc.isenabled()
    assert gc.get_stats()[0]["collections"] > collections_before


def test_bad_realtime_options() -> None:
    """Bad values are refused with the argument named."""
    with pytest.raises(gridtick.ConfigurationError, match=r"^`timer_slack_ns` must be"):
        gridtick.Scheduler(timer_slack_ns=0)
    with pytest.raises(gridtick.ConfigurationError, match=r"^`priority` must be an int in \["):
        gridtick.Scheduler(priority=1000)
    with pytest.raises(gridtick.ConfigurationError, match=r"^`cpus` must be a non-empty subset"):
        gridtick.Scheduler(cpus=[10_000])
    with pytest.raises(gridtick.ConfigurationError, match=r'^`gc` must be "auto" or "idle"'):
        gridtick.Scheduler(gc="off")


@pytest.mark.asyncio
async def test_fifo_refused_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without permission for SCHED_FIFO, run() raises RealtimeError and undoes the rest."""

    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    affinity = os.sched_getaffinity(0)
    vt = VirtualTime()
    sched = vt.scheduler(priority=10, cpus=[min(affinity)])
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    with pytest.raises(_realtime.RealtimeError, match=r"^`priority` 10 needs permission"):
        await sched.run(duration_ns=P)
    assert os.sched_getaffinity(0) == affinity
    assert isinstance(_realtime.RealtimeError("x"), PermissionError)
