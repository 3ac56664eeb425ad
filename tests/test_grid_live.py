"""The grid's changes while running: exact vectors and properties against a per-task model."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridtick import ConfigurationError, Due, GridTimer
from gridtick._due._gcdset import GcdSet

P = 1000


def test_added_task_starts_strictly_after_now_on_the_epoch() -> None:
    """A task added at 5300 with period 2000 runs at 6000, 8000, ... (the epoch kept)."""
    grid = GridTimer(0, [1000])
    grid.take_due(5000)
    task = grid.add(2000, after_ns=5300)
    assert task == 1
    assert grid.next_of(task) == 6000
    assert grid.take_due(6000) == [Due(0, 0, 0, 6000), Due(1, 0, 0, 6000)]
    assert grid.take_due(7000) == [Due(0, 0, 0, 7000)]
    assert grid.take_due(8000) == [Due(0, 0, 0, 8000), Due(1, 0, 0, 8000)]


def test_added_on_a_slot_starts_at_the_next_one() -> None:
    """Strictly after: a task added exactly on one of its slots starts one period later."""
    grid = GridTimer(0, [])
    task = grid.add(1000, 300, after_ns=4300)
    assert grid.next_of(task) == 5300


def test_pause_and_resume_count_paused_slots_in_closed_form() -> None:
    """Paused at 12500, resumed at 16500: 14000 and 16000 are paused, 18000 runs."""
    grid = GridTimer(0, [2000])
    assert grid.take_due(12_000) == [Due(0, 0, 0, 12_000)]
    assert grid.pause(0, 12_500) == 0
    assert grid.is_paused(0)
    assert grid.next_deadline_ns() is None  # nothing to wake for
    assert grid.take_due(16_000) == []
    assert grid.resume(0, 16_500) == 2
    assert grid.take_due(18_000) == [Due(0, 0, 0, 18_000)]


def test_pause_and_resume_are_idempotent() -> None:
    """A second pause or a resume of a running task changes nothing."""
    grid = GridTimer(0, [1000])
    assert grid.resume(0, 100) == 0
    assert grid.pause(0, 100) == 0
    assert grid.pause(0, 2000) == 0  # still paused from 100 on
    assert grid.resume(0, 3500) == 3  # 1000, 2000 and 3000
    assert grid.next_of(0) == 4000


def test_retime_takes_effect_after_now_and_keeps_the_epoch() -> None:
    """Re-timed from 1 ms to 3 ms at 20500: runs at 21000, 24000, 27000."""
    grid = GridTimer(0, [1000])
    grid.take_due(20_000)
    assert grid.retime(0, 3000, after_ns=20_500) == (0, 0)
    assert [grid.take_due(t) for t in (21_000, 22_000, 24_000, 27_000)] == [
        [Due(0, 0, 0, 21_000)],
        [],
        [Due(0, 0, 0, 24_000)],
        [Due(0, 0, 0, 27_000)],
    ]


def test_leaving_reports_unreported_skips() -> None:
    """Removal hands back the carry and any unserved slot at or before now."""
    grid = GridTimer(0, [1000])
    grid.take_due(1000)
    grid.take_due(4100)  # 2000, 3000 abandoned, reported on the next dispatch
    assert grid.remove(0, 5500) == (2 + 1, 0)  # ... and 5000 was due, never served
    assert len(grid) == 0
    assert grid.next_deadline_ns() is None


def test_removed_task_is_never_due_again_and_its_lattice_mates_go_on() -> None:
    """Removing one of two tasks of a lattice leaves the other on its slots."""
    grid = GridTimer(0, [1000, 1000])
    grid.remove(0, 500)
    assert grid.take_due(1000) == [Due(1, 0, 0, 1000)]
    with pytest.raises(ConfigurationError, match=r"^`task` must be a task of this grid"):
        grid.remove(0, 1500)


def test_same_period_tasks_merge_into_one_lattice() -> None:
    """Tasks of one period added at different times share one heap entry once in step."""
    grid = GridTimer(0, [1000])
    grid.take_due(1000)
    added = grid.add(1000, after_ns=1500)
    grid.take_due(2000)  # both due: merged
    assert grid.upcoming is not None
    assert list(grid.upcoming[2]) == [0, added]
    assert "lattices=1" in repr(grid)


def test_churn_frees_lattices() -> None:
    """Adding and removing many tasks leaves no lattice or heap entry behind."""
    grid = GridTimer(0, [1000])
    now = 0
    for k in range(1, 2001):
        task = grid.add(1000 + k, after_ns=now)
        now += 10
        grid.remove(task, now)
        if k % 100 == 0:
            now += 5000
            grid.take_due(now)
    grid.take_due(now + 10_000)
    assert len(grid) == 1
    assert "lattices=1" in repr(grid)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda g: g.add(0, after_ns=0), r"^`period_ns` must be a positive int \(got 0\)$"),
        (lambda g: g.add(10, 10, after_ns=0), r"^`offset_ns` must be an int in \[0, 10\)"),
        (lambda g: g.add(10, after_ns=1.5), r"^an instant must be an int of ns"),
        (lambda g: g.retime(0, -1, after_ns=0), r"^`period_ns` must be a positive int"),
        (lambda g: g.pause(7, 0), r"^`task` must be a task of this grid \(got 7\)$"),
        (lambda g: g.resume(7, 0), r"^`task` must be a task of this grid \(got 7\)$"),
    ],
)
def test_rejected_changes_leave_the_grid_as_it_was(call: object, message: str) -> None:
    """Bad changes raise a clear error and change nothing."""
    grid = GridTimer(0, [1000])
    before = (len(grid), grid.next_deadline_ns(), grid.upcoming)
    with pytest.raises(ConfigurationError, match=message):
        call(grid)  # type: ignore[operator]
    assert (len(grid), grid.next_deadline_ns(), grid.upcoming) == before


# -- a per-task model: no lattices, no heap, the rules written out once per task


@dataclass
class ModelTask:
    period: int
    offset: int
    next: int
    served: bool = False
    carry: int = 0
    paused_first: int | None = None  # first paused slot while paused
    # accounting of the current segment (from its first dispatch)
    seg_start: int | None = None
    seg_count: int = 0  # served + skipped + paused slots of the segment, as reported
    segments: list[tuple[int, int, int, int]] = field(default_factory=list)  # start, end, count, P


class Model:
    def __init__(self, epoch: int, periods: list[int], offsets: list[int]) -> None:
        self.epoch = epoch
        self.tasks: dict[int, ModelTask] = {}
        self.done: list[ModelTask] = []
        self.count = 0
        for p, o in zip(periods, offsets, strict=True):
            self.tasks[self.count] = ModelTask(p, o, epoch + o + p)
            self.count += 1

    def first(self, p: int, o: int, after: int) -> int:
        base = self.epoch + o
        return base + (max(after - base, 0) // p + 1) * p

    def last_at(self, t: ModelTask, instant: int) -> int:
        """The last slot of t's lattice at or before instant."""
        return self.first(t.period, t.offset, instant) - t.period

    def take_due(self, now: int) -> list[Due]:
        due = []
        for i, t in sorted(self.tasks.items()):
            if t.paused_first is not None or t.next > now:
                continue
            skipped, t.carry = t.carry, 0
            stepped = t.next + t.period
            if stepped > now:
                t.next = stepped
            else:
                snapped = self.first(t.period, t.offset, now)
                if t.served:
                    t.carry = (snapped - stepped) // t.period
                t.next = snapped
            nominal = t.next - t.period
            if t.seg_start is None:
                t.seg_start = nominal
            else:
                t.seg_count += skipped
            t.seg_count += 1
            t.served = True
            due.append(Due(i, skipped, now - nominal, nominal))
        return due

    def _leave(self, t: ModelTask, now: int) -> int:
        skipped = 0
        if t.served:
            skipped = t.carry + (max(now - t.next, -1) // t.period + 1 if t.next <= now else 0)
        t.carry = 0
        return skipped

    def _end_segment(self, t: ModelTask, instant: int, extra: int) -> None:
        if t.seg_start is not None:
            t.seg_count += extra
            t.segments.append((t.seg_start, self.last_at(t, instant), t.seg_count, t.period))
        t.seg_start, t.seg_count = None, 0

    def add(self, p: int, o: int, after: int) -> int:
        self.tasks[self.count] = ModelTask(p, o, self.first(p, o, after))
        self.count += 1
        return self.count - 1

    def pause(self, i: int, now: int) -> int:
        t = self.tasks[i]
        if t.paused_first is not None:
            return 0
        skipped = self._leave(t, now)
        if t.seg_start is not None:
            t.seg_count += skipped
        t.paused_first = self.first(t.period, t.offset, now)
        return skipped

    def resume(self, i: int, now: int) -> int:
        t = self.tasks[i]
        if t.paused_first is None:
            return 0
        first = self.first(t.period, t.offset, now)
        paused = (first - t.paused_first) // t.period
        if t.seg_start is not None:
            t.seg_count += paused
        t.paused_first, t.next, t.carry = None, first, 0
        return paused

    def retime(self, i: int, p: int, o: int, now: int) -> tuple[int, int]:
        t = self.tasks[i]
        if t.paused_first is not None:
            paused = (self.first(t.period, t.offset, now) - t.paused_first) // t.period
            self._end_segment(t, now, paused)
            t.period, t.offset = p, o
            t.paused_first, t.served = self.first(p, o, now), False
            return 0, paused
        skipped = self._leave(t, now)
        self._end_segment(t, now, skipped)
        t.period, t.offset, t.next, t.served = p, o, self.first(p, o, now), False
        return skipped, 0

    def remove(self, i: int, now: int) -> tuple[int, int]:
        t = self.tasks.pop(i)
        if t.paused_first is not None:
            paused = (self.first(t.period, t.offset, now) - t.paused_first) // t.period
            self._end_segment(t, now, paused)
            self.done.append(t)
            return 0, paused
        skipped = self._leave(t, now)
        self._end_segment(t, now, skipped)
        self.done.append(t)
        return skipped, 0


PERIODS = st.sampled_from([1000, 2000, 3000, 5000])


@st.composite
def live_scenarios(draw: st.DrawFn) -> tuple[list[int], list[int], list[tuple[object, ...]]]:
    n = draw(st.integers(0, 3))
    periods = [draw(PERIODS) for _ in range(n)]
    offsets = [draw(st.sampled_from([0, 500])) % p for p in periods]
    steps: list[tuple[object, ...]] = []
    for _ in range(draw(st.integers(1, 40))):
        kind = draw(
            st.sampled_from(["tick", "tick", "tick", "add", "remove", "pause", "resume", "retime"])
        )
        gap = draw(st.integers(0, 7000))
        if kind in ("add", "retime"):
            p = draw(PERIODS)
            steps.append(
                (kind, gap, draw(st.integers(0, 50)), p, draw(st.sampled_from([0, 500])) % p)
            )
        else:
            steps.append((kind, gap, draw(st.integers(0, 50))))
    return periods, offsets, steps


@settings(max_examples=400, deadline=None)
@given(live_scenarios())
def test_changes_match_the_per_task_model(
    scenario: tuple[list[int], list[int], list[tuple[object, ...]]],
) -> None:
    """Every call of a random sequence of ticks and changes returns what the model does.

    And, at the end: every task is due at most once per call, targets lie on the
    lattice, and served + skipped + paused slots account for every slot of
    every segment (from its first dispatch to its end).
    """
    periods, offsets, steps = scenario
    epoch = 10_000
    grid = GridTimer(epoch, periods, offsets)
    model = Model(epoch, periods, offsets)
    now = epoch
    for step in steps:
        kind, gap, pick = step[0], int(step[1]), int(step[2])  # type: ignore[call-overload]
        now += gap
        live = sorted(model.tasks)
        target = live[pick % len(live)] if live else None
        if kind == "tick":
            due = grid.take_due(now)
            assert due == model.take_due(now)
            assert len({d.task for d in due}) == len(due)
            for d in due:
                t = model.tasks[d.task]
                assert (d.nominal_ns - epoch - t.offset) % t.period == 0
                assert 0 <= d.late_by_ns < t.period
        elif kind == "add":
            assert grid.add(int(step[3]), int(step[4]), after_ns=now) == model.add(  # type: ignore[call-overload]
                int(step[3]),
                int(step[4]),
                now,  # type: ignore[call-overload]
            )
        elif target is None:
            continue
        elif kind == "remove":
            assert grid.remove(target, now) == model.remove(target, now)
        elif kind == "pause":
            assert grid.pause(target, now) == model.pause(target, now)
        elif kind == "resume":
            assert grid.resume(target, now) == model.resume(target, now)
        else:
            p, o = int(step[3]), int(step[4])  # type: ignore[call-overload]
            assert grid.retime(target, p, o, after_ns=now) == model.retime(target, p, o, now)
        assert len(grid) == len(model.tasks)
        nexts = [t.next for t in model.tasks.values() if t.paused_first is None]
        assert grid.next_deadline_ns() == (min(nexts) if nexts else None)
    now += 7000
    assert grid.take_due(now) == model.take_due(now)
    for i in sorted(model.tasks):
        assert grid.remove(i, now) == model.remove(i, now)
    for t in model.done:
        for start, end, count, period in t.segments:
            assert count == (end - start) // period + 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.sampled_from([6, 10, 15, 35, 100, 1000, 7]))))
def test_gcd_set_matches_the_gcd_of_what_is_in_it(changes: list[tuple[bool, int]]) -> None:
    """Adds and removes in any order: the kept gcd is always the gcd of the multiset."""
    import math

    gcds = GcdSet()
    held: list[int] = []
    for add, value in changes:
        if add or value not in held:
            gcds.add(value)
            held.append(value)
        else:
            gcds.remove(value)
            held.remove(value)
        assert gcds.gcd == math.gcd(*held)
        assert len(gcds) == len(held)


@settings(max_examples=200, deadline=None)
@given(live_scenarios())
def test_stale_heap_entries_are_counted_exactly(
    scenario: tuple[list[int], list[int], list[tuple[object, ...]]],
) -> None:
    """After any sequence of changes the grid knows how many heap entries are stale."""
    periods, offsets, steps = scenario
    grid = GridTimer(0, periods, offsets)
    now = 0
    for step in steps:
        now += int(step[1])  # type: ignore[call-overload]
        live = sorted(i for i in range(grid._next_task) if i in grid)
        target = live[int(step[2]) % len(live)] if live else None  # type: ignore[call-overload]
        if step[0] == "tick":
            grid.take_due(now)
        elif step[0] == "add":
            grid.add(int(step[3]), int(step[4]), after_ns=now)  # type: ignore[call-overload]
        elif target is not None and step[0] == "remove":
            grid.remove(target, now)
        elif target is not None and step[0] == "pause":
            grid.pause(target, now)
        elif target is not None and step[0] == "resume":
            grid.resume(target, now)
        elif target is not None:
            grid.retime(target, int(step[3]), int(step[4]), after_ns=now)  # type: ignore[call-overload]
        # every live lattice has one entry; the others are stale (a freed lattice reused at
        # once can have a twin entry that looks live until the first of them is served)
        assert grid._stale == len(grid._heap) - (len(grid._alive) - len(grid._free))
