"""What ``gridtick audit`` prints and writes: the table, the JSON document, the plot.

The figures come from ``_auditreport`` and the checks from ``audit``; this module
only presents them (``rich`` for the table, ``json`` for ``--json``, matplotlib for
``--plot``). The JSON schema is in ``audit``'s docstring.
"""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from . import _fit, _logphase
from ._auditreport import TaskReport, Violation
from ._fit import Column
from ._logscan import Decimator, Partial
from ._units import UsageError

if TYPE_CHECKING:
    from .audit import _Options

__all__ = [
    "SCHEMA",
    "columns",
    "console",
    "document",
    "format_drift",
    "plot",
    "print_table",
    "stall_lines",
    "write_json",
]

SCHEMA = "gridtick.audit/1"


def format_drift(drift: float | None, fmt: str = "+,.1f") -> str:
    # round(...) or 0.0: a slope of -0.01 is shown as +0.0, not the confusing -0.0
    return "—" if drift is None else format(round(drift, 1) or 0.0, fmt)


def _us(ns: int | None) -> str:
    return "—" if ns is None else f"{ns / 1000:,.1f}"


def columns(reports: Sequence[TaskReport], failed: set[int]) -> list[Column]:
    """The table's columns, in the order shown, each ranked by how soon a reader needs it
    (``_fit``: the lowest ranks are what a narrow terminal shows)."""
    from rich.text import Text

    rows = list(reports)
    lat = [r.lateness for r in rows]

    def each(get: Any) -> list[Any]:
        return [get(r) for r in rows]

    def varies(get: Any) -> bool:
        return len({get(r) for r in rows}) > 1

    def p99(r: TaskReport) -> str:
        lat = r.lateness
        return "—" if lat is None else ("≤" * lat.p99_upper_bound) + _us(lat.p99_ns)

    def drift(r: TaskReport) -> str:
        text = format_drift(r.drift_ns_per_cycle)
        if r.drift_ns_per_cycle is not None and r.drift_ci_ns_per_cycle is not None:
            text += f" ± {format_drift(r.drift_ci_ns_per_cycle, ',.0f')}"
        return text

    def verdict(r: TaskReport) -> Any:
        style = {"bounded": "green", "drifting": "bold red"}.get(r.verdict, "")
        return Text(r.verdict, style=style)

    def slots(r: TaskReport) -> Any:
        shown = {"ok": "ok", "violated": "VIOLATED"}.get(r.accounting.status, "n/a")
        return Text(shown, style="bold red" if shown == "VIOLATED" else "")

    def name(i: int, r: TaskReport) -> Any:
        label = r.task + (f" #{r.instance}" if r.instance else "") + " (removed)" * r.removed
        # Text(), not str: names come from the log and must not be read as markup.
        return Text(label, style="bold red" if i in failed else "")

    def part(get: Any) -> list[str]:
        return [_us(None if r.lateness_split is None else get(r.lateness_split)) for r in rows]

    def bound(r: TaskReport) -> Any:
        if r.lateness_split is None:
            return "—"
        b = r.lateness_split.bound
        return Text(f"{b}-bound", style="bold yellow" if b == "loop" else "")

    def host(r: TaskReport) -> str:
        return r.host

    def pid(r: TaskReport) -> int:
        return r.pid

    def scheduler(r: TaskReport) -> str:
        return r.scheduler

    hosts = any(r.host for r in rows)  # a log before 0.2 has none: no host column
    runs = rerun(rows)
    cols = [
        Column("task", [name(i, r) for i, r in enumerate(rows)], "left", key=True),
        *(
            (Column("host", each(lambda r: Text(r.host or "—")), "left", 17, varies(host)),)
            if hosts
            else ()
        ),
        # What tells the rows apart is always shown; what all rows share can give way.
        Column("scheduler", each(lambda r: Text(r.scheduler)), "left", 18, varies(scheduler)),
        Column("pid", each(lambda r: str(r.pid)), rank=19, key=varies(pid)),
        *((Column("run", each(lambda r: str(r.run)), key=True),) if runs else ()),
        Column("mode", each(lambda r: Text(r.mode or "—")), "left", 16),
        Column("source", each(lambda r: r.source), "left", 15),
        Column("cycles", each(lambda r: "—" if r.cycles is None else f"{r.cycles:,}"), rank=5),
        Column("skipped", each(lambda r: f"{r.skipped:,}"), rank=4),
        Column("paused", each(lambda r: f"{r.paused_slots:,}"), rank=13),
        Column("segs", each(lambda r: str(r.segments)), rank=14),
        Column("overruns", each(lambda r: f"{r.overruns:,}"), rank=10),
        Column("faults", each(lambda r: f"{r.faults:,}"), rank=9),
        Column("p50", [_us(None if x is None else x.p50_ns) for x in lat], rank=6),
        Column("p99", each(p99), rank=1),
        Column("p99.9", [_us(None if x is None else x.p999_ns) for x in lat], rank=11),
        Column("max", [_us(None if x is None else x.max_ns) for x in lat], rank=7),
        Column("drift ± 95 %\nns/cyc", each(drift), rank=8),
        Column("verdict", each(verdict), "left", 2),
        Column("slots", each(slots), "left", 3),
        # of the lateness (not the host column of a fleet's logs)
        Column("host\npart", part(lambda s: s.host_mean_ns), rank=20),
        Column("loop\npart", part(lambda s: s.loop_mean_ns), rank=21),
        Column("disp\npart", part(lambda s: s.dispatch_mean_ns), rank=22),
        Column("late from", each(bound), "left", 12),
    ]
    return cols


