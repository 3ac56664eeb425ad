"""``instrument_otel``: the scheduler's statistics as OpenTelemetry metrics.

OpenTelemetry has no asynchronous histogram, so the instruments are of two
kinds, and neither makes an SDK call on the loop thread:

* counters and gauges are **observable** instruments; their callbacks run on
  the metric reader's thread at each collection and report a snapshot of the
  scheduler (taken on its loop in slices, see ``_snapshot``);
* the three histograms, where the SDK has ``MetricProducer`` (1.46 on) and the
  provider is the SDK's: a producer added to each of the provider's readers
  builds their data points from the same snapshot (explicit bounds in seconds:
  1-2-5 from 1 µs to 1 s plus the task's period; cumulative), at the cost of a
  few operations per bucket, not per run;
* otherwise, ordinary histograms **fed at collection**: the first callback of a
  collection takes the snapshot and records, for every bucket of the
  scheduler's own histograms that grew since the previous collection, its
  representative value as many times as it grew: one SDK ``record`` per run,
  paid on the reader's thread (measured in ``benchmarks/metrics_scrape.py``),
  never on the loop. They ask for explicit boundaries in seconds (the SDK's
  defaults are in milliseconds); OpenTelemetry histograms drop negative values,
  so an early start (negative lateness) is recorded as 0.

Both kinds are explicit-bucket histograms, which the SDK's Prometheus exporter
can serve (it fails on exponential ones).
"""

from __future__ import annotations

import threading
import time
import weakref
from collections.abc import Iterable
from typing import Any

from .._exceptions import ConfigurationError, SignatureError
from .._isolation._thread import SWITCH_INTERVAL
from .._record._histogram import bucket_value
from .._scheduler import Scheduler
from ._prometheus import DEFAULT_BUCKETS_NS, SCRAPE_SWITCH_INTERVAL
from ._replicas import replica_samples
from ._snapshot import (
    HistSnapshot,
    Snapshot,
    TaskSnapshot,
    cumulative,
    take_snapshot,
    thresholds,
)

__all__ = ["instrument_otel"]

_IMPORT_HINT = "pip install 'gridtick[otel]'"
_BOUNDARIES_S = [b / 1e9 for b in DEFAULT_BUCKETS_NS]

_COUNTERS = (
    ("gridtick.task.cycles", "{cycle}", "Runs of the task (faulted runs included).", "cycles"),
    (
        "gridtick.task.skipped_slots",
        "{slot}",
        "Grid slots abandoned by skip-realigns.",
        "skipped_slots",
    ),
    ("gridtick.task.paused_slots", "{slot}", "Grid slots missed while paused.", "paused_slots"),
    ("gridtick.task.overruns", "{overrun}", "Runs longer than the period or budget.", "overruns"),
    ("gridtick.task.faults", "{fault}", "Runs whose body raised.", "faults"),
)
_HISTOGRAMS = (
    ("gridtick.task.lateness", "Start of a run minus its grid point (negative: 0).", "lateness"),
    ("gridtick.task.jitter", "|actual period - declared period| of consecutive runs.", "jitter"),
    ("gridtick.task.execution.duration", "Execution time of a run's body.", "exec_time"),
)

# schedulers instrumented, with the meter providers they were instrumented on
_INSTRUMENTED: weakref.WeakKeyDictionary[Scheduler, list[Any]] = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


def _import_otel() -> Any:
    try:
        from opentelemetry import metrics
    except ImportError as exc:
        raise ImportError(
            f"gridtick.export.instrument_otel needs OpenTelemetry: {_IMPORT_HINT}"
        ) from exc
    return metrics


