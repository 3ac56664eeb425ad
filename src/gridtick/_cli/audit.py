"""``gridtick audit LOG [LOG...]``: check the timing gridtick schedulers logged, as a CI gate.

Reads structlog JSON lines (plain or gzip, several files and processes merged,
in the order given) and reports per task instance ``(host, pid, scheduler, task,
instance)`` (a name added again after its ``task_removed`` is a new instance;
``host`` is ``""`` in logs before 0.2; a ``scheduler_started`` seen twice for one
``(host, pid, scheduler)`` is refused, exit 2):
cycles, skipped and paused slots, lattice segments, overruns, faults, lateness
(p50/p99/p99.9/max), the drift slope with the half-width of its 95 % interval and
a verdict, and whether every grid slot of each segment is accounted for. The
precise source is the task's per-cycle ``cycle`` events; without them its
``cycle_window`` summaries (p99 is then the max of the windows' p99, an upper
bound, and a segment's drift its last window's cumulative slope and interval).
Drift is per segment (a re-time starts a new lattice), the deciding segment's is
reported. A task drifts only when the whole interval lies beyond ``--max-drift``;
too few cycles for an interval is ``n/a``, never drifting. Line rules:
``_logschema``; continuity: ``_logacc``; figures: ``_auditreport``; the interval:
``gridtick._drift``.

Exit status: 0 every task within the thresholds; 1 a threshold exceeded, a
task drifting or its slot accounting violated (each printed: task, check, value
vs limit); 2 unreadable input (one line naming the file and line), no gridtick
event at all, or a bad flag.

Thresholds: ``--max-drift`` (ns/cycle, default 1000: 0.1 % of a 1 ms period;
GRID measures ~0 and the relative-timer LEGACY loop ~150 000 on asyncio; a task
is drifting when ``|drift| - drift_ci > max``),
``--max-p99`` (a duration: 250us, 1ms), ``--max-skipped``, ``--max-faults``,
``--max-overruns`` (counts per task; unset = not checked).

``--json FILE`` (``-`` = stdout, the table then goes to stderr) writes::

    {"schema": "gridtick.audit/1",
     "files": [str], "lines": int, "events": int,
     "thresholds": {"max_drift_ns_per_cycle": float, "max_p99_ns": int|null,
                    "max_skipped": int|null, "max_faults": int|null, "max_overruns": int|null},
     "tasks": [{"host": str|null, "pid": int, "scheduler": str, "task": str, "instance": int,
                "mode": "grid"|"legacy"|null, "period_ns": int|null,
                "source": "cycles"|"windows"|"anomalies"|"lifecycle",
                "cycles": int|null, "skipped": int, "paused_slots": int,
                "segments": int, "removed": bool, "overruns": int, "faults": int,
                "lateness_ns": {"min": int, "mean": int, "p50": int|null, "p99": int,
                                "p999": int|null, "max": int, "p99_upper_bound": bool} | null,
                "drift_ns_per_cycle": float|null, "drift_ci_ns_per_cycle": float|null,
                "drift_segment": int|null, "verdict": "bounded"|"drifting"|"n/a",
                "slot_accounting": {"status": "ok"|"violated"|"n/a", "run": int|null,
                                    "skipped": int|null, "paused": int|null,
                                    "elapsed": int|null, "breaks": int, "problem": str|null},
                "anomaly_events": {"slot_skipped": int, "task_overrun": int,
                                   "task_failed": int, "last_error": str|null},
                "lateness_split": {"cycles": int, "host_mean_ns": int,
                                   "loop_mean_ns": int, "dispatch_mean_ns": int,
                                   "bound": "host"|"loop"|"dispatch"} | null,
                "ok": bool}],
     "violations": [{"host": str|null, "pid": int, "scheduler": str, "task": str,
                     "instance": int,
                     "check": "max_drift"|"max_p99"|"max_skipped"|"max_faults"|
                              "max_overruns"|"slot_accounting",
                     "value": int|float, "limit": int|float, "message": str}],
     "ok": bool, "exit_code": 0|1,
     "phase": [{"task": str, "period_ns": int, "timebase": str,
                "a": {"host": str|null, "pid": int, "scheduler": str}, "b": {...},
                "slots": int, "offset_ns": int|null,
                "abs_ns": {"p50": int|null, "p99": int|null, "max": int|null}}]}

``host`` only when the logs carry it; ``phase`` only with ``--phase`` (``_logphase``).

``lateness_split`` (from ``cycle_window``, where the scheduler measured its wakes:
asyncio, not uvloop) says how much of the mean lateness was the host's wake latency,
callbacks of the loop ahead of the tick, and the dispatch pass; the table shows the
three means and the largest as ``host-bound``, ``loop-bound`` or ``dispatch-bound``.

All ``*_ns`` are integer nanoseconds. With source ``anomalies`` (only
``slot_skipped``/``task_overrun``/``task_failed`` seen) the counts are lower
bounds from those throttled events; with ``lifecycle`` (only live-set events
seen) they are ``task_removed``'s final totals, if any.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from . import _logphase
from ._auditreport import (
    Accounting,
    AnomalyEvents,
    Lateness,
    TaskReport,
    Violation,
)
from ._auditreport import reports as _reports
from ._logpart import clash_message
from ._logscan import Decimator, LogInputError, Partial, default_jobs, scan
from ._units import UsageError, format_ns, parse_duration_ns, parse_positive_int

__all__ = [
    "Accounting",
    "AnomalyEvents",
    "Lateness",
    "TaskReport",
    "Violation",
    "add_arguments",
    "run",
]

SCHEMA = "gridtick.audit/1"
DEFAULT_MAX_DRIFT = 1000.0
"""ns/cycle: 1 µs per cycle is a 1 ms loop a whole period behind after 1000 cycles."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare ``gridtick audit``'s flags (values are validated by ``run``)."""
    parser.description = (
        "Audit structlog JSON-lines logs of gridtick schedulers: per task cycles, skipped "
        "slots, overruns, faults, lateness percentiles, drift and slot accounting. "
        "Exit 0 = within the thresholds, 1 = violated, 2 = unreadable input."
    )
    parser.add_argument("logs", nargs="+", metavar="LOG", help="log files (plain or .gz)")
    parser.add_argument(
        "--task",
        action="append",
        metavar="NAME",
        help="audit only tasks with this name (repeatable)",
    )
    parser.add_argument(
        "--max-drift",
        metavar="NS_PER_CYCLE",
        default=None,
        help=(
            "drifting when the whole 95 %% interval of the slope of lateness lies beyond "
            f"this (default {DEFAULT_MAX_DRIFT:g} ns/cycle)"
        ),
    )
    parser.add_argument("--max-p99", metavar="DURATION", help="p99 lateness limit, e.g. 250us")
    parser.add_argument("--max-skipped", metavar="N", help="skipped slots allowed per task")
    parser.add_argument("--max-faults", metavar="N", help="faulted cycles allowed per task")
    parser.add_argument("--max-overruns", metavar="N", help="overruns allowed per task")
    parser.add_argument("--json", metavar="FILE", help="write the report as JSON (- = stdout)")
    parser.add_argument(
        "--plot", metavar="FILE.png", help="draw lateness per task (needs matplotlib)"
    )
    parser.add_argument(
        "--phase",
        action="store_true",
        help=(
            "also report how far apart processes start the same slot of a task (same name "
            "and period, on a realtime timebase or on one host), from the cycle events"
        ),
    )
    parser.add_argument(
        "--jobs",
        metavar="N",
        help="worker processes for big plain files (default: the CPUs available)",
    )


