"""``gridtick audit`` on window summaries: their lateness histograms give exact percentiles."""

from __future__ import annotations

import json
import re
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from structlog.testing import capture_logs

from auditlogs import cycles, one_error, report, run_audit, started, stopped, windows, write
from auditlogs import write_captured as write_log
from gridtick._cli import _auditreport, _logscan
from gridtick._cli._logacc import NeedSequential
from gridtick._record._histogram import (
    MAX_BUCKET,
    MIN_BUCKET,
    BucketSum,
    Histogram,
    add_buckets,
    bucket_of,
    decode_buckets,
    encode_buckets,
)
from gridtick.testing import VirtualTime

P = 1_000_000
START = 1_000_000_000  # VirtualTime's clock at the start: the epoch
BUSY = frozenset(range(2000, 3000, 40))  # 25 slots of the third second
ERROR = Histogram.MAX_RELATIVE_ERROR

Events = list[dict[str, Any]]


def _latency(expiry_ns: int) -> int:
    """40..70 µs, spread over the slots."""
    return 40_000 + ((expiry_ns - START) // P * 7919) % 30_000


def _busy(expiry_ns: int) -> int:
    """The loop is held 1.5 ms ahead of each of the busy slots' wakes."""
    return 1_500_000 if (expiry_ns - START) // P in BUSY else 0


async def _busy_second(**options: Any) -> tuple[Events, Any]:
    """6 s of a 1 kHz task on 1 s windows; one second holds 25 loop blocks of 1.5 ms."""
    vt = VirtualTime(wake_latency_ns=_latency, loop_delay_ns=_busy)
    sched = vt.scheduler(log_window=1.0, name="main", **options)
    sched.add_cyclic(lambda: None, period_ns=P, name="control")
    with capture_logs() as logs:
        await vt.run(sched, 6000 * P)
    return logs, sched.stats()["control"]


def _without(logs: Events, *names: str) -> Events:
    return [{k: v for k, v in e.items() if k not in names} for e in logs]


def _lateness(doc: dict[str, Any]) -> dict[str, Any]:
    (task,) = doc["tasks"]
    lateness: dict[str, Any] = task["lateness_ns"]
    return lateness


@pytest.mark.asyncio
async def test_one_busy_window_does_not_set_the_runs_p99(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One busy second makes its window's p99 1.5 ms; the audit reports the run's p99 (as
    stats() does) and the gate passes above it and fails below."""
    logs, stats = await _busy_second()
    ws = [e for e in logs if e["event"] == "cycle_window"]
    assert max(w["lateness_p99_ns"] for w in ws) > 1_000_000  # the busy window's
    assert stats.lateness.p99_ns < 75_000  # 25 of 6000 runs: the run's p99 is low
    log = write_log(tmp_path / "run.jsonl", logs)
    code, doc = report(capsys, log)
    assert code == 0 and doc["tasks"][0]["source"] == "windows"
    lat = _lateness(doc)
    assert lat["p99_upper_bound"] is False
    assert (lat["p50"], lat["p99"], lat["p999"]) == (
        stats.lateness.p50_ns,
        stats.lateness.p99_ns,
        stats.lateness.p999_ns,
    )
    assert (lat["min"], lat["max"]) == (stats.lateness.min_ns, stats.lateness.max_ns)
    # and within the histogram's error of the exact order statistic
    values = sorted(_latency(START + slot * P) for slot in range(1, 6000) if slot - 1 not in BUSY)
    exact = values[-(-99 * stats.cycles // 100) - 1]
    assert abs(lat["p99"] - exact) <= ERROR * exact
    above, below = lat["p99"] * 11 // 10, lat["p99"] * 9 // 10
    assert run_audit(log, "--max-p99", f"{above}ns") == 0
    capsys.readouterr()
    code, doc = report(capsys, log, "--max-p99", f"{below}ns")
    assert code == 1
    (v,) = doc["violations"]
    assert v["check"] == "max_p99" and v["value"] == lat["p99"]
    assert "upper bound" not in v["message"]
    assert run_audit(log) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "control" in line)
    assert f"{lat['p99'] / 1000:,.1f}" in row and "≤" not in row


@pytest.mark.asyncio
async def test_windows_without_their_histogram_are_an_upper_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A log written before the windows carried their histogram: p99 stays the largest
    window p99, marked as a bound, and that gate fails as before."""
    logs, stats = await _busy_second()
    log = write_log(tmp_path / "old.jsonl", _without(logs, "lateness_hist"))
    code, doc = report(capsys, log, "--max-p99", f"{stats.lateness.p99_ns * 2}ns")
    lat = _lateness(doc)
    assert code == 1 and lat["p99_upper_bound"] is True
    assert lat["p50"] is None and lat["p999"] is None and lat["p99"] > 1_000_000
    assert "upper bound" in doc["violations"][0]["message"]


@pytest.mark.asyncio
async def test_one_window_without_a_histogram_makes_the_p99_a_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """If one window with runs lacks its histogram, the percentiles cannot be exact."""
    logs, _ = await _busy_second()
    i = next(i for i, e in enumerate(logs) if e["event"] == "cycle_window")
    logs[i] = _without([logs[i]], "lateness_hist")[0]
    _, doc = report(capsys, write_log(tmp_path / "mixed.jsonl", logs))
    assert _lateness(doc)["p99_upper_bound"] is True


async def _live_run(log_cycles: bool) -> Events:
    """Two tasks on 50 ms windows with every live change: one is paused, resumed and
    re-timed, the other removed; varied lateness throughout."""
    vt = VirtualTime(wake_latency_ns=lambda e: 20_000 + (e // P * 7919) % 400_000)
    sched = vt.scheduler(log_window=0.05, name="main", log_cycles=log_cycles)
    sched.add_cyclic(lambda: None, period_ns=P, name="a")
    sched.add_cyclic(lambda: None, period_ns=2 * P, name="b")
    with capture_logs() as logs:
        await sched.__aenter__()
        await vt.settle()
        epoch = sched.epoch_ns or 0
        await vt.advance_to(epoch + 60 * P + P // 2)
        sched.pause("a")
        await vt.advance_to(epoch + 90 * P + P // 2)
        sched.resume("a")
        await vt.advance_to(epoch + 170 * P + P // 2)
        sched.reschedule("a", period_ns=3 * P)
        await vt.advance_to(epoch + 250 * P + P // 2)
        removed = sched.remove("b")
        await vt.advance_to(epoch + 400 * P)
        await sched.__aexit__(None, None, None)
    await removed  # type: ignore[misc]
    return logs


@pytest.mark.asyncio
async def test_windows_give_the_percentiles_of_the_cycle_events(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Across pauses, a re-time and a removal, the windows alone give the same p50, p99
    and p99.9 as every run's cycle event."""
    logs = await _live_run(log_cycles=True)
    full = write_log(tmp_path / "full.jsonl", logs)
    code, with_cycles = report(capsys, full)
    assert code == 0
    no_cycles = [e for e in logs if e["event"] != "cycle"]
    code, from_windows = report(capsys, write_log(tmp_path / "windows.jsonl", no_cycles))
    assert code == 0
    assert [t["source"] for t in with_cycles["tasks"]] == ["cycles", "cycles"]
    assert [t["source"] for t in from_windows["tasks"]] == ["windows", "windows"]
    assert from_windows["tasks"][0]["segments"] == 2
    for a, b in zip(with_cycles["tasks"], from_windows["tasks"], strict=True):
        la, lb = a["lateness_ns"], b["lateness_ns"]
        assert (la["p50"], la["p99"], la["p999"]) == (lb["p50"], lb["p99"], lb["p999"])
        assert (la["min"], la["max"], lb["p99_upper_bound"]) == (lb["min"], lb["max"], False)


@pytest.mark.asyncio
async def test_split_scans_merge_the_histograms_exactly(tmp_path: Path) -> None:
    """Two chunks split at any line add their windows' histograms up to the one-pass
    report (or ask for one pass)."""
    logs = await _live_run(log_cycles=False)
    log = str(write_log(tmp_path / "w.jsonl", logs))
    whole = _auditreport.reports(_logscan.scan([log]), 1000.0)
    assert all(r.lateness is not None and not r.lateness.p99_upper_bound for r in whole)
    ends = [0]
    with open(log, "rb") as f:
        for line in f:
            ends.append(ends[-1] + len(line))
    for cut in ends[1:-1]:
        plan = [(log, 0, cut, cut), (log, cut, None, ends[-1] - cut)]
        parts = [_logscan.scan_chunk(p, a, b) for p, a, b, _ in plan]
        try:
            merged = _logscan.merge(plan, parts)
        except NeedSequential:
            continue
        assert _auditreport.reports(merged, 1000.0) == whole, cut


def _window_log(tmp_path: Path, **change: Any) -> Path:
    """A run of 200 cycles in two windows whose first window's fields are ``change``d."""
    cs = cycles("control", 200)
    ws = windows(cs)
    for w, chunk in zip(ws, (cs[:100], cs[100:]), strict=True):
        h = Histogram()
        h.record_many(c["lateness_ns"] for c in chunk)
        w["lateness_hist"] = encode_buckets(sorted(h.counts().items()))
    ws[0].update(change)
    return write(tmp_path / "w.log", [started(), *ws, stopped()])


def test_synthetic_windows_with_histograms_are_exact(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Histograms written by hand add up to the percentiles of the runs themselves."""
    cs = cycles("control", 200)
    h = Histogram()
    h.record_many(c["lateness_ns"] for c in cs)
    code, doc = report(capsys, _window_log(tmp_path))
    lat = _lateness(doc)
    assert code == 0 and lat["p99_upper_bound"] is False
    assert (lat["p50"], lat["p99"], lat["p999"]) == tuple(h.percentile(q) for q in (50, 99, 99.9))


@pytest.mark.parametrize(
    ("hist", "message"),
    [
        (
            "1,2",
            r'"lateness_hist" must be a list of integers: the first bucket, then counts > 0 '
            r'and skips < 0 \(got "1,2"\)',
        ),
        ([2500, 1.5], r'"lateness_hist" must be a list of integers.* \(got \[2500, 1\.5\]\)'),
        ([2500, True], r'"lateness_hist" must be a list of integers.* \(got \[2500, true\]\)'),
        ([2500, 0, 100], r'"lateness_hist" must be a list of integers.*\(a bucket count of 0\)'),
        ([2500, 100, -3], r'"lateness_hist" must be a list.*\(no count after the last skip\)'),
        ([2500], r'"lateness_hist" must be a list of integers.*\(no count\)'),
        ([], r'"lateness_hist" is empty but the window has 100 cycles'),
        ([2500, 99], r'"lateness_hist" counts 99 values but the window has 100 cycles'),
        ([2500, 100], r'"lateness_hist" spans buckets 2500\.\.2500, but lateness_min_ns \d+ '),
        ([MAX_BUCKET, -1, 100], r'"lateness_hist" buckets 3711\.\.3712 lie outside -3712\.\.3711'),
        ([1 << 63, 100], r'"lateness_hist" must be a list of integers'),
    ],
)
def test_a_bad_histogram_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], hist: Any, message: str
) -> None:
    """A histogram that is not one, or does not describe its window, names the line."""
    assert run_audit(_window_log(tmp_path, lateness_hist=hist)) == 2
    line = one_error(capsys)
    assert line.startswith(f"gridtick audit: error: {tmp_path / 'w.log'}:2: cycle_window event: ")
    assert re.search(message, line), line


def test_a_window_of_no_run_may_carry_an_empty_histogram(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A window of skipped slots only has no lateness: an empty histogram is its own."""
    cs = cycles("control", 100)
    (w,) = windows(cs)
    h = Histogram()
    h.record_many(c["lateness_ns"] for c in cs)
    w["lateness_hist"] = encode_buckets(sorted(h.counts().items()))
    last = {
        **w,
        "cycles": 0,
        "first_index": 100,
        "first_slot": 100,
        "last_slot": 102,
        "skipped": 3,
        "lateness_hist": [],
    }
    code, doc = report(capsys, write(tmp_path / "w.log", [started(), w, last, stopped()]))
    assert code == 0 and _lateness(doc)["p99"] == h.percentile(99)


_ints = st.integers(-5000, 5000) | st.integers(-(1 << 64), 1 << 64) | st.just(100)
_odd = st.booleans() | st.floats() | st.text()
_hists = st.lists(_ints, max_size=8) | st.lists(_odd, max_size=3)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hist=_hists | st.integers() | st.none())
def test_random_histograms_never_raise(hist: Any) -> None:
    """Whatever ``lateness_hist`` holds, the audit ends in exit 0 or 2, never raises."""
    with tempfile.TemporaryDirectory() as d:
        assert run_audit(_window_log(Path(d), lateness_hist=hist)) in (0, 2)


# --- the encoding ---------------------------------------------------------------------------


def test_encoding_round_trips_sparse_counts() -> None:
    """Counted buckets in order, with runs of empty ones as one negative skip."""
    h = Histogram()
    for v in (-300, -5, 0, 3, 3, 129, 130, 50_000, 50_100, 2_000_000, (1 << 63) - 1):
        h.record(v)
    buckets = h.counts_since({})
    encoded = encode_buckets(buckets)
    assert encoded[0] == bucket_of(-300) and all(n != 0 for n in encoded[1:])
    counts, first, last = decode_buckets(encoded)
    assert sorted(counts.items()) == buckets == sorted(h.counts().items())
    assert (first, last) == (bucket_of(-300), MAX_BUCKET)
    assert encode_buckets([(5, 2), (6, 1), (9, 4)]) == [5, 2, 1, -2, 4]
    assert encode_buckets([]) == []
    assert bucket_of(-(1 << 63)) == MIN_BUCKET == -MAX_BUCKET - 1


_window_buckets = st.dictionaries(
    st.integers(MIN_BUCKET, MAX_BUCKET), st.integers(1, 1 << 40), min_size=1, max_size=40
).map(lambda d: encode_buckets(sorted(d.items())))
_encoded_lists = st.lists(st.integers(-(1 << 63), (1 << 63) - 1), max_size=12)


@settings(max_examples=300, deadline=None)
@given(windows=st.lists(_window_buckets, min_size=1, max_size=8), cut=st.integers(0, 8))
def test_dense_bucket_sum_equals_adding_bucket_by_bucket(
    windows: list[list[int]], cut: int
) -> None:
    """``BucketSum``, window by window and merged in two parts, gives ``add_buckets``'s counts."""
    reference: defaultdict[int, int] = defaultdict(int)
    parts = (BucketSum(), BucketSum())
    for k, encoded in enumerate(windows):
        expected = add_buckets(reference, encoded)
        assert parts[k >= cut].add(encoded) == expected
    whole = BucketSum()
    whole.merge(parts[0])
    whole.merge(parts[1])
    assert whole.as_dict() == dict(sorted(reference.items()))
    assert list(whole.as_dict()) == sorted(reference)
    assert MIN_BUCKET <= whole.base == min(reference)
    assert max(reference) < whole.base + len(whole.counts) <= MAX_BUCKET + 1


@settings(max_examples=300, deadline=None)
@given(encoded=_encoded_lists)
def test_dense_bucket_sum_refuses_what_add_buckets_refuses(encoded: list[int]) -> None:
    """A list ``add_buckets`` refuses, or one reaching past int64's buckets, adds nothing."""
    try:
        expected = add_buckets(defaultdict(int), encoded)
    except ValueError:
        expected = None
    into = BucketSum()
    into.add([0, 5])
    if expected is None or expected[1] < MIN_BUCKET or expected[2] > MAX_BUCKET:
        with pytest.raises(ValueError):
            into.add(encoded)
        assert into.as_dict() == {0: 5}
    else:
        assert into.add(encoded) == expected


def test_counts_since_is_the_interval_alone() -> None:
    """``counts_since`` gives the buckets of the values recorded after ``counts()``."""
    h = Histogram()
    h.record_many([10, 20, 300, 300])
    earlier = h.counts()
    h.record_many([20, 300, 5000])
    assert h.counts_since(earlier) == [(20, 1), (bucket_of(300), 1), (bucket_of(5000), 1)]
    assert h.percentile_since(earlier, 50) == 302  # 300's bucket, 300..303, by its middle
    assert json.dumps(encode_buckets(h.counts_since(earlier))) == (
        f"[20, 1, {21 - bucket_of(300)}, 1, {bucket_of(300) + 1 - bucket_of(5000)}, 1]"
    )