def _replica_instruments(meter: Any, metrics: Any, sched: Scheduler) -> None:
    """``gridtick.task.owner`` and ``gridtick.task.handover_slots`` (``placement="one"``
    tasks only: ``_replicas``)."""

    def observe(field: str) -> Any:
        def callback(options: Any) -> Iterable[Any]:
            return [
                metrics.Observation(
                    getattr(s, field), {"scheduler": sched.name, "task": s.task, "group": s.group}
                )
                for s in replica_samples(sched)
            ]

        return callback

    meter.create_observable_gauge(
        "gridtick.task.owner",
        callbacks=[observe("owner")],
        unit="1",
        description='1 while this replica owns the placement="one" task, else 0.',
    )
    meter.create_observable_counter(
        "gridtick.task.handover_slots",
        callbacks=[observe("handover_slots")],
        unit="{slot}",
        description="Slots no replica ran while ownership of the task moved to this replica.",
    )


def _attributes(snap: Snapshot, t: TaskSnapshot) -> dict[str, str]:
    return {"scheduler": snap.scheduler, "task": t.name, "group": t.group}


class _Feed:
    """The snapshot of the current collection, and what the histograms were fed so far."""

    def __init__(self, sched: Scheduler, histograms: list[Any]) -> None:
        self.sched = sched
        self.histograms = histograms
        self.snap: Snapshot | None = None
        self.fed: dict[tuple[object, str], dict[int, int]] = {}  # (task, field) -> counts
        self.lock = threading.Lock()

    def refresh(self) -> Snapshot:
        """A new snapshot; the histograms fed with what each bucket gained since the last."""
        with self.lock:
            token = object()
            if SCRAPE_SWITCH_INTERVAL is not None:
                SWITCH_INTERVAL.hold(id(token), SCRAPE_SWITCH_INTERVAL)
            try:
                snap = self.snap = take_snapshot(self.sched)
                if not self.histograms:
                    return snap  # a producer builds them (see _Producer)
                fed: dict[tuple[object, str], dict[int, int]] = {}
                for t in snap.tasks:
                    attributes = _attributes(snap, t)
                    for histogram, (_, _, field) in zip(self.histograms, _HISTOGRAMS, strict=True):
                        hist: HistSnapshot = getattr(t, field)
                        key = (t.task, field)
                        self._feed(histogram, hist.counts, self.fed.get(key), attributes)
                        fed[key] = hist.counts
                self.fed = fed  # removed tasks are forgotten
            finally:
                if SCRAPE_SWITCH_INTERVAL is not None:
                    SWITCH_INTERVAL.release(id(token))
            return snap

    @staticmethod
    def _feed(
        histogram: Any, counts: dict[int, int], before: dict[int, int] | None, attributes: Any
    ) -> None:
        if before and any(counts.get(k, 0) < n for k, n in before.items()):
            before = None  # a new segment: the histogram was started afresh
        record = histogram.record
        for key, n in counts.items():
            grew = n - before.get(key, 0) if before else n
            if grew > 0:
                value = max(bucket_value(key), 0) / 1e9
                for _ in range(grew):
                    record(value, attributes)

    def current(self) -> Snapshot:
        snap = self.snap
        return self.refresh() if snap is None else snap


