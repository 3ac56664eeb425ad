"""The drift interval (``gridtick._record._drift``): 95 %, from a fit one stall cannot tilt."""

from __future__ import annotations

import math
import random
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridtick import DispatchMode
from gridtick._record._drift import MAX_BLOCKS, MIN_CYCLES, MedianBlocks, drift_ci
from gridtick._record._stats import LinearFit
from gridtick.testing import VirtualTime

LIMIT = 1000.0  # the audit's default --max-drift, ns/cycle
STALL = 10_000_000  # one 10 ms host stall


def noise(rng: random.Random, n: int) -> list[int]:
    """Heavy-tailed GRID lateness: log-normal around 60 µs (p99 ~ 4x the median)."""
    return [int(rng.lognormvariate(math.log(60_000), 0.6)) for _ in range(n)]


def fit(ys: list[int], x0: int = 0) -> tuple[float, float | None]:
    """``(least-squares slope, drift_ci)`` of ``ys`` at ``x = x0, x0 + 1, ...``."""
    line, blocks = LinearFit(), MedianBlocks()
    line.add_run(x0, ys)
    blocks.add_run(x0, ys)
    slope = line.slope()
    return slope, drift_ci(slope, blocks)


def drifting(ys: list[int]) -> bool:
    """The audit's rule: the whole interval beyond the limit."""
    slope, ci = fit(ys)
    assert ci is not None
    return abs(slope) - ci > LIMIT


def slipping(ys: list[int], slope: float) -> list[int]:
    return [y + round(slope * i) for i, y in enumerate(ys)]


def test_too_few_points_no_interval() -> None:
    """Below MIN_CYCLES points there is no interval (None), from MIN_CYCLES on there is."""
    rng = random.Random(1)
    ys = noise(rng, MIN_CYCLES)
    assert MIN_CYCLES == 20
    assert fit(ys[:-1])[1] is None
    assert fit(ys)[1] is not None
    assert drift_ci(0.0, None) is None
    blocks = MedianBlocks()
    assert blocks.robust() is None and blocks.count == 0 and blocks.last is None


@pytest.mark.parametrize("n", [20, 47, 48, 49, 145, 1_000, 10_000])
@pytest.mark.parametrize("x0", [0, 5, 12_345])
def test_straight_line_has_zero_width(n: int, x0: int) -> None:
    """An exact slip, whatever its length and start, has its slope and a zero-width interval."""
    slope, ci = fit([40_000 + 7_000 * i for i in range(n)], x0)
    assert slope == pytest.approx(7_000.0, rel=1e-12)
    assert ci == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("n", [20, 50, 100, 1_000, 20_000])
@pytest.mark.parametrize("true_slope", [0.0, 300.0, 3_000.0])
def test_known_slope_within_interval(n: int, true_slope: float) -> None:
    """Slip plus heavy-tailed noise: the interval holds the true slope, for every seed."""
    for seed in range(10):
        rng = random.Random(seed * 1_000 + n)
        slope, ci = fit(slipping(noise(rng, n), true_slope), rng.randrange(10**6))
        assert ci is not None
        assert abs(slope - true_slope) <= ci, (seed, slope, ci)


