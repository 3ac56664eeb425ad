"""The pure grid: exact vectors of SPEC §2 and properties against a brute-force model."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridtick import ConfigurationError, Due, GridTimer, base_period_ns


def test_spec_example() -> None:
    """The worked example of SPEC §2, step by step."""
    grid = GridTimer(0, [1000])
    assert grid.take_due(1002) == [Due(0, 0, 2, 1000)]
    assert grid.next_of(0) == 2000
    assert grid.take_due(3500) == [Due(0, 0, 500, 3000)]
    assert grid.next_of(0) == 4000
    assert grid.take_due(4000) == [Due(0, 1, 0, 4000)]
    assert grid.next_of(0) == 5000


def test_first_slot_is_one_period_after_epoch() -> None:
    """Nothing is due at the epoch itself; the first slot is epoch + O + P."""
    grid = GridTimer(10_000, [1000, 1000], [0, 300])
    assert grid.take_due(10_000) == []
    assert grid.next_deadline_ns() == 11_000
    assert grid.take_due(11_000) == [Due(0, 0, 0, 11_000)]
    assert grid.take_due(11_299) == []
    assert grid.take_due(11_300) == [Due(1, 0, 0, 11_300)]


def test_not_due_before_next() -> None:
    """A call before the next slot returns nothing and changes nothing."""
    grid = GridTimer(0, [1000])
    assert grid.take_due(999) == []
    assert grid.next_of(0) == 1000
    assert grid.next_timeout_ns(999) == 1


def test_late_first_dispatch_does_not_count_skips() -> None:
    """Slots before a task's first dispatch are not reported as skipped."""
    grid = GridTimer(0, [1000])
    assert grid.take_due(5300) == [Due(0, 0, 300, 5000)]
    assert grid.take_due(6000) == [Due(0, 0, 0, 6000)]


def test_skip_reported_once_on_next_dispatch() -> None:
    """Abandoned slots are reported on the following dispatch, exactly once."""
    grid = GridTimer(0, [1000])
    grid.take_due(1000)
    assert grid.take_due(4100) == [Due(0, 0, 100, 4000)]  # slots 2000, 3000 abandoned
    assert grid.take_due(5000) == [Due(0, 2, 0, 5000)]
    assert grid.take_due(6000) == [Due(0, 0, 0, 6000)]


def test_harmonic_periods_due_together_in_registration_order() -> None:
    """Tasks due in one call come back together, ordered by registration."""
    grid = GridTimer(0, [3000, 1000, 2000])
    assert [d.task for d in grid.take_due(1000)] == [1]
    assert [d.task for d in grid.take_due(2000)] == [1, 2]
    assert [d.task for d in grid.take_due(3000)] == [0, 1]
    assert [d.task for d in grid.take_due(6000)] == [0, 1, 2]


def test_coprime_periods() -> None:
    """Periods 2 and 3 on a base of 1: due exactly on their own multiples."""
    assert base_period_ns([2000, 3000]) == 1000
    grid = GridTimer(0, [2000, 3000])
    seen = {t: [d.task for d in grid.take_due(t)] for t in range(1000, 7000, 1000)}
    assert seen == {1000: [], 2000: [0], 3000: [1], 4000: [0], 5000: [], 6000: [0, 1]}


def test_base_period() -> None:
    """gcd of periods and non-zero offsets; 0 when empty."""
    assert base_period_ns([]) == 0
    assert base_period_ns([1_000_000]) == 1_000_000
    assert base_period_ns([4_000_000, 6_000_000]) == 2_000_000
    assert base_period_ns([4_000_000, 0, 500_000]) == 500_000


def test_empty_grid() -> None:
    """An empty grid has no deadline and never has anything due."""
    grid = GridTimer(0, [])
    assert grid.next_deadline_ns() is None
    assert grid.next_timeout_ns(123) is None
    assert grid.take_due(10**12) == []


@pytest.mark.parametrize(
    ("periods", "offsets", "message"),
    [
        ([0], None, r"^`periods_ns\[0\]` must be a positive int \(got 0\)$"),
        ([1000, -5], None, r"^`periods_ns\[1\]` must be a positive int \(got -5\)$"),
        ([1.5], None, r"^`periods_ns\[0\]` must be a positive int \(got 1\.5\)$"),
        ([1000], [1000], r"^`offsets_ns\[0\]` must be an int in \[0, 1000\) \(got 1000\)$"),
        ([1000], [-1], r"^`offsets_ns\[0\]` must be an int in \[0, 1000\) \(got -1\)$"),
        ([1000], [0, 0], r"^`offsets_ns` must have one entry per period"),
    ],
)
def test_rejects_bad_input(periods: list[int], offsets: list[int] | None, message: str) -> None:
    """Bad periods and offsets raise ConfigurationError naming the argument."""
    with pytest.raises(ConfigurationError, match=message):
        GridTimer(0, periods, offsets)


