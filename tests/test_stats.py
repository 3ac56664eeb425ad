"""Tests of the pure statistics core (no clock, no event loop)."""

from __future__ import annotations

import dataclasses
import json
import math
import random
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gridtick._record._histogram import Histogram, Summary
from gridtick._record._stats import LinearFit, TaskStats

# -- helpers ------------------------------------------------------------------


def nearest_rank(values: list[int], q_thousandths: int) -> int:
    """Exact reference: nearest-rank percentile of ``values`` at ``q_thousandths / 1000`` %."""
    ordered = sorted(values)
    rank = max(1, -(-q_thousandths * len(ordered) // 100_000))
    return ordered[rank - 1]


def filled(values: list[int]) -> Histogram:
    """A histogram with ``values`` recorded in order."""
    h = Histogram()
    for v in values:
        h.record(v)
    return h


def within_bound(got: int, exact: int) -> bool:
    """``got`` is within the documented 1/128 relative error of ``exact``."""
    return 128 * abs(got - exact) <= abs(exact)


signed_ns = st.one_of(
    st.integers(-300, 300),
    st.integers(-(10**12), 10**12),
    st.sampled_from([0, 1, -1, 127, 128, -128, 255, 256, 10**12, -(10**12)]),
)
value_lists = st.lists(signed_ns, min_size=1, max_size=400)
q_thousandths = st.integers(0, 100_000)

SUMMARY_FIELDS = ("count", "min_ns", "max_ns", "mean_ns", "p50_ns", "p90_ns", "p99_ns", "p999_ns")


# -- Histogram: exact values ----------------------------------------------------


def test_small_values_are_exact() -> None:
    """Values below 2**(SUB_BITS + 1) are reported exactly at every percentile."""
    values = list(range(-127, 128))
    h = filled(values)
    for k in range(0, 100_001, 250):
        assert h.percentile(k / 1000) == nearest_rank(values, k)


def test_exact_summary_for_small_input() -> None:
    """summary() of 1..10 gives exact count, min, max, mean and nearest-rank percentiles."""
    h = filled(list(range(1, 11)))
    assert h.summary() == Summary(
        count=10, min_ns=1, max_ns=10, mean_ns=6, p50_ns=5, p90_ns=9, p99_ns=10, p999_ns=10
    )


def test_single_value_is_every_percentile() -> None:
    """A histogram of one large value reports exactly that value at every q."""
    h = filled([987_654_321])
    assert {h.percentile(q) for q in (0, 0.1, 50, 99.9, 100)} == {987_654_321}
    assert h.summary().p50_ns == 987_654_321


def test_percentile_endpoints_are_exact_min_and_max() -> None:
    """percentile(0) is the exact min and percentile(100) the exact max."""
    h = filled([1_000_003, -2_000_001, 5_555_555_555])
    assert h.percentile(0) == -2_000_001
    assert h.percentile(100) == 5_555_555_555


def test_percentile_clamped_into_min_max() -> None:
    """A bucket midpoint is never reported outside [min, max]."""
    h = filled([1_000_000] * 3 + [1_000_001])
    assert 1_000_000 <= h.percentile(50) <= 1_000_001


def test_p999_uses_decimal_quantile() -> None:
    """q = 99.9 means exactly 999/1000 (rank 999 of 1000), not its binary float."""
    h = filled([0] * 998 + [1, 2])
    assert h.percentile(99.9) == 1
    assert h.summary().p999_ns == 1


def test_negative_values_order_below_zero() -> None:
    """Negative lateness sorts below zero and keeps its magnitude within the bound."""
    h = filled([-1_000_000, 0, 1_000_000])
    assert h.percentile(100 / 3) == -1_000_000
    assert h.percentile(50) == 0
    assert h.percentile(100) == 1_000_000


def test_min_max_total_mean_exact() -> None:
    """min, max, total and mean() are exact, even past float precision."""
    big = 2**62 + 1
    h = filled([big, big + 2, -5])
    assert (h.count, h.min, h.max, h.total) == (3, -5, big + 2, 2 * big - 3)
    assert h.mean() == (2 * big - 3) / 3


def test_summary_mean_rounds_half_up() -> None:
    """Summary.mean_ns rounds the exact mean half up (toward +inf)."""
    assert filled([1, 2]).summary().mean_ns == 2
    assert filled([-1, -2]).summary().mean_ns == -1
    assert filled([1, 2, 4]).summary().mean_ns == 2


def test_empty_queries_raise() -> None:
    """min, max, mean() and percentile() of an empty histogram raise ValueError."""
    h = Histogram()
    for query in (lambda: h.min, lambda: h.max, h.mean, lambda: h.percentile(50)):
        with pytest.raises(ValueError, match=r"^histogram is empty"):
            query()
    assert (h.count, h.total, h.bucket_count) == (0, 0, 0)


@pytest.mark.parametrize("q", [-0.1, 100.5, math.nan, math.inf])
def test_percentile_rejects_q_out_of_range(q: float) -> None:
    """percentile() names `q`, shows it and states the range; the histogram is unchanged."""
    h = filled([10, 20])
    with pytest.raises(ValueError, match=rf"^`q` must be in \[0, 100\] \(got {q!r}\)$"):
        h.percentile(q)
    assert h.summary() == filled([10, 20]).summary()


# -- Histogram: properties ------------------------------------------------------


@given(value_lists, q_thousandths)
def test_percentile_within_relative_error(values: list[int], k: int) -> None:
    """Any percentile is within 1/128 (< 1 %) of the exact nearest-rank value."""
    exact = nearest_rank(values, k)
    got = filled(values).percentile(k / 1000)
    assert within_bound(got, exact), (got, exact)


@given(value_lists)
def test_summary_matches_reference(values: list[int]) -> None:
    """summary() has exact count/min/max/mean and percentiles within the bound."""
    s = filled(values).summary()
    assert s.count == len(values)
    assert (s.min_ns, s.max_ns) == (min(values), max(values))
    assert s.mean_ns == math.floor(Fraction(sum(values), len(values)) + Fraction(1, 2))
    for got, k in (
        (s.p50_ns, 50_000),
        (s.p90_ns, 90_000),
        (s.p99_ns, 99_000),
        (s.p999_ns, 99_900),
    ):
        assert within_bound(got, nearest_rank(values, k)), (got, k)


@given(value_lists, value_lists, value_lists)
def test_summary_after_more_values_and_reset_equals_a_fresh_histogram(
    a: list[int], b: list[int], c: list[int]
) -> None:
    """The kept bucket order and summary never go stale: record, record_many, reset, merge."""
    h = filled(a)
    assert h.summary() is h.summary()  # kept while no value comes in
    for v in b:
        h.record(v)
    assert h.summary() == filled(a + b).summary()
    assert h.percentile(37.5) == filled(a + b).percentile(37.5)
    h.record_many(c)
    assert h.summary() == filled(a + b + c).summary()
    h.reset()
    assert h.summary() == Summary.empty()
    h.record_many(c)
    assert h.summary() == filled(c).summary()
    h.merge(filled(a))
    assert h.summary() == filled(c + a).summary()


@given(value_lists)
def test_min_max_mean_exact_property(values: list[int]) -> None:
    """min, max, total and mean() equal the exact values of the recorded list."""
    h = filled(values)
    assert (h.count, h.min, h.max, h.total) == (len(values), min(values), max(values), sum(values))
    assert h.mean() == sum(values) / len(values)


@given(value_lists, value_lists)
def test_merge_equals_recording_both(a: list[int], b: list[int]) -> None:
    """merge(other) is indistinguishable from recording both value lists in one histogram."""
    merged = filled(a)
    merged.merge(filled(b))
    both = filled(a + b)
    assert merged.summary() == both.summary()
    assert (merged.total, merged.bucket_count) == (both.total, both.bucket_count)
    for k in range(0, 100_001, 2_500):
        assert merged.percentile(k / 1000) == both.percentile(k / 1000)


def test_merge_with_empty_and_self() -> None:
    """Merging into an empty histogram copies; merging an empty one or itself behaves."""
    h = Histogram()
    h.merge(filled([5, -7]))
    assert (h.count, h.min, h.max) == (2, -7, 5)
    h.merge(Histogram())
    assert h.count == 2
    h.merge(h)
    assert h.summary() == filled([5, -7, 5, -7]).summary()


def test_reset_forgets_everything() -> None:
    """reset() empties the histogram and later records start afresh."""
    h = filled([10**9, -(10**9), 3])
    h.reset()
    assert (h.count, h.total, h.bucket_count) == (0, 0, 0)
    assert h.summary() == Summary.empty()
    h.record(42)
    assert (h.count, h.min, h.max, h.percentile(50)) == (1, 42, 42, 42)


def test_memory_bounded_over_one_second_range() -> None:
    """10**5 values spread log-uniformly over 1 ns .. 1 s touch under 2 000 buckets."""
    rng = random.Random(20240601)
    h = Histogram()
    for _ in range(100_000):
        h.record(int(10 ** rng.uniform(0, 9)))
    assert h.count == 100_000
    assert h.bucket_count < 2_000


def test_bucket_count_per_octave() -> None:
    """Every value of one power-of-two range lands in exactly 2**SUB_BITS buckets."""
    h = filled(list(range(1 << 20, 1 << 21)))
    assert h.bucket_count == 1 << Histogram.SUB_BITS


def test_documented_error_bound() -> None:
    """MAX_RELATIVE_ERROR states the bound the percentiles keep, and it is below 1 %."""
    assert Histogram.MAX_RELATIVE_ERROR == 1 / 128 < 0.01


# -- Summary ---------------------------------------------------------------------


def test_empty_summary_is_all_zero() -> None:
    """An empty histogram's summary and Summary.empty() have every field 0."""
    s = Histogram().summary()
    assert s == Summary.empty()
    assert s.to_dict() == dict.fromkeys(SUMMARY_FIELDS, 0)


def test_summary_to_dict_plain_ints() -> None:
    """Summary.to_dict() has the fixed field names, in order, with plain int values."""
    d = filled([3, 1, 2]).summary().to_dict()
    assert tuple(d) == SUMMARY_FIELDS
    assert all(type(v) is int for v in d.values())


def test_summary_is_frozen() -> None:
    """Summary is immutable."""
    with pytest.raises(dataclasses.FrozenInstanceError):
        Summary.empty().count = 1  # type: ignore[misc]


# -- LinearFit -------------------------------------------------------------------


def test_slope_of_exact_line() -> None:
    """Points on y = 3x + 7 give slope exactly 3.0."""
    fit = LinearFit()
    for x in range(1000):
        fit.add(x, 3 * x + 7)
    assert fit.slope() == 3.0
    assert fit.count == 1000


def test_slope_of_constant_is_zero() -> None:
    """A constant y gives slope 0.0."""
    fit = LinearFit()
    for x in range(100):
        fit.add(x, 12_345)
    assert fit.slope() == 0.0


def test_slope_exact_far_from_origin() -> None:
    """Huge x and y (10**7 cycles of second-scale lateness) lose no precision."""
    fit = LinearFit()
    x0 = 10**7
    for k in range(100):
        fit.add(x0 + k, -2 * (x0 + k) + 10**15)
    assert fit.slope() == -2.0


def test_slope_degenerate_is_zero() -> None:
    """No point, one point, or one distinct x gives slope 0.0."""
    fit = LinearFit()
    assert fit.slope() == 0.0
    fit.add(5, 100)
    assert fit.slope() == 0.0
    fit.add(5, 900)
    assert fit.slope() == 0.0


def test_linear_fit_reset() -> None:
    """reset() forgets every point."""
    fit = LinearFit()
    fit.add(0, 0)
    fit.add(1, 10)
    fit.reset()
    assert (fit.count, fit.slope()) == (0, 0.0)
    fit.add(0, 0)
    fit.add(2, 2)
    assert fit.slope() == 1.0


@given(st.lists(st.tuples(st.integers(0, 10**6), st.integers(-(10**9), 10**9)), min_size=2))
def test_slope_matches_references(points: list[tuple[int, int]]) -> None:
    """slope() is the exact least-squares slope, and agrees with a float reference."""
    fit = LinearFit()
    for x, y in points:
        fit.add(x, y)
    n = len(points)
    mx = Fraction(sum(x for x, _ in points), n)
    my = Fraction(sum(y for _, y in points), n)
    sxx = sum((x - mx) ** 2 for x, _ in points)
    if sxx == 0:
        assert fit.slope() == 0.0
        return
    exact = sum((x - mx) * (y - my) for x, y in points) / sxx
    assert fit.slope() == float(exact)
    fx = sum(x for x, _ in points) / n
    fy = sum(y for _, y in points) / n
    ref = sum((x - fx) * (y - fy) for x, y in points) / sum((x - fx) ** 2 for x, _ in points)
    assert math.isclose(fit.slope(), ref, rel_tol=1e-6, abs_tol=1e-6)


# -- TaskStats -------------------------------------------------------------------


def test_task_stats_fields_in_order() -> None:
    """TaskStats has the fixed fields in the documented order, then the later ones."""
    assert [f.name for f in dataclasses.fields(TaskStats)] == [
        "name",
        "period_ns",
        "cycles",
        "skipped_slots",
        "overruns",
        "faults",
        "lateness",
        "jitter",
        "exec_time",
        "drift_ns_per_cycle",
        "last_lateness_ns",
        "fault_state",
        "consecutive_faults",
        "paused_slots",
        "segment",
        "paused",
        "drift_ci_ns_per_cycle",
        "lateness_split",
        "owner",
        "standby_slots",
        "handover_slots",
    ]


def test_task_stats_to_dict_is_json() -> None:
    """TaskStats.to_dict() nests plain dicts and round-trips through JSON."""
    stats = TaskStats(
        name="ctl",
        period_ns=1_000_000,
        cycles=3,
        skipped_slots=1,
        overruns=0,
        faults=0,
        lateness=filled([-5, 10, 60_000]).summary(),
        jitter=filled([7, 9]).summary(),
        exec_time=Summary.empty(),
        drift_ns_per_cycle=0.25,
        last_lateness_ns=None,
    )
    d = stats.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["lateness"] == stats.lateness.to_dict()
    assert d["exec_time"] == dict.fromkeys(SUMMARY_FIELDS, 0)
    assert (d["drift_ns_per_cycle"], d["last_lateness_ns"]) == (0.25, None)
    assert d["drift_ci_ns_per_cycle"] is None  # too few cycles for an interval


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(-(10**12), 10**12) | st.integers(-300, 300), max_size=400))
def test_record_many_equals_record(values: list[int]) -> None:
    """A batch gives exactly the buckets, min, max and total of one record per value."""
    one, many = Histogram(), Histogram()
    for v in values:
        one.record(v)
    many.record(5)
    one.record(5)
    many.record_many(values)
    assert many._counts == one._counts
    assert (many.min, many.max, many.total) == (one.min, one.max, one.total)