# --- the report -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class _Options:
    logs: tuple[str, ...]
    tasks: frozenset[str] | None
    max_drift: float
    max_p99_ns: int | None
    max_skipped: int | None
    max_faults: int | None
    max_overruns: int | None
    json_path: str | None
    plot_path: Path | None
    jobs: int
    phase: bool


def _violations(reports: Sequence[TaskReport], o: _Options) -> list[Violation]:
    out: list[Violation] = []
    for r in reports:
        if r.verdict == "drifting" and r.drift_ns_per_cycle is not None:
            ci = r.drift_ci_ns_per_cycle
            within = "" if ci is None else f" ± {_drift(ci, '.1f')}"
            whole = "" if ci is None else ", the whole 95 % interval"
            out.append(
                Violation(
                    r,
                    "max_drift",
                    r.drift_ns_per_cycle,
                    o.max_drift,
                    f"drift {_drift(r.drift_ns_per_cycle, '+.1f')}{within} ns/cycle exceeds "
                    f"--max-drift {o.max_drift:g} ns/cycle{whole}",
                )
            )
        if o.max_p99_ns is not None and r.lateness is not None:
            p99 = r.lateness.p99_ns
            if p99 > o.max_p99_ns:
                bound = " (upper bound: max of the cycle_window p99s)" * r.lateness.p99_upper_bound
                out.append(
                    Violation(
                        r,
                        "max_p99",
                        p99,
                        o.max_p99_ns,
                        f"p99 lateness {format_ns(p99)}{bound} exceeds --max-p99 "
                        f"{format_ns(o.max_p99_ns)}",
                    )
                )
        for check, value, limit, what in (
            ("max_skipped", r.skipped, o.max_skipped, "skipped slots"),
            ("max_faults", r.faults, o.max_faults, "faulted cycles"),
            ("max_overruns", r.overruns, o.max_overruns, "overruns"),
        ):
            if limit is not None and value > limit:
                flag = "--" + check.replace("_", "-")
                out.append(
                    Violation(r, check, value, limit, f"{value} {what} exceeds {flag} {limit}")
                )
        acc = r.accounting
        if acc.status == "violated":
            text = "slot accounting violated"
            accounted = (acc.run or 0) + (acc.skipped or 0) + (acc.paused or 0)
            if acc.run is not None and acc.skipped is not None and acc.elapsed is not None:
                paused = f" + paused {acc.paused}" if acc.paused else ""
                text += (
                    f": run {acc.run} + skipped {acc.skipped}{paused} = {accounted}, "
                    f"elapsed {acc.elapsed} slots"
                )
            if acc.problem is not None:
                text += f"; {acc.breaks} break(s), the first at {acc.problem}"
            out.append(Violation(r, "slot_accounting", accounted, acc.elapsed or 0, text))
    return out