def rerun(reports: Sequence[TaskReport]) -> bool:
    """Some scheduler ran more than once in one process: the reports say which run."""
    seen: dict[tuple[str, int, str], int] = {}
    return any(seen.setdefault((r.host, r.pid, r.scheduler), r.run) != r.run for r in reports)


def print_table(
    out: Any, reports: Sequence[TaskReport], failed: set[int], *, wide: bool = False
) -> None:
    """The audit's table on the console ``out``, fitted to its width (``_fit``)."""
    _fit.print_table(
        out, columns(reports, failed), wide=wide, title="gridtick audit (lateness in µs)"
    )


def _stopped(scanned: Partial, reports: Sequence[TaskReport]) -> list[tuple[Any, ...]]:
    """``(host, pid, scheduler, run, reason, loop_stalls, host_stalls)`` of each reported
    task's scheduler run that logged ``scheduler_stopped``, in key order."""
    procs = sorted({(r.host, r.pid, r.scheduler, r.run) for r in reports})
    return [(*proc, *scanned.stops[proc]) for proc in procs if proc in scanned.stops]


def stall_lines(scanned: Partial, reports: Sequence[TaskReport]) -> list[str]:
    """A line per scheduler whose wakes stalled, and whose the stalls were, if measured."""
    out = []
    runs = rerun(reports)
    for host, pid, scheduler, run, _reason, stalls, host_stalls in _stopped(scanned, reports):
        if not stalls:
            continue
        where = (
            f"pid {pid}" + (f", run {run}" if runs else "") + (f", host {host}" if host else "")
        )
        whose = (
            "not split into the host's and the loop's (uvloop, or a log before 0.2)"
            if host_stalls is None
            else f"{host_stalls} the host's, {stalls - host_stalls} the loop's"
        )
        out.append(f"stalls: scheduler {scheduler!r} ({where}): {stalls} wake(s), {whose}")
    return out


def _task_json(r: TaskReport, ok: bool, hosts: bool, runs: bool) -> dict[str, Any]:
    lat = r.lateness
    acc = r.accounting
    a = r.anomalies
    return {
        **({"host": r.host or None} if hosts else {}),
        "pid": r.pid,
        "scheduler": r.scheduler,
        **({"run": r.run} if runs else {}),
        "task": r.task,
        "instance": r.instance,
        "mode": r.mode,
        "period_ns": r.period_ns,
        "source": r.source,
        "cycles": r.cycles,
        "skipped": r.skipped,
        "paused_slots": r.paused_slots,
        "segments": r.segments,
        "removed": r.removed,
        "overruns": r.overruns,
        "faults": r.faults,
        "lateness_ns": None
        if lat is None
        else {
            "min": lat.min_ns,
            "mean": lat.mean_ns,
            "p50": lat.p50_ns,
            "p99": lat.p99_ns,
            "p999": lat.p999_ns,
            "max": lat.max_ns,
            "p99_upper_bound": lat.p99_upper_bound,
        },
        "drift_ns_per_cycle": r.drift_ns_per_cycle,
        "drift_ci_ns_per_cycle": r.drift_ci_ns_per_cycle,
        "drift_segment": r.drift_segment,
        "verdict": r.verdict,
        "slot_accounting": {
            "status": acc.status,
            "run": acc.run,
            "skipped": acc.skipped,
            "paused": acc.paused,
            "elapsed": acc.elapsed,
            "breaks": acc.breaks,
            "problem": acc.problem,
        },
        "anomaly_events": {
            "slot_skipped": a.slot_skipped,
            "task_overrun": a.task_overrun,
            "task_failed": a.task_failed,
            "last_error": a.last_error,
        },
        "lateness_split": None
        if r.lateness_split is None
        else {
            "cycles": r.lateness_split.cycles,
            "host_mean_ns": r.lateness_split.host_mean_ns,
            "loop_mean_ns": r.lateness_split.loop_mean_ns,
            "dispatch_mean_ns": r.lateness_split.dispatch_mean_ns,
            "bound": r.lateness_split.bound,
        },
        "ok": ok,
    }