class _Producer:
    """The histograms as data points built from the snapshot (an SDK ``MetricProducer``)."""

    def __init__(self, feed: _Feed, scope: Any, point: Any) -> None:
        self.feed = feed
        self.scope = scope
        self.point = point  # the SDK's classes: HistogramDataPoint, Histogram, Metric, ...
        self.started: dict[object, int] = {}  # task -> when it was first seen (ns)
        self.bounds: dict[int, tuple[list[float], list[int]]] = {}  # by period

    def _bounds_of(self, period_ns: int) -> tuple[list[float], list[int]]:
        found = self.bounds.get(period_ns)
        if found is None:
            bounds = DEFAULT_BUCKETS_NS
            if period_ns > 0 and period_ns not in bounds:
                bounds = tuple(sorted((*bounds, period_ns)))
            if len(self.bounds) > 1024:
                self.bounds.clear()
            found = self.bounds[period_ns] = ([b / 1e9 for b in bounds], thresholds(bounds))
        return found

    def produce(self, timeout_millis: float = 10_000) -> Iterable[Any]:
        """One ``ScopeMetrics`` with the three histograms, from this collection's snapshot."""
        pt = self.point
        snap = self.feed.current()
        now = time.time_ns()
        started = {t.task: self.started.get(t.task, now) for t in snap.tasks}
        self.started = started  # removed tasks are forgotten; a re-added name is new
        metrics = []
        for name, doc, field in _HISTOGRAMS:
            points = []
            for t in snap.tasks:
                hist: HistSnapshot = getattr(t, field)
                explicit, keys_at = self._bounds_of(t.period_ns)
                running, n = cumulative(hist, keys_at)
                counts = [b - a for a, b in zip([0, *running], [*running, n], strict=True)]
                points.append(
                    pt.HistogramDataPoint(
                        attributes=_attributes(snap, t),
                        start_time_unix_nano=started[t.task],
                        time_unix_nano=now,
                        count=n,
                        sum=hist.total_ns / 1e9,
                        bucket_counts=counts,
                        explicit_bounds=explicit,
                        min=hist.min_ns / 1e9 if n else None,
                        max=hist.max_ns / 1e9 if n else None,
                    )
                )
            data = pt.Histogram(
                data_points=points, aggregation_temporality=pt.AggregationTemporality.CUMULATIVE
            )
            metrics.append(pt.Metric(name=name, description=doc, unit="s", data=data))
        return [pt.ScopeMetrics(scope=self.scope, metrics=metrics, schema_url="")]


def _readers_taking_producers(provider: Any) -> list[Any] | None:
    """The SDK provider's readers if every one takes a ``MetricProducer``; else ``None``."""
    readers = getattr(provider, "_metric_readers", None)
    if not readers:
        return None
    if not all(isinstance(getattr(r, "_metric_producers", None), tuple) for r in readers):
        return None
    return list(readers)


def _sdk_points() -> Any:
    import types

    from opentelemetry.sdk.metrics import export
    from opentelemetry.sdk.util.instrumentation import InstrumentationScope

    return types.SimpleNamespace(
        HistogramDataPoint=export.HistogramDataPoint,
        Histogram=export.Histogram,
        Metric=export.Metric,
        ScopeMetrics=export.ScopeMetrics,
        AggregationTemporality=export.AggregationTemporality,
        InstrumentationScope=InstrumentationScope,
    )