# --- options --------------------------------------------------------------------------------


def _count(text: str | None, flag: str) -> int | None:
    return None if text is None else parse_positive_int(text, flag=flag, minimum=0)


def _output(text: str, flag: str) -> Path:
    path = Path(text)
    if not path.parent.is_dir():
        raise UsageError(f"`{flag}` must be in an existing directory (got {text!r})")
    if path.is_dir():
        raise UsageError(f"`{flag}` must be a file, not a directory (got {text!r})")
    return path


def _options(args: argparse.Namespace) -> _Options:
    max_drift = DEFAULT_MAX_DRIFT
    if args.max_drift is not None:
        try:
            max_drift = float(args.max_drift)
        except ValueError:
            max_drift = math.nan
        if not (math.isfinite(max_drift) and max_drift >= 0):
            raise UsageError(
                f"`--max-drift` must be a finite number of ns/cycle >= 0 (got {args.max_drift!r})"
            )
    max_p99 = None
    if args.max_p99 is not None:
        max_p99 = parse_duration_ns(args.max_p99, flag="--max-p99")
    if args.json is not None and args.json != "-":
        _output(args.json, "--json")
    plot = None
    if args.plot is not None:
        plot = _output(args.plot, "--plot")
        try:
            importlib.import_module("matplotlib")
        except ImportError:
            raise UsageError(
                "`--plot` needs matplotlib, which is not installed: pip install 'gridtick[plot]'"
            ) from None
    jobs = default_jobs()
    if args.jobs is not None:
        jobs = parse_positive_int(args.jobs, flag="--jobs", minimum=1)
    logs = tuple(args.logs)
    seen: dict[str, str] = {}
    for log in logs:
        real = os.path.realpath(log)
        if real in seen:  # read twice, every task would look discontinuous
            raise UsageError(f"LOG {log!r} is the same file as {seen[real]!r}")
        seen[real] = log
    return _Options(
        logs=logs,
        tasks=None if not args.task else frozenset(args.task),
        max_drift=max_drift,
        max_p99_ns=max_p99,
        max_skipped=_count(args.max_skipped, "--max-skipped"),
        max_faults=_count(args.max_faults, "--max-faults"),
        max_overruns=_count(args.max_overruns, "--max-overruns"),
        json_path=args.json,
        plot_path=plot,
        jobs=jobs,
        phase=bool(args.phase),
    )


# --- output ---------------------------------------------------------------------------------


def _drift(drift: float | None, fmt: str = "+,.1f") -> str:
    # round(...) or 0.0: a slope of -0.01 is shown as +0.0, not the confusing -0.0
    return "—" if drift is None else format(round(drift, 1) or 0.0, fmt)