def document(
    o: _Options,
    scanned: Partial,
    reports: Sequence[TaskReport],
    violations: Sequence[Violation],
    phase: list[_logphase.PhasePair] | None = None,
) -> dict[str, Any]:
    failed = {id(v.report) for v in violations}
    hosts = any(r.host for r in reports)  # "host" only in a document of logs that have it
    runs = rerun(reports)  # "run" only when a scheduler ran twice in one process
    doc: dict[str, Any] = {
        "schema": SCHEMA,
        "files": list(o.logs),
        "lines": scanned.lines,
        "events": scanned.events,
        "thresholds": {
            "max_drift_ns_per_cycle": o.max_drift,
            "max_p99_ns": o.max_p99_ns,
            "max_skipped": o.max_skipped,
            "max_faults": o.max_faults,
            "max_overruns": o.max_overruns,
            "max_loop_stalls": o.max_loop_stalls,
        },
        "tasks": [_task_json(r, id(r) not in failed, hosts, runs) for r in reports],
        "violations": [
            {
                **({"host": v.report.host or None} if hosts else {}),
                "pid": v.report.pid,
                "scheduler": v.report.scheduler,
                **({"run": v.report.run} if runs else {}),
                "task": v.report.task,
                "instance": v.report.instance,
                "check": v.check,
                "value": v.value,
                "limit": v.limit,
                "message": v.message,
            }
            for v in violations
        ],
        "schedulers": [
            {
                **({"host": host or None} if hosts else {}),
                "pid": pid,
                "scheduler": scheduler,
                **({"run": run} if runs else {}),
                "reason": reason,
                "loop_stalls": stalls,
                "host_stalls": host_stalls,
            }
            for host, pid, scheduler, run, reason, stalls, host_stalls in _stopped(
                scanned, reports
            )
        ],
        "ok": not violations,
        "exit_code": 1 if violations else 0,
    }
    if phase is not None:
        doc["phase"] = _logphase.to_json(phase)
    return doc


def plot(path: Path, scanned: Partial, reports: Sequence[TaskReport]) -> None:
    matplotlib: Any = importlib.import_module("matplotlib")
    matplotlib.use("Agg")  # files only: never open a window or need a display
    plt: Any = importlib.import_module("matplotlib.pyplot")
    fig, axes = plt.subplots(
        len(reports),
        1,
        figsize=(11, 2.6 * len(reports) + 0.6),
        squeeze=False,
        layout="constrained",
    )
    for ax, r in zip(axes[:, 0], reports, strict=True):
        key = r.key
        c, w = scanned.cycles.get(key), scanned.windows.get(key)
        if c is not None and c.plot is not None:
            xs, los, his = c.plot.series()
            ax.fill_between(xs, _to_us(los), _to_us(his), step="post", alpha=0.35, linewidth=0)
            ax.plot(xs, _to_us(his), drawstyle="steps-post", linewidth=0.7, label="max")
            ax.set_xlabel("cycle index (min..max per bucket)")
        elif w is not None and w.plot_max is not None and w.plot_p99 is not None:
            for series, label in ((w.plot_max, "window max"), (w.plot_p99, "window p99")):
                xs, _, his = Decimator.series(series)
                ax.plot(xs, _to_us(his), linewidth=0.8, label=label)
            ax.set_xlabel("cycle_window number")
        else:
            ax.text(0.5, 0.5, "no cycle or window data", ha="center", transform=ax.transAxes)
        ci = r.drift_ci_ns_per_cycle
        within = "" if ci is None else f" ± {format_drift(ci, ',.1f')}"
        ax.set_title(
            f"{r.label}: drift {format_drift(r.drift_ns_per_cycle)}{within} ns/cycle, {r.verdict}"
        )
        ax.set_ylabel("lateness (µs)")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=8)
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise UsageError(f"`--plot` cannot write {str(path)!r}: {exc.strerror}") from None
    finally:
        plt.close(fig)


def _to_us(values: Sequence[int]) -> list[float]:
    return [v / 1000 for v in values]


def write_json(target: str, doc: dict[str, Any]) -> None:
    text = json.dumps(doc, indent=2) + "\n"
    if target == "-":
        try:
            sys.stdout.write(text)
            sys.stdout.flush()
        except BrokenPipeError:  # the reader left: the verdict stands, like the table's
            _fit.drop_output(sys.stdout)
        return
    try:
        Path(target).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"`--json` cannot write {target!r}: {exc.strerror}") from None


def console(stream: IO[str]) -> Any:
    """A rich console as wide as the terminal, or 100 columns (or ``COLUMNS``) when piped."""
    return _fit.console(stream)
