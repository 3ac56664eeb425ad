"""``PrometheusCollector``: a ``prometheus_client`` collector over the scheduler's histograms.

Nothing is recorded into ``prometheus_client`` per run: on each scrape the
collector takes a snapshot of the scheduler's own histograms (on its loop, in
slices: ``_snapshot``), and turns their buckets into cumulative Prometheus
buckets in the scraping thread. While a scrape runs, the interpreter's switch
interval is shortened (as ``run_in_thread`` does) so the loop thread gets the
interpreter lock back within ``SCRAPE_SWITCH_INTERVAL`` whenever it needs it,
instead of after the default 5 ms: rendering 100 tasks is pure Python and
would otherwise hold the lock for whole milliseconds at a time.

``render()`` makes the text itself; ``collect()`` (the registry path) makes
``prometheus_client`` samples from the same state, in lists whose iteration steps
aside for the grid (``GatedSamples``), with automatic garbage collection paused
until the registry's encoder is done with them (``_GcPause``).

The metric definitions and text templates are ``_prom_metrics``; serving
``render()`` (``start_http_server``, ``make_asgi_app``) is ``_prom_serve``.
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import threading
import weakref
from array import array
from collections.abc import Callable, Iterator, Sequence
from itertools import repeat
from typing import Any, ClassVar

from .._exceptions import ConfigurationError, SignatureError
from .._isolation._thread import SWITCH_INTERVAL
from .._scheduler import Scheduler
from ._delta import FIT as _FIT
from ._delta import SERIES as _SERIES
from ._delta import Capture, OutOfStep, capture
from ._prom_metrics import (
    CONTENT_TYPE,
    COUNTERS,
    DEFAULT_BUCKETS_NS,
    DRIFT,
    HEADERS_B,
    HEADERS_HOST_STALLS,
    HEADERS_STALLS,
    HISTOGRAMS,
    HOST_STALLS,
    PERIOD,
    STALLS,
    TaskLines,
    check_buckets,
    escape,
    families,
    task_lines,
)
from ._replicas import replica_samples, text_lines
from ._snapshot import (
    DEFAULT_TIMEOUT_S,
    BoundKeys,
    GridGate,
    Snapshot,
    take_snapshot,
    thresholds,
)

__all__ = [
    "CONTENT_TYPE",
    "DEFAULT_BUCKETS_NS",
    "GATE_EVERY",
    "SCRAPE_SWITCH_INTERVAL",
    "GatedSamples",
    "PrometheusCollector",
]

SCRAPE_SWITCH_INTERVAL: float | None = 200e-6
"""Seconds: the interpreter switch interval while a scrape runs (``None``: left alone)."""

GRID_GATE = True
"""Whether ``render()`` keeps its per-task work away from the grid's wakes (``GridGate``)."""

_IMPORT_HINT = "pip install 'gridtick[prometheus]'"

# registries a collector of ours was registered in: registry -> the collector
_REGISTERED: weakref.WeakKeyDictionary[Any, PrometheusCollector] = weakref.WeakKeyDictionary()
_REGISTER_LOCK = threading.Lock()


def _import_prometheus() -> Any:
    try:
        import prometheus_client.core as core
        from prometheus_client.utils import floatToGoString
    except ImportError as exc:
        raise ImportError(
            f"gridtick.export.PrometheusCollector needs prometheus_client: {_IMPORT_HINT}"
        ) from exc
    return core, floatToGoString