def instrument_otel(sched: Scheduler, *, meter_provider: Any = None) -> None:
    """Report ``sched``'s statistics as OpenTelemetry metrics (SPEC §11).

    Instruments (attributes ``scheduler``, ``task``, ``group``): observable
    counters ``gridtick.task.cycles`` (``{cycle}``), ``gridtick.task.skipped_slots``,
    ``gridtick.task.paused_slots`` (``{slot}``), ``gridtick.task.overruns``,
    ``gridtick.task.faults``, ``gridtick.loop.stalls`` and ``gridtick.host.stalls``
    (``scheduler`` only; the latter where wakes are split, not on uvloop);
    observable gauges ``gridtick.task.drift`` (``s/{cycle}``) and
    ``gridtick.task.period`` (``s``); for ``placement="one"`` tasks only (with
    ``Scheduler(replicas=...)``) the gauge ``gridtick.task.owner`` (1 or 0) and the
    counter ``gridtick.task.handover_slots`` (``{slot}``); histograms ``gridtick.task.lateness``,
    ``gridtick.task.jitter`` and ``gridtick.task.execution.duration`` (``s``,
    explicit bounds 1-2-5 from 1 µs to 1 s). With the SDK's ``MeterProvider``
    (1.46 on) the histograms come from a ``MetricProducer`` added to its readers,
    built from the snapshot (the task's period is a bound too); otherwise they are
    fed from the scheduler's own histograms at each collection, on the reader's
    thread (about one SDK ``record`` per run, never on the loop).

    Follows the live task set: a removed task is no longer observed, and a
    re-added name starts from zero (fed histograms keep the SDK's one stream per
    attribute set).

    Args:
        sched: the ``gridtick.Scheduler`` to instrument.
        meter_provider: default: the global one (``opentelemetry.metrics``).

    Raises:
        ImportError: OpenTelemetry is not installed.
        SignatureError: ``sched`` is not a ``gridtick.Scheduler``.
        ConfigurationError: ``sched`` is already instrumented on this provider.
    """
    metrics = _import_otel()
    if not isinstance(sched, Scheduler):
        raise SignatureError(
            f"`sched` must be a gridtick.Scheduler (got {type(sched).__name__}: {sched!r})"
        )
    provider = metrics.get_meter_provider() if meter_provider is None else meter_provider
    with _LOCK:
        providers = _INSTRUMENTED.setdefault(sched, [])
        if any(p is provider for p in providers):
            raise ConfigurationError(
                f"`sched` {sched.name!r} is already instrumented on this meter provider "
                f"({provider!r}); nothing was added"
            )
        from .. import __version__

        meter = provider.get_meter("gridtick.export", __version__)
        readers = _readers_taking_producers(provider)
        histograms = []
        if readers is None:  # no MetricProducer: histograms fed at collection
            histograms = [
                meter.create_histogram(
                    name,
                    unit="s",
                    description=doc,
                    explicit_bucket_boundaries_advisory=_BOUNDARIES_S,
                )
                for name, doc, _ in _HISTOGRAMS
            ]
        feed = _Feed(sched, histograms)
        if readers is not None:
            points = _sdk_points()
            scope = points.InstrumentationScope("gridtick.export", __version__)
            producer = _Producer(feed, scope, points)
            for reader in readers:  # private in the SDK: checked above, added once
                reader._metric_producers = (*reader._metric_producers, producer)

        def counter(field: str, refresh: bool) -> Any:
            def observe(options: Any) -> Iterable[Any]:
                snap = feed.refresh() if refresh else feed.current()
                return [
                    metrics.Observation(getattr(t, field), _attributes(snap, t))
                    for t in snap.tasks
                ]

            return observe

        def stalls(options: Any) -> Iterable[Any]:
            snap = feed.current()
            return [metrics.Observation(snap.loop_stalls, {"scheduler": snap.scheduler})]

        def host_stalls(options: Any) -> Iterable[Any]:
            snap = feed.current()
            if snap.host_stalls is None:  # wakes not split (uvloop): nothing to say
                return []
            return [metrics.Observation(snap.host_stalls, {"scheduler": snap.scheduler})]

        def gauge(field: str, scale: float) -> Any:
            def observe(options: Any) -> Iterable[Any]:
                snap = feed.current()
                return [
                    metrics.Observation(getattr(t, field) * scale, _attributes(snap, t))
                    for t in snap.tasks
                ]

            return observe

        # The first callback of a collection takes the snapshot (callbacks run in
        # the order their instruments were made); the others reuse it.
        for i, (name, unit, doc, field) in enumerate(_COUNTERS):
            meter.create_observable_counter(
                name, callbacks=[counter(field, refresh=i == 0)], unit=unit, description=doc
            )
        meter.create_observable_counter(
            "gridtick.loop.stalls",
            callbacks=[stalls],
            unit="{stall}",
            description="Master-timer wakes that found merged ticks.",
        )
        meter.create_observable_counter(
            "gridtick.host.stalls",
            callbacks=[host_stalls],
            unit="{stall}",
            description="Of the stalled wakes, those the host owed (its part at least half).",
        )
        meter.create_observable_gauge(
            "gridtick.task.drift",
            callbacks=[gauge("drift_ns_per_cycle", 1e-9)],
            unit="s/{cycle}",
            description="Least-squares slope of lateness over the run index.",
        )
        meter.create_observable_gauge(
            "gridtick.task.period",
            callbacks=[gauge("period_ns", 1e-9)],
            unit="s",
            description="Declared period (0 for an event task).",
        )
        _replica_instruments(meter, metrics, sched)
        providers.append(provider)
