"""``instrument_otel``: the scheduler's statistics as OpenTelemetry metrics.

OpenTelemetry has no asynchronous histogram, so the instruments are of two
kinds, and neither makes an SDK call on the loop thread:

* counters and gauges are **observable** instruments; their callbacks run on
  the metric reader's thread at each collection and report a snapshot of the
  scheduler (taken on its loop in slices, see ``_snapshot``);
* the three histograms are ordinary histograms, **fed at collection**: the
  first callback of a collection takes the snapshot and records, for every
  bucket of the scheduler's own histograms that grew since the previous
  collection, its representative value as many times as it grew. The cost is
  about one SDK ``record`` per run, paid on the reader's thread (measured in
  ``benchmarks/metrics_scrape.py``), never on the loop.

The histograms ask for explicit bucket boundaries in seconds (the SDK's
defaults are in milliseconds), 1-2-5 from 1 µs to 1 s, so that the SDK's
Prometheus exporter (which fails on exponential histograms) can serve them.
OpenTelemetry histograms drop negative values: an early start (negative
lateness) is recorded as 0.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Iterable
from typing import Any

from .._exceptions import ConfigurationError, SignatureError
from .._scheduler import Scheduler
from .._stats import _bucket_value
from .._thread import _SWITCH
from ._prometheus import DEFAULT_BUCKETS_NS, SCRAPE_SWITCH_INTERVAL
from ._snapshot import HistSnapshot, Snapshot, TaskSnapshot, take_snapshot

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
                _SWITCH.hold(id(token), SCRAPE_SWITCH_INTERVAL)
            try:
                snap = self.snap = take_snapshot(self.sched)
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
                    _SWITCH.release(id(token))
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
                value = max(_bucket_value(key), 0) / 1e9
                for _ in range(grew):
                    record(value, attributes)

    def current(self) -> Snapshot:
        snap = self.snap
        return self.refresh() if snap is None else snap


def instrument_otel(sched: Scheduler, *, meter_provider: Any = None) -> None:
    """Report ``sched``'s statistics as OpenTelemetry metrics (SPEC §11).

    Instruments (attributes ``scheduler``, ``task``, ``group``): observable
    counters ``gridtick.task.cycles`` (``{cycle}``), ``gridtick.task.skipped_slots``,
    ``gridtick.task.paused_slots`` (``{slot}``), ``gridtick.task.overruns``,
    ``gridtick.task.faults``, ``gridtick.loop.stalls`` (``scheduler`` only);
    observable gauges ``gridtick.task.drift`` (``s/{cycle}``) and
    ``gridtick.task.period`` (``s``); histograms ``gridtick.task.lateness``,
    ``gridtick.task.jitter`` and ``gridtick.task.execution.duration`` (``s``,
    explicit boundaries 1-2-5 from 1 µs to 1 s), fed from the scheduler's own
    histograms at each collection, on the reader's thread.

    Follows the live task set: a removed task is no longer observed; its
    histogram streams keep their last values (the SDK keeps a stream per
    attribute set), and a re-added name's counters start from zero.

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
        providers.append(provider)