def _us(ns: int | None) -> str:
    return "—" if ns is None else f"{ns / 1000:,.1f}"


def _table(reports: Sequence[TaskReport], failed: set[int]) -> Any:
    from rich.table import Table
    from rich.text import Text

    hosts = any(r.host for r in reports)  # a log before 0.2 has none: its table is as it was
    table = Table(title="gridtick audit (lateness in µs)", title_justify="left")
    for name, justify in (
        ("task", "left"),
        *((("host", "left"),) if hosts else ()),
        ("scheduler", "left"),
        ("pid", "right"),
        ("mode", "left"),
        ("source", "left"),
        ("cycles", "right"),
        ("skipped", "right"),
        ("paused", "right"),
        ("segs", "right"),
        ("overruns", "right"),
        ("faults", "right"),
        ("p50", "right"),
        ("p99", "right"),
        ("p99.9", "right"),
        ("max", "right"),
        ("drift ± 95 % ns/cyc", "right"),
        ("verdict", "left"),
        ("slots", "left"),
        ("host part", "right"),  # of the lateness (not the host column of a fleet's logs)
        ("loop part", "right"),
        ("disp part", "right"),
        ("late from", "left"),
    ):
        table.add_column(name, justify=justify)  # type: ignore[arg-type,unused-ignore]
    for i, r in enumerate(reports):
        lat = r.lateness
        p99 = "—" if lat is None else ("≤" * lat.p99_upper_bound) + _us(lat.p99_ns)
        drift = _drift(r.drift_ns_per_cycle)
        if r.drift_ns_per_cycle is not None and r.drift_ci_ns_per_cycle is not None:
            drift += f" ± {_drift(r.drift_ci_ns_per_cycle, ',.0f')}"
        verdict_style = {"bounded": "green", "drifting": "bold red"}.get(r.verdict, "")
        slots = {"ok": "ok", "violated": "VIOLATED"}.get(r.accounting.status, "n/a")
        name = r.task + (f" #{r.instance}" if r.instance else "") + " (removed)" * r.removed
        table.add_row(
            # Text(), not str: names come from the log and must not be read as markup.
            Text(name, style="bold red" if i in failed else ""),
            *((Text(r.host or "—"),) if hosts else ()),
            Text(r.scheduler),
            str(r.pid),
            Text(r.mode or "—"),
            r.source,
            "—" if r.cycles is None else f"{r.cycles:,}",
            f"{r.skipped:,}",
            f"{r.paused_slots:,}",
            str(r.segments),
            f"{r.overruns:,}",
            f"{r.faults:,}",
            _us(None if lat is None else lat.p50_ns),
            p99,
            _us(None if lat is None else lat.p999_ns),
            _us(None if lat is None else lat.max_ns),
            drift,
            Text(r.verdict, style=verdict_style),
            Text(slots, style="bold red" if slots == "VIOLATED" else ""),
            *_split_cells(r),
        )
    return table


def _split_cells(r: TaskReport) -> tuple[Any, ...]:
    """The host / loop / dispatch means and what the lateness is mostly from."""
    from rich.text import Text

    parts = r.lateness_split
    if parts is None:
        return ("—", "—", "—", "—")
    bound = parts.bound
    return (
        _us(parts.host_mean_ns),
        _us(parts.loop_mean_ns),
        _us(parts.dispatch_mean_ns),
        Text(f"{bound}-bound", style="bold yellow" if bound == "loop" else ""),
    )


def _task_json(r: TaskReport, ok: bool, hosts: bool) -> dict[str, Any]:
    lat = r.lateness
    acc = r.accounting
    a = r.anomalies
    return {
        **({"host": r.host or None} if hosts else {}),
        "pid": r.pid,
        "scheduler": r.scheduler,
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


def _document(
    o: _Options,
    scanned: Partial,
    reports: Sequence[TaskReport],
    violations: Sequence[Violation],
    phase: list[_logphase.PhasePair] | None = None,
) -> dict[str, Any]:
    failed = {id(v.report) for v in violations}
    hosts = any(r.host for r in reports)  # "host" only in a document of logs that have it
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
        },
        "tasks": [_task_json(r, id(r) not in failed, hosts) for r in reports],
        "violations": [
            {
                **({"host": v.report.host or None} if hosts else {}),
                "pid": v.report.pid,
                "scheduler": v.report.scheduler,
                "task": v.report.task,
                "instance": v.report.instance,
                "check": v.check,
                "value": v.value,
                "limit": v.limit,
                "message": v.message,
            }
            for v in violations
        ],
        "ok": not violations,
        "exit_code": 1 if violations else 0,
    }
    if phase is not None:
        doc["phase"] = _logphase.to_json(phase)
    return doc