class _GcPause:
    """Automatic garbage collection paused while any ``collect()`` runs (refcounted).

    A registry scrape of 100 tasks keeps about 7 000 samples alive until its
    encoder is done with them: enough to set off young collections, whose survivors
    then set off a full one (measured: 54 ms, the interpreter lock held, the loop
    stopped with it). Paused, nothing is collected during the scrape, and the
    samples are freed by reference counting when it ends, so nothing is promoted.
    Paused with the threshold (``gc.set_threshold(0)``), not ``gc.disable()``, so
    a ``gc="idle"`` scheduler's own enabling and disabling are left alone.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holds = 0
        self._saved: tuple[int, ...] = ()

    def hold(self) -> None:
        with self._lock:
            if not self._holds:
                self._saved = gc.get_threshold()
                gc.set_threshold(0, *self._saved[1:])
            self._holds += 1

    def release(self) -> None:
        with self._lock:
            self._holds -= 1
            if not self._holds and gc.get_threshold()[0] == 0:  # not changed meanwhile
                gc.set_threshold(*self._saved)


_GC_PAUSE = _GcPause()

GC_PAUSE = True
"""Whether ``collect()`` pauses automatic garbage collection while it runs (``_GcPause``)."""

GATE_EVERY = 4
"""``collect()``'s samples: how many the registry's encoder formats between two looks at
the grid (``GridGate``); prometheus_client takes 10-25 µs a sample."""


def _no_gate() -> None:
    """No grid to keep clear of (a snapshot taken at once)."""


class GatedSamples(list[Any]):
    """A family's samples whose iteration calls ``gate`` every ``GATE_EVERY`` of them.

    A list (equality, ``len``, indexing and copies are a list's), so every consumer
    of ``Metric.samples`` works; only ``for s in samples`` steps aside for the grid.
    """

    __slots__ = ("_gate",)

    def __init__(self, samples: list[Any], gate: Callable[[], None]) -> None:
        super().__init__(samples)
        self._gate = gate

    def __iter__(self) -> Iterator[Any]:
        gate, every = self._gate, GATE_EVERY
        for i, s in enumerate(super().__iter__()):
            if not i % every:
                gate()
            yield s


class PrometheusCollector:
    """A ``prometheus_client`` collector of one scheduler's statistics (SPEC §11).

    Register it (``collector.register()`` or ``REGISTRY.register(collector)``)
    and serve the registry as usual (``prometheus_client.start_http_server``):
    every scrape builds the metrics from the scheduler's own histograms, and
    follows the live task set (a removed task's series disappear; a re-added
    name starts from zero, which Prometheus reads as a counter reset).

    Args:
        sched: the ``gridtick.Scheduler`` to export (running or not).
        buckets: histogram bounds in seconds, strictly increasing and positive;
            default: 1-2-5 from 1 µs to 1 s. Each task's period is always added
            as a bound, and ``+Inf`` ends every histogram.

    Metrics (labels ``scheduler``, ``task``, ``group``; ``gridtick_loop_stalls_total`` and
    ``gridtick_host_stalls_total`` have ``scheduler`` only): histograms
    ``gridtick_task_lateness_seconds``,
    ``gridtick_task_jitter_seconds``, ``gridtick_task_execution_duration_seconds``;
    counters ``gridtick_task_cycles_total``, ``gridtick_task_skipped_slots_total``,
    ``gridtick_task_paused_slots_total``, ``gridtick_task_overruns_total``,
    ``gridtick_task_faults_total``, ``gridtick_loop_stalls_total``,
    ``gridtick_host_stalls_total`` (the stalls the host owed; no sample where wakes
    are not split, as on uvloop); gauges
    ``gridtick_task_drift_seconds_per_cycle``, ``gridtick_task_period_seconds``.
    With ``Scheduler(replicas=...)``, for each ``placement="one"`` task only: the gauge
    ``gridtick_task_owner`` (1 while this replica owns it, else 0) and the counter
    ``gridtick_task_handover_slots_total`` (``TaskStats.owner``, ``handover_slots``).

    Bucket bounds are resolved to the scheduler's histogram resolution: a
    value is counted under a bound when its bucket's midpoint is at or below it
    (within 0.39 % of the bound).

    Raises:
        ImportError: ``prometheus_client`` is not installed.
        SignatureError: ``sched`` is not a ``gridtick.Scheduler``.
        ConfigurationError: ``buckets`` are not increasing positive seconds.
    """

    CONTENT_TYPE: ClassVar[str] = CONTENT_TYPE
    """The media type of ``render()``'s output (text format 0.0.4, UTF-8)."""

    def __init__(self, sched: Scheduler, *, buckets: Sequence[float] | None = None) -> None:
        self._core, self._go = _import_prometheus()
        if not isinstance(sched, Scheduler):
            raise SignatureError(
                f"`sched` must be a gridtick.Scheduler (got {type(sched).__name__}: {sched!r})"
            )
        self._bounds = DEFAULT_BUCKETS_NS if buckets is None else check_buckets(buckets)
        self._sched = sched
        self._per_period: dict[int, tuple[list[str], BoundKeys]] = {}
        self._lines: dict[object, TaskLines] = {}  # by task (identity), for render()
        self._memory: dict[object, list[list[Any]]] = {}  # the loop's side of render()
        self._render_lock = threading.Lock()
        self.timeout = DEFAULT_TIMEOUT_S
        """Seconds a scrape waits for the scheduler's loop to take its snapshot."""
        self.last_snapshot: Snapshot | None = None
        """The latest scrape's snapshot: its ``slices``, ``longest_slice_ns`` (the
        longest time it held the loop) and ``total_ns`` (``render()`` keeps no tasks in
        it: its per-task records are deltas)."""
        self._prepare()

    def _prepare(self) -> None:
        """The templates of the tasks there are now: built here, usually before the grid
        runs, rather than in the first scrape (a burst of long-lived objects there would
        set off a garbage collection while the grid runs)."""
        with self._render_lock:
            for task in list(self._sched._tasks.by_name.values()):
                tel = task.telemetry
                self._lines_of((task, task.name, task.group.name, tel.period_ns, tel.segment))

    def __repr__(self) -> str:
        return f"<PrometheusCollector scheduler={self._sched.name!r}>"

    @property
    def scheduler(self) -> Scheduler:
        """The scheduler this collector exports."""
        return self._sched

    def register(self, registry: Any = None) -> PrometheusCollector:
        """Register in ``registry`` (default: ``prometheus_client.REGISTRY``); returns self.

        ``ConfigurationError`` (nothing registered) if this registry already holds
        a gridtick collector: the metric names are the same for every scheduler.
        """
        if registry is None:
            registry = self._core.REGISTRY
        with _REGISTER_LOCK:
            held = _REGISTERED.get(registry)
            # unregistered behind our back (``registry.unregister``): the place is free
            if held is not None and held not in getattr(registry, "_collector_to_names", {held}):
                held = None
            if held is not None:
                which = "this collector" if held is self else repr(held)
                raise ConfigurationError(
                    f"`registry` already holds {which}; a registry takes one gridtick "
                    f"collector (use a registry per scheduler)"
                )
            try:
                registry.register(self)
            except ValueError as exc:  # its own duplicate check: the names are taken
                raise ConfigurationError(
                    f"`registry` already has metrics of these names ({exc}); nothing registered"
                ) from None
            _REGISTERED[registry] = self
        return self

    def unregister(self, registry: Any = None) -> None:
        """Undo ``register`` (the registry's own ``unregister`` plus our bookkeeping)."""
        if registry is None:
            registry = self._core.REGISTRY
        with _REGISTER_LOCK:
            registry.unregister(self)
            if _REGISTERED.get(registry) is self:
                del _REGISTERED[registry]

    def _families(self) -> list[Any]:
        return families(self._core)

    def describe(self) -> list[Any]:
        """The metric families without samples (for the registry's name check; cheap)."""
        return self._families()

    def _bounds_of(self, period_ns: int) -> tuple[list[str], BoundKeys]:
        found = self._per_period.get(period_ns)
        if found is None:
            bounds = self._bounds
            if period_ns > 0 and period_ns not in bounds:
                bounds = tuple(sorted((*bounds, period_ns)))
            les = [self._go(b / 1e9) for b in bounds]
            les.append("+Inf")
            if len(self._per_period) > 1024:
                self._per_period.clear()
            found = self._per_period[period_ns] = (les, thresholds(bounds))
        return found

    def render(self) -> bytes:
        """The metrics now in the Prometheus text format (0.0.4), rendered cheaply.

        The same samples as ``generate_latest`` over a registry holding this
        collector (``_created`` series aside), at a fraction of the cost: the
        loop's part is a copy of what changed since the last scrape (``_delta``),
        each task's lines are a template built once (filled with one ``%`` per
        histogram), and the cumulative counts are brought up to date with the
        new values in the calling thread, which steps aside before the grid's
        wakes (``GridGate``). Call it off the event loop (a thread,
        ``run_in_executor``); serve it with ``CONTENT_TYPE``.
        """
        token = object()
        if SCRAPE_SWITCH_INTERVAL is not None:
            SWITCH_INTERVAL.hold(id(token), SCRAPE_SWITCH_INTERVAL)
        try:
            with self._render_lock:  # concurrent scrapes share the state
                try:
                    return self._render_delta()
                except OutOfStep:  # a capture was missed: everything afresh
                    self._forget()
                    return self._render_delta()
                except BaseException:
                    self._forget()
                    raise
        finally:
            if SCRAPE_SWITCH_INTERVAL is not None:
                SWITCH_INTERVAL.release(id(token))

    def _forget(self) -> None:
        self._memory = {}  # a new object: a late slice of a given-up capture writes the old
        self._lines.clear()

    def _render_delta(self) -> bytes:
        return self._text(*self._capture())

    def _lines_of(self, c: Capture) -> TaskLines:
        """One task's templates, built on its first scrape (and again when re-timed)."""
        task, name, group, period_ns, segment = c[:5]
        found = self._lines.get(task)
        if found is None or found.period_ns != period_ns or found.segment != segment:
            les, keys_at = self._bounds_of(period_ns)
            found = self._lines[task] = task_lines(
                self._sched.name, name, group, period_ns, segment, les, keys_at
            )
        return found

    def _text(self, snap: Snapshot, captures: list[Capture], buf: array[int]) -> bytes:
        hist_chunks: list[list[bytes]] = [[], [], []]
        simple_values: list[list[Any]] = [[] for _ in range(len(COUNTERS) + 2)]
        simple_lines: list[list[bytes]] = [[] for _ in range(len(COUNTERS) + 2)]
        gate = GridGate(self._sched) if GRID_GATE and snap.slices else None
        ends = [c[i + 2] for c in captures for i in _SERIES][1:]
        ends.append(len(buf))
        k = 0
        for c in captures:
            if gate is not None:
                gate()
            tl = self._lines_of(c)
            keys_at = tl.keys_at
            lateness = tl.series[0]
            lateness.refit(c[_FIT], c[_SERIES[0]] is not None)
            for chunks, s, template, i in zip(
                hist_chunks, tl.series, tl.templates, _SERIES, strict=True
            ):
                start, stop = c[i + 2], ends[k]
                k += 1
                tail = buf[start:stop] if stop > start else None
                running, n, total = s.apply(c[i], c[i + 1], tail, c[i + 3], keys_at)
                chunks.append(template % (*running, n, n, total / 1e9))
            assert lateness.fit is not None
            values = [*c[5:10], lateness.fit.slope() / 1e9, c[3] / 1e9]
            for lines, values_of, line, value in zip(
                simple_lines, simple_values, tl.simple, values, strict=True
            ):
                lines.append(line)
                values_of.append(value)
        out: list[bytes] = []
        for header, chunks in zip(HEADERS_B, hist_chunks, strict=False):
            out.append(header)
            out.extend(chunks)
        for header, lines, values_of in zip(
            HEADERS_B[3:], simple_lines, simple_values, strict=True
        ):
            out.append(header)
            if lines:  # one % per family
                out.append(b"\n".join(lines) % tuple(values_of))
        name, _ = STALLS
        out.append(HEADERS_STALLS.encode())
        label = escape(snap.scheduler)
        out.append(f'{name}_total{{scheduler="{label}"}} {snap.loop_stalls}'.encode())
        out.append(HEADERS_HOST_STALLS.encode())
        if snap.host_stalls is not None:  # no sample where wakes are not split
            name, _ = HOST_STALLS
            out.append(f'{name}_total{{scheduler="{label}"}} {snap.host_stalls}'.encode())
        out += text_lines(snap.scheduler, replica_samples(self._sched))
        out.append(b"")
        return b"\n".join(out)

    def collect(self) -> Iterator[Any]:
        """The metrics now, for a ``prometheus_client`` registry, as gently as ``render()``.

        The loop's part is ``render()``'s (a copy of what changed since the last
        scrape, shared with it). The families' samples are made in this thread, a
        task at a time, and handed out through lists whose iteration steps aside
        before the grid's wakes (``GridGate``) every few samples: the registry's
        encoder formats them in Python while it iterates, which would otherwise
        hold the interpreter lock for whole milliseconds while a tick is due.
        Automatic garbage collection is paused until the generator ends
        (``_GcPause``): thousands of live samples would otherwise set off
        collections that stop every thread.
        """
        token = object()
        if SCRAPE_SWITCH_INTERVAL is not None:
            SWITCH_INTERVAL.hold(id(token), SCRAPE_SWITCH_INTERVAL)
        paused = GC_PAUSE
        if paused:
            _GC_PAUSE.hold()
        try:
            with self._render_lock:
                try:
                    families = self._collect_delta()
                except OutOfStep:
                    self._forget()
                    families = self._collect_delta()
                except BaseException:
                    self._forget()
                    raise
            yield from families
            del families  # the samples freed here, before collection resumes
        finally:
            if paused:
                _GC_PAUSE.release()
            if SCRAPE_SWITCH_INTERVAL is not None:
                SWITCH_INTERVAL.release(id(token))

    def _capture(self) -> tuple[Snapshot, list[Capture], array[int]]:
        """The loop's part of a scrape (``_delta.capture`` of each task, in slices)."""
        buf: array[int] = array("q")
        take = functools.partial(capture, self._memory, buf)
        snap = take_snapshot(self._sched, timeout=self.timeout, capture=take)
        captures = snap.extra
        self.last_snapshot = dataclasses.replace(snap, extra=[])
        live = {c[0] for c in captures}
        for gone in [k for k in self._memory if k not in live]:
            del self._memory[gone]  # removed tasks: forgotten on both sides
        for gone in [k for k in self._lines if k not in live]:
            del self._lines[gone]
        return snap, captures, buf

    def _collect_delta(self) -> list[Any]:
        snap, captures, buf = self._capture()
        gate: Callable[[], None] = GridGate(self._sched) if GRID_GATE and snap.slices else _no_gate
        sample = self._core.Sample
        families = self._families()
        hists, counters = families[0:3], families[3:8]
        drift, period, stalls, host_stalls = families[8:12]
        hist_samples: list[list[Any]] = [[], [], []]
        simple_samples: list[list[Any]] = [[] for _ in range(len(COUNTERS) + 2)]
        simple_names = [f"{n}_total" for n, _, _ in COUNTERS] + [DRIFT[0], PERIOD[0]]
        ends = [c[i + 2] for c in captures for i in _SERIES][1:]
        ends.append(len(buf))
        k = 0
        for c in captures:
            gate()
            tl = self._lines_of(c)
            keys_at, labels, les = tl.keys_at, tl.labels, tl.le_labels
            lateness = tl.series[0]
            lateness.refit(c[_FIT], c[_SERIES[0]] is not None)
            for out, s, (name, _, _), i in zip(
                hist_samples, tl.series, HISTOGRAMS, _SERIES, strict=True
            ):
                start, stop = c[i + 2], ends[k]
                k += 1
                tail = buf[start:stop] if stop > start else None
                running, n, total = s.apply(c[i], c[i + 1], tail, c[i + 3], keys_at)
                bucket = f"{name}_bucket"
                out.extend(map(sample, repeat(bucket), les, (*running, n)))
                out.append(sample(f"{name}_count", labels, n))
                out.append(sample(f"{name}_sum", labels, total / 1e9))
            assert lateness.fit is not None
            values = [*c[5:10], lateness.fit.slope() / 1e9, c[3] / 1e9]
            for out, name, value in zip(simple_samples, simple_names, values, strict=True):
                out.append(sample(name, labels, value))
        for family, got in zip(
            [*hists, *counters, drift, period], [*hist_samples, *simple_samples], strict=True
        ):
            family.samples = GatedSamples(got, gate)
        stalls.add_metric([snap.scheduler], snap.loop_stalls)
        if snap.host_stalls is not None:
            host_stalls.add_metric([snap.scheduler], snap.host_stalls)
        owner, handover = families[12:14]
        for r in replica_samples(self._sched):
            owner.add_metric([snap.scheduler, r.task, r.group], r.owner)
            handover.add_metric([snap.scheduler, r.task, r.group], r.handover_slots)
        return families