@pytest.mark.parametrize("n", [30, 50, 200, 2_000])
def test_one_stall_never_raises_a_false_alarm(n: int) -> None:
    """One 10 ms stall, anywhere: least squares tilts past the limit, the verdict never."""
    quiet = noise(random.Random(n), n)
    assert not drifting(quiet)
    tilted = 0
    for at in range(0, n, max(1, n // 25)):
        stalled = list(quiet)
        stalled[at] += STALL
        slope, _ = fit(stalled)
        tilted += abs(slope) > LIMIT  # what a bare least-squares verdict would call drifting
        assert not drifting(stalled), at
    assert (tilted > 0) == (n <= 200)  # over 2 000 cycles a stall no longer tilts it


@pytest.mark.parametrize(("n", "slip"), [(50, 60_000.0), (200, 5_000.0), (2_000, 2_000.0)])
def test_one_stall_keeps_a_drift_drifting(n: int, slip: float) -> None:
    """A drift beyond the limit stays drifting with one 10 ms stall anywhere in it."""
    drifts = slipping(noise(random.Random(n), n), slip)
    for at in range(0, n, max(1, n // 25)):
        stalled = list(drifts)
        stalled[at] += STALL
        assert drifting(stalled), at


def test_a_stall_widens_a_short_segments_interval() -> None:
    """The stated limit: a stall tilting least squares against a short drift widens the
    interval (it holds the robust one) until it reaches 0; bounded, never falsely drifting."""
    drifts = slipping(noise(random.Random(50), 50), 20_000.0)
    assert drifting(drifts)
    drifts[0] += STALL
    slope, ci = fit(drifts)
    blocks = MedianBlocks()
    blocks.add_run(0, drifts)
    robust = blocks.robust()
    assert robust is not None and robust[0] - robust[1] > LIMIT  # the robust line still sees it
    assert ci is not None and slope < 0 < slope + ci and not drifting(drifts)


def _regimes(rng: random.Random, n: int) -> list[int]:
    """Load regimes: the median lateness jumps between 50 and 300 µs every ~10-100 runs."""
    ys: list[int] = []
    while len(ys) < n:
        level = rng.uniform(50_000, 300_000)
        run = max(1, int(rng.expovariate(1 / rng.choice([10, 30, 100]))))
        ys += [int(level + rng.gauss(0, 20_000)) for _ in range(run)]
    return ys[:n]


def _ar1(rng: random.Random, n: int) -> list[int]:
    """Autocorrelated lateness: AR(1) with rho 0.8 around 150 µs, 50 µs spread."""
    e, ys = 0.0, []
    for _ in range(n):
        e = 0.8 * e + rng.gauss(0, 30_000)
        ys.append(int(150_000 + e))
    return ys


def _burst(rng: random.Random, n: int) -> list[int]:
    """A stall of ten runs healing linearly from 900 µs, in log-normal noise."""
    ys = noise(rng, n)
    at = rng.randrange(n)
    for i in range(at, min(n, at + 10)):
        ys[i] = 900_000 - (i - at) * 90_000
    return ys


@pytest.mark.parametrize("family", [noise, _ar1, _burst, _regimes])
@pytest.mark.parametrize("n", [30, 50, 100, 1_000])
def test_grid_noise_is_never_drifting(
    family: Callable[[random.Random, int], list[int]], n: int
) -> None:
    """Lateness that wanders but does not drift (tails, bursts, AR(1), regimes) never drifts."""
    for seed in range(40):
        assert not drifting(family(random.Random(seed), n)), seed


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.integers(-(10**9), 10**9), min_size=1, max_size=600),
    st.integers(0, 10**6),
    st.lists(st.integers(1, 200), max_size=20),
    st.data(),
)
def test_batching_and_merging_do_not_matter(
    ys: list[int], x0: int, batches: list[int], data: st.DataObject
) -> None:
    """Any batching, or two halves merged, gives exactly the one-pass blocks and interval."""
    one = MedianBlocks()
    one.add_run(x0, ys)
    many = MedianBlocks()
    i = 0
    for size in [*batches, len(ys)]:
        many.add_run(x0 + i, ys[i : i + size])
        i = min(len(ys), i + size)
    assert many.state() == one.state()
    cut = data.draw(st.integers(0, len(ys)))
    left, right = MedianBlocks(), MedianBlocks()
    left.add_run(x0, ys[:cut])
    right.add_run(x0 + cut, ys[cut:])
    left.extend(right)
    assert left.state() == one.state()
    assert left.robust() == one.robust()


def test_block_medians_are_medians_of_three() -> None:
    """Up to MAX_BLOCKS points are the points; then each block is the median of its three."""
    ys = [0, 100, 1_000, 5, 5, 5, 9, 1, 3] * 6  # 54 points: level 1, 18 blocks of 3
    blocks = MedianBlocks()
    blocks.add_run(0, ys[:MAX_BLOCKS])
    assert blocks.points() == ([2 * x for x in range(MAX_BLOCKS)], ys[:MAX_BLOCKS])
    blocks.add_run(MAX_BLOCKS, ys[MAX_BLOCKS:])
    xs2, medians = blocks.points()
    assert xs2 == [2 * (3 * j + 1) for j in range(18)]  # each block's centre, doubled
    assert medians == [100, 5, 3] * 6


def test_memory_is_bounded() -> None:
    """A million runs are summarized by at most MAX_BLOCKS blocks plus two per level per end."""
    blocks = MedianBlocks()
    ys = noise(random.Random(3), 1_000_000)
    for i in range(0, len(ys), 1024):
        blocks.add_run(777 + i, ys[i : i + 1024])
    first, last, level, entries = blocks.state()
    assert (first, last, blocks.count) == (777, 777 + 999_999, 1_000_000)
    assert len(entries) <= MAX_BLOCKS + 4 * level
    assert MAX_BLOCKS // 3 <= len(blocks.points()[0]) <= MAX_BLOCKS


def test_points_must_follow_on() -> None:
    """A run that does not start after the last point is refused, and changes nothing."""
    blocks = MedianBlocks()
    blocks.add_run(10, [1, 2, 3])
    before = blocks.state()
    with pytest.raises(ValueError, match=r"^`x0` must be 13, after the last point \(got 15\)$"):
        blocks.add_run(15, [4])
    other = MedianBlocks()
    other.add_run(20, [4])
    with pytest.raises(ValueError, match=r"^`later` must start at x 13, after our last point"):
        blocks.extend(other)
    assert blocks.state() == before


# --- the scheduler's own figures, on virtual time ------------------------------------------------

P100 = 100_000_000  # 100 ms: a 20 ms slip over 20 000 cycles stays inside the period


def _latency(slip_ns: int, start_ns: int) -> Callable[[int], int]:
    """Wake latency: ``slip_ns`` more per period, log-normal noise, a 10 ms stall in 1 000."""

    def latency(expiry: int) -> int:
        k = (expiry - start_ns) // P100
        rng = random.Random(expiry)
        stall = STALL if k % 1000 == 999 else 0
        return slip_ns * k + int(rng.lognormvariate(math.log(60_000), 0.6)) + stall

    return latency


@pytest.mark.asyncio
@pytest.mark.parametrize("slip_ns", [0, 1_000])
async def test_virtual_slip_is_caught_and_noise_is_not(slip_ns: int) -> None:
    """20 000 cycles: a 1 µs/cycle slip lies inside a tight interval; noise alone holds 0."""
    vt = VirtualTime()
    vt.wake_latency_ns = _latency(slip_ns, vt.now_ns())
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=P100, name="t")
    await vt.run(sched, 20_000 * P100)
    s = sched.stats()["t"]
    assert s.cycles >= 19_990 and s.drift_ci_ns_per_cycle is not None
    assert abs(s.drift_ns_per_cycle - slip_ns) <= s.drift_ci_ns_per_cycle < 100
    assert s.to_dict()["drift_ci_ns_per_cycle"] == s.drift_ci_ns_per_cycle


@pytest.mark.asyncio
async def test_stats_interval_per_segment() -> None:
    """The interval appears at the MIN_CYCLES-th run and restarts with a reschedule's segment."""
    vt = VirtualTime(wake_latency_ns=lambda e: 100_000 + e % 7 * 1_000)
    sched = vt.scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=1_000_000, name="t")
    await sched.__aenter__()
    await vt.settle()
    seen: list[tuple[int, float | None]] = []
    for _ in range(25):
        await vt.advance(1_000_000)
        s = sched.stats()["t"]
        seen.append((s.cycles, s.drift_ci_ns_per_cycle))
    sched.reschedule("t", period_ns=2_000_000)
    await vt.advance(5_000_000)
    after = sched.stats()["t"]
    await sched.__aexit__(None, None, None)
    assert next(n for n, ci in seen if ci is not None) == MIN_CYCLES
    assert all((ci is None) == (n < MIN_CYCLES) for n, ci in seen)
    assert after.segment == 1 and after.drift_ci_ns_per_cycle is None  # a few runs in it


