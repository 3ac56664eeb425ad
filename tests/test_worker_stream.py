"""A Worker's statistics stream: the parent's copy of the account gives the child's stats."""

from __future__ import annotations

import asyncio
import pickle
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gridtick
from gridtick._isolation._worker._stream import StreamMirror, take_row
from gridtick._record import _telemetry as telemetry_module
from gridtick.testing import VirtualTime

MS = 1_000_000

# One step of a script: what happens to the tasks, then time moves on, then (maybe) a
# stream message is taken and the parent's statistics are compared with the child's.
_ACTIONS = st.sampled_from(
    ["none", "none", "none", "reschedule", "pause", "resume", "readd", "fault", "stall"]
)
_STEPS = st.lists(st.tuples(_ACTIONS, st.integers(1, 400), st.booleans()), min_size=1, max_size=25)


def _scripted(vt: VirtualTime, seed: int) -> tuple[Any, dict[str, Any]]:
    """A scheduler with a 1 ms task (random body times), a 3 ms one that faults on demand
    and an event task, on a virtual time whose wakes are late by a varying amount."""
    sched = vt.scheduler(log_window=None)
    state: dict[str, Any] = {"fault": False, "n": seed}

    def busy() -> None:
        state["n"] = (state["n"] * 1103515245 + 12345) % 2**31
        vt.consume(20_000 + state["n"] % 300_000)

    def flaky() -> None:
        if state["fault"]:
            state["fault"] = False
            raise RuntimeError("scripted")

    sched.add_cyclic(busy, period_ns=MS, name="fast")
    sched.add_cyclic(flaky, period_ns=3 * MS, name="slow")
    state["event"] = gridtick.Trigger()
    sched.add_event(lambda: None, state["event"], name="event")
    return sched, state


def _act(sched: Any, vt: VirtualTime, state: dict[str, Any], action: str) -> None:
    if action == "reschedule":
        period = sched.stats()["slow"].period_ns
        sched.reschedule("slow", period_ns=2 * MS if period == 3 * MS else 3 * MS)
    elif action == "pause" and not sched.stats()["slow"].paused:
        sched.pause("slow")
    elif action == "resume" and sched.stats()["slow"].paused:
        sched.resume("slow")
    elif action == "readd":
        sched.remove("fast")
        sched.add_cyclic(lambda: vt.consume(50_000), period_ns=MS, name="fast")
    elif action == "fault":
        state["fault"] = True
        state["event"].fire()
    elif action == "stall":
        vt.consume(7 * MS + 300_000)  # skipped slots, a merged wake


def _message(sched: Any) -> list[Any]:
    rows = [take_row(sched, name) for name in sched.task_names]
    return pickle.loads(pickle.dumps([r for r in rows if r is not None]))  # it crosses a pipe