class BruteForce:
    """Reference model: walks every grid point of every task one by one."""

    def __init__(self, epoch: int, periods: list[int], offsets: list[int]) -> None:
        self.epoch, self.periods, self.offsets = epoch, periods, offsets
        self.next = [epoch + o + p for p, o in zip(periods, offsets, strict=True)]
        self.pending = [0] * len(periods)
        self.served_slots = [0] * len(periods)
        self.reported_skips = [0] * len(periods)
        self.first_slot: list[int | None] = [None] * len(periods)
        self.last_slot = [0] * len(periods)

    def take_due(self, now: int) -> list[Due]:
        out = []
        for i, period in enumerate(self.periods):
            if self.next[i] > now:
                continue
            served = self.next[i]
            while served + period <= now:  # walk, one grid point at a time
                served += period
            abandoned = (served - self.next[i]) // period
            skipped, self.pending[i] = self.pending[i], 0
            if self.first_slot[i] is None:
                self.first_slot[i] = served
            else:
                self.pending[i] = abandoned
            self.reported_skips[i] += skipped
            self.served_slots[i] += 1
            self.last_slot[i] = served
            self.next[i] = served + period
            out.append(Due(i, skipped, now - served, served))
        return out


@st.composite
def scenarios(draw: st.DrawFn) -> tuple[int, list[int], list[int], list[int]]:
    base = draw(st.sampled_from([1, 7, 1000]))
    periods = draw(st.lists(st.integers(1, 12).map(lambda k: k * base), min_size=1, max_size=6))
    offsets = [draw(st.integers(0, p - 1)) for p in periods]
    epoch = draw(st.integers(0, 10**6))
    steps = draw(st.lists(st.integers(0, 40 * base), min_size=1, max_size=60))
    nows, now = [], epoch
    for step in steps:
        now += step
        nows.append(now)
    return epoch, periods, offsets, nows


@settings(max_examples=300, deadline=None)
@given(scenarios())
def test_matches_brute_force(scenario: tuple[int, list[int], list[int], list[int]]) -> None:
    """take_due equals a point-by-point simulation of every grid, call after call."""
    epoch, periods, offsets, nows = scenario
    grid = GridTimer(epoch, periods, offsets)
    model = BruteForce(epoch, periods, offsets)
    for now in nows:
        got = grid.take_due(now)
        assert got == model.take_due(now)
        tasks = [d.task for d in got]
        assert tasks == sorted(set(tasks))  # each at most once, registration order
        for d in got:
            period, offset = periods[d.task], offsets[d.task]
            assert 0 <= d.late_by_ns < period
            nxt = grid.next_of(d.task)
            assert nxt > now
            assert (nxt - epoch - offset) % period == 0
        deadline = grid.next_deadline_ns()
        assert deadline == min(grid.next_of(i) for i in range(len(periods)))


@settings(max_examples=200, deadline=None)
@given(scenarios())
def test_every_slot_accounted(scenario: tuple[int, list[int], list[int], list[int]]) -> None:
    """From the first dispatch on, served + skipped (reported or pending) covers every slot."""
    epoch, periods, offsets, nows = scenario
    grid = GridTimer(epoch, periods, offsets)
    served = [0] * len(periods)
    skipped = [0] * len(periods)
    first: list[int | None] = [None] * len(periods)
    last = [0] * len(periods)
    for now in nows:
        for d in grid.take_due(now):
            served[d.task] += 1
            skipped[d.task] += d.skipped
            if first[d.task] is None:
                first[d.task] = d.nominal_ns
            last[d.task] = d.nominal_ns
    # flush pending carries: one more call far beyond every next slot
    far = max(grid.next_of(i) for i in range(len(periods)))
    for d in grid.take_due(far + max(periods)):
        skipped[d.task] += d.skipped
    for i, period in enumerate(periods):
        start = first[i]
        if start is None:
            continue
        assert served[i] + skipped[i] == (last[i] - start) // period + 1


@settings(max_examples=300, deadline=None)
@given(scenarios())
def test_upcoming_phase_is_what_take_due_would_do(
    scenario: tuple[int, list[int], list[int], list[int]],
) -> None:
    """Inside the upcoming window take_due_lattices returns exactly the announced phase,
    and take_upcoming leaves the grid as that call does; outside it, the phase differs."""
    epoch, periods, offsets, nows = scenario
    general = GridTimer(epoch, periods, offsets)
    planned = GridTimer(epoch, periods, offsets)
    for now in nows:
        upcoming = planned.upcoming
        assert upcoming is not None and upcoming == general.upcoming
        start, limit, members, skipped = upcoming
        assert start == general.next_deadline_ns() and start <= limit
        due = general.take_due_lattices(now)
        if start <= now < limit:
            assert due == [(members, skipped, now - start, start)]
            planned.take_upcoming(now)
        else:
            assert due != [(members, skipped, now - start, start)]
            assert planned.take_due_lattices(now) == due
        assert [planned.next_of(i) for i in range(len(periods))] == [
            general.next_of(i) for i in range(len(periods))
        ]
    assert planned.take_pending_skips() == general.take_pending_skips()


def test_many_idle_tasks_only_due_returned() -> None:
    """With 10 000 tasks and one due, only that task comes back, tick after tick."""
    periods = [1000] + [10**9] * 9_999
    grid = GridTimer(0, periods)
    assert [d.task for d in grid.take_due(1000)] == [0]
    assert [d.task for d in grid.take_due(2000)] == [0]
    assert len(grid) == 10_000