@settings(max_examples=200, deadline=None)
@given(st.integers(-1000, 10**6), st.lists(st.integers(-(10**9), 10**9), max_size=300))
def test_add_run_equals_add(x0: int, ys: list[int]) -> None:
    """A run of consecutive x gives exactly the accumulators of one add per point."""
    one, run = LinearFit(), LinearFit()
    for k, y in enumerate(ys):
        one.add(x0 + k, y)
    run.add_run(x0, ys)
    assert (run._n, run._sx, run._sy, run._sxy, run._sxx) == (
        one._n,
        one._sx,
        one._sy,
        one._sxy,
        one._sxx,
    )


def test_percentile_since_measures_only_the_later_values() -> None:
    """percentile_since(counts()) sees only what was recorded after the copy."""
    h = Histogram()
    h.record_many([10_000] * 1000)
    before = h.counts()
    h.record_many(list(range(1_000_000, 1_100_000, 1000)))
    p99 = h.percentile_since(before, 99)
    assert abs(p99 - 1_099_000) <= 1_099_000 * Histogram.MAX_RELATIVE_ERROR
    with pytest.raises(ValueError, match="empty"):
        h.percentile_since(h.counts(), 50)


def test_format_stats_one_row_per_task() -> None:
    """format_stats prints a header, a rule and one aligned row per task, lateness in µs."""
    from gridtick import format_stats

    summary = Summary(3, 20_000, 90_000, 40_000, 35_000, 80_000, 90_000, 90_000)
    stats = {
        name: TaskStats(name, 1_000_000, 3, 1, 0, 0, summary, Summary.empty(), summary, 0.5, 1)
        for name in ("control", "planner")
    }
    stats["planner"] = dataclasses.replace(stats["planner"], drift_ci_ns_per_cycle=12.5)
    lines = format_stats(stats).splitlines()
    assert lines[0].split()[:3] == ["task", "cycles", "skipped"]
    assert [line.split()[0] for line in lines[2:]] == ["control", "planner"]
    assert lines[2].split()[1:6] == ["3", "1", "0", "35.0", "90.0"]
    assert [line.split()[-3:-1] for line in lines[2:]] == [["0.500", "—"], ["0.500", "12.500"]]
    assert len({len(line) for line in lines}) == 1