def _plot(path: Path, scanned: Partial, reports: Sequence[TaskReport]) -> None:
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
        key = (r.host, r.pid, r.scheduler, r.task, r.instance)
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
        within = "" if ci is None else f" ± {_drift(ci, ',.1f')}"
        ax.set_title(
            f"{r.label}: drift {_drift(r.drift_ns_per_cycle)}{within} ns/cycle, {r.verdict}"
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


def _write_json(target: str, doc: dict[str, Any]) -> None:
    text = json.dumps(doc, indent=2) + "\n"
    if target == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    try:
        Path(target).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"`--json` cannot write {target!r}: {exc.strerror}") from None


def _console(stream: IO[str]) -> Any:
    from rich.console import Console

    # Not a terminal (CI): rich would assume 80 columns and fold the table.
    width = None if stream.isatty() else 240
    return Console(file=stream, width=width, highlight=False, soft_wrap=False)


def run(args: argparse.Namespace) -> int:
    """Run ``gridtick audit``: 0 = within thresholds, 1 = violated, 2 = unreadable input."""
    try:
        return _run(args)
    except UsageError as exc:
        print(f"gridtick audit: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    o = _options(args)
    try:
        scanned = scan(o.logs, jobs=o.jobs, plot=o.plot_path is not None, phase=o.phase)
    except LogInputError as exc:
        print(f"gridtick audit: error: {exc}", file=sys.stderr)
        return 2
    if scanned.clashes:
        proc, first, again = scanned.clashes[0]
        more = len(scanned.clashes) - 1
        also = f" ({more} more)" if more else ""
        print(f"gridtick audit: error: {clash_message(proc, first, again)}{also}", file=sys.stderr)
        return 2
    names = ", ".join(o.logs)
    if not scanned.events:
        print(f"gridtick audit: error: no gridtick events found in {names}", file=sys.stderr)
        return 2
    reports = _reports(scanned, o.max_drift)
    if not reports:  # lifecycle events only: nothing to judge, and passing would be a lie
        print(f"gridtick audit: error: no task events found in {names}", file=sys.stderr)
        return 2
    if o.tasks is not None:
        missing = sorted(o.tasks - {r.task for r in reports})
        if missing:
            known = ", ".join(sorted({r.task for r in reports})) or "none"
            raise UsageError(
                f"`--task` {', '.join(map(repr, missing))} matches no task in the logs "
                f"(tasks: {known})"
            )
        reports = [r for r in reports if r.task in o.tasks]
    violations = _violations(reports, o)

    human = sys.stderr if o.json_path == "-" else sys.stdout
    console = _console(human)
    failed = {i for i, r in enumerate(reports) if any(v.report is r for v in violations)}
    console.print(_table(reports, failed))
    from rich.text import Text

    # soft_wrap: one line per finding, whatever the width, so CI logs stay greppable.
    for v in violations:
        console.print(Text(f"FAIL {v.report.label}: {v.message}", style="red"), soft_wrap=True)
    if violations:
        summary = (
            f"{len(failed)} of {len(reports)} task(s) failed ({len(violations)} violation(s))"
        )
    else:
        summary = f"{len(reports)} task(s) within thresholds"
    console.print(Text(summary), soft_wrap=True)
    phase = None
    if o.phase:
        runs = {
            key: c.phase
            for key, c in scanned.cycles.items()
            if c.phase is not None and (o.tasks is None or key[3] in o.tasks)
        }
        phase = _logphase.pairs(runs, scanned.timebases)
        if phase:
            console.print(_logphase.table(phase))
        else:
            console.print(
                Text(
                    "--phase: no two processes to compare (the same task name and period, "
                    "with cycle events, on a realtime timebase or on one host)"
                ),
                soft_wrap=True,
            )

    if o.json_path is not None:
        _write_json(o.json_path, _document(o, scanned, reports, violations, phase))
    if o.plot_path is not None:
        _plot(o.plot_path, scanned, reports)
    return 1 if violations else 0
