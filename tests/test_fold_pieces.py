"""The background fold runs in bounded pieces, each started only with room before a slot."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridtick._core import _upkeep
from gridtick._record import _telemetry as telemetry_module
from gridtick._record._telemetry import TaskTelemetry
from gridtick._wake._congestion import WakeJournal
from gridtick.testing import VirtualTime

P = 1_000_000


def _slow_pieces(vt: VirtualTime, sched: Any, cost_ns: int) -> list[tuple[int, int, int]]:
    """Make each fold piece of ``sched`` take ``cost_ns`` of virtual time; record each one
    as ``(room at its start, ticks so far, wakes it took from the buffer)``."""
    pieces: list[tuple[int, int, int]] = []
    real = sched._background.fold_piece

    def piece() -> bool:
        room, ticks, wakes = sched._idle_ns(), sched._ticks, len(sched._wakes.late)
        done: bool = real()
        if done:
            pieces.append((room, ticks, wakes - len(sched._wakes.late)))
            vt.consume(cost_ns)
        return done

    sched._background.fold_piece = piece
    return pieces


@pytest.mark.asyncio
async def test_pieces_start_with_room_and_no_tick_waits() -> None:
    """Pieces of 200 µs beside a 1 kHz task: one per loop pass, each started with a fold
    budget of room (four after a wake), and no wake is ever late; every run is accounted."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="tick")
    pieces = _slow_pieces(vt, sched, 200_000)
    await vt.run(sched, 3_000 * P, step_ns=100 * P)
    budget = sched._background.budget_ns
    assert budget == 250_000
    assert len(pieces) > 30  # wakes, the journal's trim, the task's replay, split and series
    assert min(room for room, _, _ in pieces) >= budget
    per_tick: dict[int, int] = {}
    for _, ticks, _ in pieces:
        per_tick[ticks] = per_tick.get(ticks, 0) + 1
    assert max(per_tick.values()) == 4  # at 1 000, 800, 600 and 400 µs from the next slot
    tick = sched.stats()["tick"]
    assert (tick.cycles, tick.skipped_slots) == (3_000, 0)
    wakes = sched.wake_stats()
    assert wakes.wakes == 3_000 and wakes.lateness.max_ns == 0


@pytest.mark.asyncio
async def test_a_fold_without_room_waits_for_the_next_wake() -> None:
    """A task that leaves 150 µs of each period: the fold its full buffer asks for is held
    until the next wake has started its run, then one piece goes per wake (none ahead of
    a tick), and the account is the same as without folding."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: vt.consume(850_000), period_ns=P, name="busy")
    pieces = _slow_pieces(vt, sched, 100_000)
    await vt.run(sched, 2_000 * P, step_ns=100 * P)
    assert pieces and max(room for room, _, _ in pieces) < sched._background.budget_ns
    ticks = [t for _, t, _ in pieces]
    assert len(set(ticks)) == len(ticks)  # one piece a wake, right after its run
    assert {room for room, _, _ in pieces} == {150_000}  # each right after a run
    busy = sched.stats()["busy"]
    assert (busy.cycles, busy.skipped_slots, busy.lateness.max_ns) == (2_000, 0, 0)
    assert sched.wake_stats().lateness.max_ns == 0


@pytest.mark.asyncio
async def test_wakes_are_folded_in_pieces_of_bounded_size() -> None:
    """The wakes are folded a piece at a time (_WAKE_PIECE, three histograms each) once 256
    are buffered, not 256 at once; what is left below a piece is folded by the query."""
    vt = VirtualTime(wake_latency_ns=7_000)
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="tick")
    pieces = _slow_pieces(vt, sched, 10_000)
    await vt.run(sched, 1_000 * P, step_ns=100 * P)
    taken = [n for _, _, n in pieces if n]
    piece = _upkeep._WAKE_PIECE
    assert piece < 256 and taken == [piece] * (3 * 256 // piece)  # at 256, 512 and 768 wakes
    wakes = sched.wake_stats()
    assert wakes.wakes == 1_000 and wakes.lateness.min_ns == wakes.lateness.max_ns == 7_000


def _journaled(piece: int | None) -> tuple[TaskTelemetry, list[bool]]:
    """A task of 1 000 runs with a journal, folded at once (``None``) or in pieces."""
    journal = WakeJournal()
    t = TaskTelemetry("t", P, on_full=lambda _: None)
    t.journal = journal
    more: list[bool] = []
    for k in range(1, 1_001):
        start = k * P + 30_000 + (k * 7919) % 50_000
        if k == 1:
            t.record(start, start + 5_000, 0, start - k * P, k * P, False, False)
        else:
            t.push(start, start + 5_000 + k % 13)
        journal.add(k * P, 10_000 + k % 17, (k * 31) % 40_000)
        if piece is not None and k % 300 == 0:
            telemetry_module._PIECE = piece
            try:
                while True:
                    more.append(t.fold_piece())
                    if not more[-1]:
                        break
            finally:
                telemetry_module._PIECE = 256
    return t, more


def test_fold_pieces_give_the_account_of_one_fold() -> None:
    """Folded in pieces of 37 values (replay, split, each series in turn), the statistics,
    the lateness split, the drift blocks and the window equal those of one fold."""
    whole, _ = _journaled(None)
    pieces, more = _journaled(37)
    assert more.count(False) == 3 and more.count(True) > 3 * 5 * 7
    assert pieces.pending < 1_000  # values below a piece waited for more
    assert pieces.stats() == whole.stats()
    assert pieces.blocks.state() == whole.blocks.state()
    assert pieces.split == whole.split
    assert pieces.take_window(0, 1) == whole.take_window(0, 1)


def test_a_fold_piece_handles_at_most_a_piece() -> None:
    """Each piece replays, splits or records _PIECE values; the last one replays what is
    left, and values below a piece wait in their series for more."""
    piece = telemetry_module._PIECE
    t = TaskTelemetry("t", P, on_full=lambda _: None)
    t.record(P + 10, P + 20, 0, 10, 0, False, False)
    for k in range(2, 2 * piece + 52):
        t.push(k * P + 10, k * P + 20)
    state = lambda: (len(t._starts), t.lateness.count, t.exec_time.count, t.jitter.count)  # noqa: E731
    assert state() == (2 * piece + 50, 0, 0, 0)
    steps = []
    while t.fold_piece():
        steps.append(state())
    steps.append(state())
    assert steps == [
        (piece + 50, 0, 0, 0),
        (50, 0, 0, 0),  # the series now hold 2 * piece + 1 values (2 * piece jitters)
        (50, piece, 0, 0),
        (50, 2 * piece, 0, 0),
        (50, 2 * piece, piece, 0),
        (50, 2 * piece, 2 * piece, 0),
        (50, 2 * piece, 2 * piece, piece),
        (50, 2 * piece, 2 * piece, 2 * piece),
        (0, 2 * piece, 2 * piece, 2 * piece),  # the last: the 50 runs left, replayed
    ]
    assert t.pending == 51 and t.stats().lateness.count == 2 * piece + 51


@pytest.mark.asyncio
async def test_the_journal_and_the_wakes_stay_short_when_a_stream_folds_the_task() -> None:
    """With the task folded elsewhere every 100 ms (a worker's stats stream), only the wakes
    ask for folds: their pieces, then the journal's trim, keep both buffers short."""
    vt = VirtualTime(wake_latency_ns=7_000)
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P, name="tick")
    pieces = _slow_pieces(vt, sched, 200_000)
    longest = [0, 0]

    async def stream() -> None:
        while True:
            await vt.sleep(100 * P)
            sched._tasks.by_name["tick"].telemetry.fold()
            longest[0] = max(longest[0], len(sched._wakes.journal))

    async def watch() -> None:
        while True:
            await vt.sleep(P)
            longest[1] = max(longest[1], len(sched._wakes.late))

    loop = asyncio.get_running_loop()
    watchers = [loop.create_task(stream()), loop.create_task(watch())]
    await vt.run(sched, 6_000 * P, step_ns=100 * P)
    for watcher in watchers:
        watcher.cancel()
    assert longest[0] <= 2 * 1_024 + 100 and longest[1] <= 256
    assert min(room for room, _, _ in pieces) >= sched._background.budget_ns
    assert sched.stats()["tick"].skipped_slots == 0 and sched.wake_stats().lateness.max_ns == 7_000


