"""The Prometheus metrics gridtick exports: names, help texts, text-format details.

What ``PrometheusCollector`` (``_prometheus``) fills at every scrape: the metric
families and their labels, the text format's headers and escaping, the default
bucket bounds and their check, and one task's line templates (``TaskLines``,
built once per task and period, filled with one ``%`` per histogram).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .._exceptions import ConfigurationError
from ._delta import SeriesState
from ._replicas import HANDOVER, OWNER
from ._snapshot import BoundKeys

__all__ = [
    "CONTENT_TYPE",
    "COUNTERS",
    "DEFAULT_BUCKETS_NS",
    "DRIFT",
    "HEADERS_B",
    "HEADERS_HOST_STALLS",
    "HEADERS_STALLS",
    "HISTOGRAMS",
    "HOST_STALLS",
    "LABELS",
    "PERIOD",
    "STALLS",
    "TaskLines",
    "check_buckets",
    "escape",
    "families",
    "task_lines",
]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
"""The media type of ``PrometheusCollector.render()``'s output."""

DEFAULT_BUCKETS_NS: tuple[int, ...] = (
    *(m * 10**e for e in range(3, 9) for m in (1, 2, 5)),
    1_000_000_000,
)
"""1-2-5 bounds from 1 µs to 1 s, in ns (the task's period is added to them)."""

LABELS = ("scheduler", "task", "group")

HISTOGRAMS = (
    (
        "gridtick_task_lateness_seconds",
        "Start of a run minus its grid point, seconds (signed: early runs fall in the first "
        "bucket).",
        "lateness",
    ),
    (
        "gridtick_task_jitter_seconds",
        "|actual period - declared period| of consecutive runs, seconds.",
        "jitter",
    ),
    (
        "gridtick_task_execution_duration_seconds",
        "Execution time of a run's body, seconds.",
        "exec_time",
    ),
)
COUNTERS = (
    ("gridtick_task_cycles", "Runs of the task (faulted runs included).", "cycles"),
    ("gridtick_task_skipped_slots", "Grid slots abandoned by skip-realigns.", "skipped_slots"),
    ("gridtick_task_paused_slots", "Grid slots missed while paused.", "paused_slots"),
    ("gridtick_task_overruns", "Runs longer than the period or budget.", "overruns"),
    ("gridtick_task_faults", "Runs whose body raised.", "faults"),
)
STALLS = ("gridtick_loop_stalls", "Master-timer wakes that found merged ticks.")
HOST_STALLS = (
    "gridtick_host_stalls",
    "Of the stalled wakes, those the host owed (its part at least half of the wake).",
)
DRIFT = (
    "gridtick_task_drift_seconds_per_cycle",
    "Least-squares slope of lateness over the run index, seconds per cycle.",
)
PERIOD = ("gridtick_task_period_seconds", "Declared period, seconds (0 for an event task).")

HEADERS = [
    *(f"# HELP {n} {d}\n# TYPE {n} histogram" for n, d, _ in HISTOGRAMS),
    *(f"# HELP {n} {d}\n# TYPE {n} counter" for n, d, _ in COUNTERS),
    *(f"# HELP {n} {d}\n# TYPE {n} gauge" for n, d in (DRIFT, PERIOD)),
]
HEADERS_STALLS = f"# HELP {STALLS[0]} {STALLS[1]}\n# TYPE {STALLS[0]} counter"
HEADERS_HOST_STALLS = f"# HELP {HOST_STALLS[0]} {HOST_STALLS[1]}\n# TYPE {HOST_STALLS[0]} counter"
HEADERS_B = [h.encode() for h in HEADERS]


def check_buckets(buckets: object) -> tuple[int, ...]:
    """Custom bounds (seconds) as strictly increasing positive ns; ConfigurationError if not."""
    rule = "must be a non-empty sequence of strictly increasing, finite, positive seconds"
    if isinstance(buckets, str | bytes) or not isinstance(buckets, Sequence):
        raise ConfigurationError(f"`buckets` {rule} (got {buckets!r})")
    if not buckets:
        raise ConfigurationError(f"`buckets` {rule} (got {buckets!r})")
    out: list[int] = []
    for b in buckets:
        if isinstance(b, bool) or not isinstance(b, int | float) or not math.isfinite(b):
            raise ConfigurationError(f"`buckets` {rule}; +Inf is always added (got {b!r})")
        ns = round(b * 1_000_000_000)
        if ns <= 0 or (out and ns <= out[-1]):
            raise ConfigurationError(
                f"`buckets` {rule}, at least 1 ns apart (got {list(buckets)!r})"
            )
        out.append(ns)
    return tuple(out)


def escape(value: str) -> str:
    """A label value in the text format: backslash, double quote and newline escaped."""
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


@dataclass(slots=True)
class TaskLines:
    """One task's text templates (label strings built once) and series: see ``render``."""

    period_ns: int
    segment: int
    keys_at: BoundKeys
    templates: list[bytes]  # per histogram: its lines, %d for every count and %r for the sum
    series: list[SeriesState]  # per histogram, in ``HISTOGRAMS`` order
    simple: list[bytes]  # counters, then the drift and period gauges: "name{labels} %d"
    labels: dict[str, str]  # for collect(): the task's labels, one dict for its samples
    le_labels: list[dict[str, str]]  # the same with each bucket's "le"


def families(core: Any) -> list[Any]:
    """Every metric family, without samples (``core``: ``prometheus_client.core``)."""
    hists = [core.HistogramMetricFamily(n, d, labels=LABELS) for n, d, _ in HISTOGRAMS]
    counters = [core.CounterMetricFamily(n, d, labels=LABELS) for n, d, _ in COUNTERS]
    gauges = [core.GaugeMetricFamily(n, d, labels=LABELS) for n, d in (DRIFT, PERIOD)]
    stalls = core.CounterMetricFamily(*STALLS, labels=("scheduler",))
    host_stalls = core.CounterMetricFamily(*HOST_STALLS, labels=("scheduler",))
    owner = core.GaugeMetricFamily(*OWNER, labels=LABELS)
    handover = core.CounterMetricFamily(*HANDOVER, labels=LABELS)
    return [*hists, *counters, *gauges, stalls, host_stalls, owner, handover]


def task_lines(
    scheduler: str,
    name: str,
    group: str,
    period_ns: int,
    segment: int,
    les: list[str],
    keys_at: BoundKeys,
) -> TaskLines:
    """One task's text templates and sample labels, for the bounds ``les``/``keys_at``."""
    labels = (
        f'scheduler="{escape(scheduler)}",task="{escape(name)}",group="{escape(group)}"'
    ).replace("%", "%%")
    templates = [
        "\n".join(
            [
                *(f'{metric}_bucket{{{labels},le="{le}"}} %d' for le in les),
                f"{metric}_count{{{labels}}} %d",
                f"{metric}_sum{{{labels}}} %r",
            ]
        ).encode()
        for metric, _, _ in HISTOGRAMS
    ]
    simple = [f"{metric}_total{{{labels}}} %d".encode() for metric, _, _ in COUNTERS]
    simple += [f"{metric}{{{labels}}} %r".encode() for metric in (DRIFT[0], PERIOD[0])]
    series = [SeriesState() for _ in HISTOGRAMS]
    plain = {"scheduler": scheduler, "task": name, "group": group}
    return TaskLines(
        period_ns,
        segment,
        keys_at,
        templates,
        series,
        simple,
        plain,
        [{**plain, "le": le} for le in les],
    )