@pytest.mark.asyncio
async def test_legacy_drift_interval_is_tight() -> None:
    """LEGACY's exact 100 µs/cycle slip on virtual time: the slope, and a zero-width interval."""
    vt = VirtualTime(wake_latency_ns=100_000)
    sched = vt.scheduler(mode=DispatchMode.LEGACY, log_window=None)
    sched.add_cyclic(lambda: None, period_ns=1_000_000, name="t")
    await vt.run(sched, 40_000_000)
    s = sched.stats()["t"]
    assert s.drift_ns_per_cycle == pytest.approx(100_000)
    assert s.drift_ci_ns_per_cycle == pytest.approx(0.0, abs=1e-6)


def test_kept_pair_slopes_give_the_fit_of_all_pairs() -> None:
    """The fit that reuses the last fit's pairwise slopes equals the fit of every pair afresh,
    as the segment grows block by block and across level changes."""
    from gridtick._record._drift import _theil_sen

    rng = random.Random(7)
    blocks = MedianBlocks()
    x = 0
    for _ in range(400):
        ys = [
            rng.randint(-50_000, 300_000) + (10**7 if rng.random() < 0.01 else 0)
            for _ in range(rng.randint(1, 150))
        ]
        blocks.add_run(x, ys)
        x += len(ys)
        if blocks.count >= MIN_CYCLES:
            assert blocks.robust() == _theil_sen(*blocks.points(), blocks.count)


def test_rank_in_two_sorted_lists() -> None:
    """Every rank of the union of two sorted lists, ties and empty sides included."""
    from gridtick._record._drift import _kth

    rng = random.Random(3)
    for _ in range(300):
        a = sorted(
            rng.choice([0.5, 1.0, 2.0, 3.5]) * rng.randint(-3, 3)
            for _ in range(rng.randint(0, 12))
        )
        b = sorted(
            rng.choice([0.5, 1.0, 2.0]) * rng.randint(-3, 3) for _ in range(rng.randint(0, 6))
        )
        union = sorted(a + b)
        assert [_kth(a, b, k) for k in range(len(union))] == union