runs = st.lists(
    st.tuples(
        st.integers(0, 3 * P),  # wake delay after the slot
        st.integers(0, 2 * P),  # execution time
        st.integers(0, 3),  # skipped slots reported
        st.booleans(),  # faulted
        st.integers(0, 4),  # background pieces after the run
    ),
    min_size=1,
    max_size=300,
)


@settings(max_examples=150, deadline=None)
@given(runs, st.integers(1, 40), st.integers(0, 90_000), st.integers(0, 90_000))
def test_any_pieces_give_the_account_of_immediate_records(
    sequence: list[tuple[int, int, int, bool, int]], piece: int, host: int, loop: int
) -> None:
    """Runs buffered and folded in pieces of any size, interleaved with the runs in any
    way, give the stats, lateness split, drift blocks and window of recording each at once."""
    telemetry_module._PIECE = piece
    try:
        _pieces_against_records(sequence, host, loop)
    finally:
        telemetry_module._PIECE = 256


def _pieces_against_records(
    sequence: list[tuple[int, int, int, bool, int]], host: int, loop: int
) -> None:
    journal = WakeJournal()
    immediate = TaskTelemetry("t", P)
    pieces = TaskTelemetry("t", P, on_full=lambda _: None)
    immediate.journal = pieces.journal = journal
    slot = 0
    for k, (delay, exec_ns, skipped, faulted, steps) in enumerate(sequence):
        skipped = skipped if k else 0
        for s in range(slot + 1, slot + 1 + skipped):
            journal.add(s * P, host, loop)  # the skipped slots' ticks
        slot += 1 + skipped
        start = slot * P + delay
        late_by = delay % P
        immediate.record(start, start + exec_ns, skipped, late_by, slot * P, faulted, False)
        if not skipped and not faulted and exec_ns <= P and pieces.anchored:
            pieces.push(start, start + exec_ns)
        else:
            pieces.record(start, start + exec_ns, skipped, late_by, slot * P, faulted, False)
        journal.add(slot * P, host + k % 7, loop)  # journaled after the tick's runs
        for _ in range(steps):
            pieces.fold_piece()
    assert pieces.stats() == immediate.stats()
    assert pieces.blocks.state() == immediate.blocks.state()
    assert pieces.split == immediate.split and pieces.split[0] == len(sequence)  # all split
    assert pieces.take_window(0, 1) == immediate.take_window(0, 1)
