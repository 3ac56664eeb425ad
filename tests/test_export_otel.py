"""gridtick.export.instrument_otel on virtual time, read through the SDK's InMemoryMetricReader."""

from __future__ import annotations

import sys
from typing import Any

import pytest
from opentelemetry.sdk.metrics import MeterProvider
from opentelemetry.sdk.metrics.export import InMemoryMetricReader

import gridtick
from gridtick import ConfigurationError, SignatureError
from gridtick.export import instrument_otel
from gridtick.export._prometheus import DEFAULT_BUCKETS_NS
from gridtick.testing import VirtualTime

P = 1_000_000  # 1 ms
LATENESS_NS = (0, 1_500, 3_000, 40_000, 150_000, 700_000)


def latency(expiry_ns: int) -> int:
    """Wake latency cycling through LATENESS_NS, one value per millisecond slot."""
    return LATENESS_NS[(expiry_ns // P) % len(LATENESS_NS)]


def read(reader: InMemoryMetricReader) -> dict[str, Any]:
    """One collection: metric name -> the metric (its data points, unit)."""
    data = reader.get_metrics_data()
    assert data is not None
    return {
        m.name: m for rm in data.resource_metrics for sm in rm.scope_metrics for m in sm.metrics
    }


def points(metric: Any) -> dict[str, Any]:
    """A metric's data points by their ``task`` attribute."""
    return {p.attributes.get("task", ""): p for p in metric.data.data_points}


class ApiOnly:
    """A meter provider seen through the API only (no readers to add a producer to)."""

    def __init__(self, provider: MeterProvider) -> None:
        self.get_meter = provider.get_meter


def setup(
    vt: VirtualTime, provider: list[MeterProvider] | None = None, *, producer: bool = True
) -> tuple[gridtick.Scheduler, InMemoryMetricReader, list[int]]:
    sched = vt.scheduler(name="cell")
    seen: list[int] = []

    def fast(cycle: gridtick.Cycle) -> None:
        seen.append(cycle.lateness_ns)

    sched.add_cyclic(fast, period_ns=P, name="fast")
    sched.add_cyclic(lambda: None, period_ns=3 * P, name="slow", group="io")
    reader = InMemoryMetricReader()
    made = MeterProvider(metric_readers=[reader])
    instrument_otel(sched, meter_provider=made if producer else ApiOnly(made))
    if provider is not None:
        provider.append(made)
    return sched, reader, seen


@pytest.mark.asyncio
@pytest.mark.parametrize("producer", [True, False], ids=["producer", "fed"])
async def test_counters_gauges_and_histograms_match_stats(producer: bool) -> None:
    """Names and units as specified; counters equal stats(); the lateness histogram has the
    1-2-5 boundaries in seconds and counts the known values, built by a MetricProducer or
    fed once per collection."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, reader, seen = setup(vt, producer=producer)
    await sched.__aenter__()
    await vt.advance(300 * P)
    metrics = read(reader)
    stats = sched.stats()
    assert metrics["gridtick.task.cycles"].unit == "{cycle}"
    assert metrics["gridtick.task.lateness"].unit == "s"
    assert metrics["gridtick.task.period"].unit == "s"
    cycles = points(metrics["gridtick.task.cycles"])
    assert {k: p.value for k, p in cycles.items()} == {k: s.cycles for k, s in stats.items()}
    assert cycles["fast"].value == len(seen) > 250
    assert dict(cycles["slow"].attributes) == {"scheduler": "cell", "task": "slow", "group": "io"}
    for name, field in (
        ("gridtick.task.skipped_slots", "skipped_slots"),
        ("gridtick.task.paused_slots", "paused_slots"),
        ("gridtick.task.overruns", "overruns"),
        ("gridtick.task.faults", "faults"),
    ):
        got = {k: p.value for k, p in points(metrics[name]).items()}
        assert got == {k: getattr(s, field) for k, s in stats.items()}, name
    period = points(metrics["gridtick.task.period"])
    assert period["slow"].value == pytest.approx(0.003)
    assert points(metrics["gridtick.loop.stalls"])[""].value == 0
    assert points(metrics["gridtick.host.stalls"])[""].value == 0  # virtual time: split
    lateness = points(metrics["gridtick.task.lateness"])["fast"]
    assert list(lateness.explicit_bounds) == [b / 1e9 for b in DEFAULT_BUCKETS_NS]
    assert lateness.count == len(seen) == stats["fast"].lateness.count
    bounds = list(DEFAULT_BUCKETS_NS)
    edges = zip([-1, *bounds[:-1]], bounds, strict=True)
    expected = [sum(1 for v in seen if lo < v <= hi) for lo, hi in edges]
    expected.append(sum(1 for v in seen if v > bounds[-1]))
    assert list(lateness.bucket_counts) == expected
    # a second collection adds only what ran since (cumulative temporality)
    await vt.advance(30 * P)
    again = read(reader)
    assert points(again["gridtick.task.lateness"])["fast"].count == len(seen)
    assert len(seen) == stats["fast"].cycles + 30
    slow = points(again["gridtick.task.lateness"])["slow"]
    # a producer's points carry the task's period as a bound; fed histograms cannot
    # (an SDK before 1.46 has no MetricProducer: fed there too)
    has_producers = isinstance(getattr(reader, "_metric_producers", None), tuple)
    assert (0.003 in slow.explicit_bounds) is (producer and has_producers)
    assert slow.count == sched.stats()["slow"].lateness.count
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_follows_the_live_task_set() -> None:
    """A removed task is no longer observed; a re-added name's counters start from zero."""
    vt = VirtualTime()
    sched, reader, _ = setup(vt)
    await sched.__aenter__()
    sched.add_cyclic(lambda: None, period_ns=2 * P, name="late")
    await vt.advance(40 * P)
    first = points(read(reader)["gridtick.task.cycles"])["late"].value
    assert first == sched.stats()["late"].cycles > 0
    await sched.remove("late")
    assert "late" not in points(read(reader)["gridtick.task.cycles"])
    sched.add_cyclic(lambda: None, period_ns=2 * P, name="late")
    await vt.advance(4 * P)
    again = points(read(reader)["gridtick.task.cycles"])["late"].value
    assert again == sched.stats()["late"].cycles
    assert 0 < again < first
    await sched.__aexit__(None, None, None)


def test_negative_lateness_is_recorded_as_zero() -> None:
    """OpenTelemetry drops negative values: an early start goes in as 0 (first bucket)."""
    from gridtick.export._otel import _Feed

    class Recorder:
        def __init__(self) -> None:
            self.values: list[float] = []

        def record(self, value: float, attributes: Any) -> None:
            self.values.append(value)

    hist = gridtick._record._histogram.Histogram()
    for v in (-5_000, -5_000, 2_000):
        hist.record(v)
    rec = Recorder()
    _Feed._feed(rec, hist.counts(), None, {})
    assert sorted(rec.values) == [0.0, 0.0, pytest.approx(2e-06, rel=1 / 128)]
    rec.values.clear()
    before = hist.counts()
    hist.record(2_000)
    _Feed._feed(rec, hist.counts(), before, {})
    assert rec.values == [
        pytest.approx(2e-06, rel=1 / 128)
    ]  # only what grew since the last collection


def test_bad_input_is_refused_and_adds_nothing() -> None:
    """Not a scheduler: SignatureError; the same scheduler twice on one provider:
    ConfigurationError, and the provider's instruments are unchanged."""
    with pytest.raises(SignatureError, match=r"^`sched` must be a gridtick.Scheduler \(got"):
        instrument_otel("sched")  # type: ignore[arg-type]
    vt = VirtualTime()
    made: list[MeterProvider] = []
    sched, reader, _ = setup(vt, made)
    before = set(read(reader))
    with pytest.raises(ConfigurationError, match=r"^`sched` 'cell' is already instrumented"):
        instrument_otel(sched, meter_provider=made[0])
    assert set(read(reader)) == before
    assert len(read(reader)["gridtick.task.cycles"].data.data_points) == 2  # not doubled
    other = MeterProvider(metric_readers=[InMemoryMetricReader()])
    instrument_otel(sched, meter_provider=other)  # another provider is fine


def test_missing_extra_names_the_install_command(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without OpenTelemetry: ImportError naming pip install 'gridtick[otel]'."""
    for name in [m for m in sys.modules if m.startswith("opentelemetry")]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError, match=r"pip install 'gridtick\[otel\]'"):
        instrument_otel(VirtualTime().scheduler())