async def _stopped(vt: VirtualTime, sched: Any, run: asyncio.Task[None]) -> None:
    """Stop ``sched`` and let virtual time pass until its run has ended."""
    sched.stop()
    while not run.done():
        await vt.advance(MS)
    await run


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps=_STEPS, seed=st.integers(0, 2**16), latency=st.integers(0, 400_000))
def test_the_parents_account_gives_the_childs_stats_exactly(
    steps: list[tuple[str, int, bool]], seed: int, latency: int
) -> None:
    """At every message (or after a few, queued), the statistics the parent computes from
    the rows equal the child's ``stats()`` at that instant: re-timing (a new segment),
    pauses, a task re-added under its name, faults, skipped slots and merged wakes, the
    lateness split."""

    async def main() -> None:
        vt = VirtualTime(
            wake_latency_ns=lambda expiry: (expiry // MS * 7919) % (latency + 1),
            loop_delay_ns=lambda expiry: (expiry // MS * 104729) % 60_000,
        )
        sched, state = _scripted(vt, seed)
        mirror = StreamMirror()
        run = asyncio.get_running_loop().create_task(sched.run())
        await vt.settle()
        for action, ms, take in steps:
            _act(sched, vt, state, action)
            await vt.advance(ms * MS)
            if take:
                mirror.apply(vt.now_ns(), _message(sched))
                if ms % 2:  # else queued: taken in with the next ones
                    assert mirror.stats() == sched.stats()
        mirror.apply(vt.now_ns(), _message(sched))
        expected = sched.stats()
        assert mirror.stats() == expected
        assert expected["fast"].lateness_split is not None  # the split is compared too
        await _stopped(vt, sched, run)

    asyncio.run(main())


@pytest.mark.asyncio
async def test_rows_carry_changes_not_the_account() -> None:
    """After the first row, a row carries the values put into the histograms since the
    last one (not the buckets), and a tap nobody takes for long is dropped: the next row
    carries the state again, and the parent's figures stay exact."""
    vt = VirtualTime(wake_latency_ns=lambda expiry: (expiry // MS * 7919) % 250_000)
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=MS, name="t")
    mirror = StreamMirror()
    run = asyncio.get_running_loop().create_task(sched.run())
    await vt.advance(600 * MS)
    first = take_row(sched, "t")
    assert first is not None and first[2] is not None and first[3] is None  # the state
    mirror.apply(vt.now_ns(), [first])
    await vt.advance(600 * MS)  # the background fold puts two pieces of each series in
    second = take_row(sched, "t")
    assert second is not None and second[2] is None
    changes = second[3]
    assert {c[0] for c in changes} == {
        telemetry_module.TAP_LATENESS,
        telemetry_module.TAP_EXEC,
        telemetry_module.TAP_JITTER,
    }
    # every run since the first row: in a change or still pending, once
    lateness = [v for c in changes if c[0] == telemetry_module.TAP_LATENESS for v in c[3]]
    assert len(lateness) + len(second[4][2]) == 600 + len(first[4][2])
    mirror.apply(vt.now_ns(), [second])
    assert mirror.stats() == sched.stats()
    tel = sched._tasks.by_name["t"].telemetry
    tel.tap = [(telemetry_module.TAP_EXEC, [])] * telemetry_module._TAP_MAX  # a full tap
    await vt.advance(300 * MS)
    assert tel.tap is None  # dropped at its next change
    third = take_row(sched, "t")
    assert third is not None and third[2] is not None  # the state again
    mirror.apply(vt.now_ns(), [third])
    assert mirror.stats() == sched.stats()
    await _stopped(vt, sched, run)


@pytest.mark.asyncio
async def test_a_removed_task_leaves_the_parents_stats() -> None:
    """``forget`` (the reply to a removal) drops a task at once, and a task missing from a
    message is gone too; one re-added under its name comes back with its new account;
    ``reset`` (a new child) starts from complete statistics again."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=MS, name="a")
    sched.add_cyclic(lambda: None, period_ns=2 * MS, name="b")
    mirror = StreamMirror()
    run = asyncio.get_running_loop().create_task(sched.run())
    await vt.advance(50 * MS)
    mirror.apply(vt.now_ns(), _message(sched))
    assert set(mirror.stats()) == {"a", "b"} and mirror.ns == vt.now_ns()
    sched.remove("b")
    mirror.forget("b")
    assert set(mirror.stats()) == {"a"}
    sched.add_cyclic(lambda: None, period_ns=5 * MS, name="b")
    await vt.advance(20 * MS)
    mirror.apply(vt.now_ns(), _message(sched))
    assert mirror.stats() == sched.stats()
    assert mirror.stats()["b"].period_ns == 5 * MS
    sched.remove("a")  # no forget: the next message leaves it out
    await vt.advance(10 * MS)
    mirror.apply(vt.now_ns(), _message(sched))
    assert mirror.stats() == sched.stats() and set(sched.stats()) == {"b"}
    final = sched.stats()
    mirror.reset(123, final)
    assert mirror.stats() == final and mirror.ns == 123
    await _stopped(vt, sched, run)


@pytest.mark.asyncio
async def test_rows_every_100_ms_leave_the_background_fold_its_turn() -> None:
    """Rows replay the buffered runs before its batch is full; the fold that batch would
    have asked for is asked for once the values wait, so they do not pile up."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=MS, name="t")
    run = asyncio.get_running_loop().create_task(sched.run())
    tel = sched._tasks.by_name["t"].telemetry
    most = 0
    for _ in range(30):
        await vt.advance(100 * MS)
        take_row(sched, "t")
        most = max(most, len(tel._lat), len(tel._exe), len(tel._jit))
    assert most < 2 * telemetry_module._BATCH
    assert tel.lateness.count > 3_000 - 2 * telemetry_module._BATCH  # folded as it went
    await _stopped(vt, sched, run)


@pytest.mark.asyncio
async def test_unread_messages_are_taken_in_before_they_pile_up() -> None:
    """Messages nobody reads wait at most ``_QUEUED`` deep; the figures stay exact."""
    from gridtick._isolation._worker import _stream as _worker_stream

    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: vt.consume(10_000), period_ns=MS, name="t")
    mirror = StreamMirror()
    run = asyncio.get_running_loop().create_task(sched.run())
    for _ in range(_worker_stream._QUEUED + 5):
        await vt.advance(100 * MS)
        mirror.apply(vt.now_ns(), _message(sched))
        assert len(mirror._queued) < _worker_stream._QUEUED
    assert len(mirror._queued) == 5
    assert mirror.stats() == sched.stats() and not mirror._queued
    await _stopped(vt, sched, run)
