"""``gridtick audit LOG [LOG...]``: check the timing gridtick schedulers logged, as a CI gate.

Reads structlog JSON lines (plain or gzip, several files and processes merged,
in the order given) and reports per task instance ``(host, pid, scheduler, run, task,
instance)`` (a name added again after its ``task_removed`` is a new instance;
``host`` is ``""`` in logs before 0.2; each ``scheduler_started`` of one ``(host, pid,
scheduler)`` opens a new run, its tasks new instances: ``run`` is shown, and in the
JSON, only when some scheduler ran more than once; the same log given twice, a
``scheduler_started`` identical to one in another file, is refused, exit 2):
cycles, skipped and paused slots, lattice segments, overruns, faults, lateness
(p50/p99/p99.9/max), the drift slope with the half-width of its 95 % interval and
a verdict, and whether every grid slot of each segment is accounted for. The
precise source is the task's per-cycle ``cycle`` events; without them its
``cycle_window`` summaries (their lateness histograms added up: the same percentiles;
in logs written before the windows carried one, p99 is the max of the windows' p99, an
upper bound; a segment's drift is its last window's cumulative slope and interval).
Drift is per segment (a re-time starts a new lattice), the deciding segment's is
reported. A task drifts only when the whole interval lies beyond ``--max-drift``;
too few cycles for an interval is ``n/a``, never drifting. Line rules:
``_logschema``; continuity: ``_logacc``; figures: ``_auditreport``; output:
``_auditout``; the interval:
``gridtick._record._drift``.

Exit status: 0 every task within the thresholds; 1 a threshold exceeded, a
task drifting or its slot accounting violated (each printed: task, check, value
vs limit); 2 unreadable input (one line naming the file and line), no gridtick
event at all, or a bad flag.

Thresholds: ``--max-drift`` (ns/cycle, default 1000: 0.1 % of a 1 ms period;
GRID measures ~0 and the relative-timer LEGACY loop ~150 000 on asyncio; a task
is drifting when ``|drift| - drift_ci > max``),
``--max-p99`` (a duration: 250us, 1ms), ``--max-skipped``, ``--max-faults``,
``--max-overruns`` (counts per task; unset = not checked), ``--max-loop-stalls`` (the
stalled wakes of each task's scheduler, from its ``scheduler_stopped``: a task fails when
its scheduler's exceed it; a scheduler that logged no count is not checked).

A file's last line cut short (no newline, not JSON: a writer killed mid-line) is left
out with a warning on stderr naming the file and line; ``--strict`` refuses it (exit 2).
A window's ``lateness_hist`` (0.2) makes its task's percentiles exact from windows alone.

``--json FILE`` (``-`` = stdout, the table then goes to stderr) writes::

    {"schema": "gridtick.audit/1",
     "files": [str], "lines": int, "events": int,
     "thresholds": {"max_drift_ns_per_cycle": float, "max_p99_ns": int|null,
                    "max_skipped": int|null, "max_faults": int|null, "max_overruns": int|null,
                    "max_loop_stalls": int|null},
     "tasks": [{"host": str|null, "pid": int, "scheduler": str, "run": int,
                "task": str, "instance": int,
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
     "violations": [{"host": str|null, "pid": int, "scheduler": str, "run": int, "task": str,
                     "instance": int,
                     "check": "max_drift"|"max_p99"|"max_skipped"|"max_faults"|
                              "max_overruns"|"max_loop_stalls"|"slot_accounting",
                     "value": int|float, "limit": int|float, "message": str}],
     "schedulers": [{"host": str|null, "pid": int, "scheduler": str, "run": int, "reason": str,
                     "loop_stalls": int|null, "host_stalls": int|null}],
     "ok": bool, "exit_code": 0|1,
     "phase": [{"task": str, "period_ns": int, "timebase": str,
                "a": {"host": str|null, "pid": int, "scheduler": str}, "b": {...},
                "slots": int, "offset_ns": int|null,
                "abs_ns": {"p50": int|null, "p99": int|null, "max": int|null}}]}

``host`` only when the logs carry it; ``run`` (here and in the replica ``owners``) only
when some scheduler ran more than once in one process; ``phase`` only with ``--phase``
(``_logphase``).

Replicas (SPEC §14): when the logs hold ``"one"`` tasks (``cycle`` events with
``fence``, ``cycle_window`` summaries with ``slots``), a table per replica set
shows which replica started which slots of each, a line per handover, and each
slot started by two replicas is a violation (check ``double_start``, value the
slots, limit 0; ``fence`` for a ``task_acquired`` fence that does not increase
across owners). Give every replica's log (one file each, or one interleaved
file). ``--json`` then has ``"replicas"`` (``_logreplicas.to_json``)::

    [{"replica_set": str, "task": str,
      "owners": [{"replica": str, "host": str|null, "pid": int, "scheduler": str, "run": int,
                  "instance": int, "slots": [[first, last], ...], "runs": int,
                  "fences": [int], "standby_slots": int|null, "lease_lost": int}],
      "handovers": [{"from": str, "from_pid": int, "to": str, "to_pid": int,
                     "last_slot": int, "first_slot": int, "slots": int,
                     "reason": str|null, "fence": int|null, "handover_slots": int|null}],
      "double_starts": [{"first_slot": int, "last_slot": int, "slots": int,
                         "replicas": [str], "pids": [int]}],
      "fence_problem": str|null, "ok": bool}]

For a ``"one"`` task the slot accounting leaves out the slots owned elsewhere.

``schedulers``: each reported task's scheduler that logged ``scheduler_stopped``, with
its stalled wakes (``loop_stalls``, ``null`` if not in the log) and of those the host's
(``host_stalls``, ``null`` where the scheduler did not split its wakes: uvloop, or a log
before 0.2); the text output gives a line per scheduler whose wakes stalled.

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
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from . import _auditout, _auditreplicas, _logphase
from ._auditout import format_drift
from ._auditreport import (
    Accounting,
    AnomalyEvents,
    Lateness,
    TaskReport,
    Violation,
)
from ._auditreport import reports as _reports
from ._logpart import Run, Stop
from ._logscan import LogInputError, default_jobs, scan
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
    parser.add_argument(
        "--max-loop-stalls",
        metavar="N",
        help="stalled wakes allowed per scheduler (from its scheduler_stopped)",
    )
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
    parser.add_argument(
        "--strict",
        action="store_true",
        help="refuse a log whose last line is cut short (default: warn and leave it out)",
    )
    parser.add_argument(
        "--wide",
        action="store_true",
        help=(
            "print every column, in as many tables as the width needs (default: the columns "
            "that fit the terminal, or 100 columns when piped, most needed first)"
        ),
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
    strict: bool = False
    max_loop_stalls: int | None = None
    wide: bool = False


def _violations(
    reports: Sequence[TaskReport], o: _Options, stops: dict[Run, Stop] | None = None
) -> list[Violation]:
    out: list[Violation] = []
    for r in reports:
        if r.verdict == "drifting" and r.drift_ns_per_cycle is not None:
            ci = r.drift_ci_ns_per_cycle
            within = "" if ci is None else f" ± {format_drift(ci, '.1f')}"
            whole = "" if ci is None else ", the whole 95 % interval"
            out.append(
                Violation(
                    r,
                    "max_drift",
                    r.drift_ns_per_cycle,
                    o.max_drift,
                    f"drift {format_drift(r.drift_ns_per_cycle, '+.1f')}{within} ns/cycle exceeds "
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
        stop = None if stops is None else stops.get((r.host, r.pid, r.scheduler, r.run))
        stalls = None if stop is None else stop[1]
        if o.max_loop_stalls is not None and stalls is not None and stalls > o.max_loop_stalls:
            out.append(
                Violation(
                    r,
                    "max_loop_stalls",
                    stalls,
                    o.max_loop_stalls,
                    f"{stalls} stalled wakes of its scheduler exceed --max-loop-stalls "
                    f"{o.max_loop_stalls}",
                )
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


def _unchecked_stalls(reports: Sequence[TaskReport], stops: dict[Run, Stop]) -> list[str]:
    """A line per reported scheduler whose stalls ``--max-loop-stalls`` cannot judge: no
    ``scheduler_stopped`` (a process killed before it stopped), or one without the count
    (a log written before 0.2). A gate that passes them must not pass them silently."""
    out = []
    runs = _auditout.rerun(reports)
    for host, pid, scheduler, run in sorted(
        {(r.host, r.pid, r.scheduler, r.run) for r in reports}
    ):
        stop = stops.get((host, pid, scheduler, run))
        if stop is not None and stop[1] is not None:
            continue
        where = (
            f"pid {pid}" + (f", run {run}" if runs else "") + (f", host {host}" if host else "")
        )
        why = (
            "logged no scheduler_stopped (killed before it stopped?)"
            if stop is None
            else "logged scheduler_stopped without loop_stalls"
        )
        out.append(
            f"scheduler {scheduler!r} ({where}) {why}: --max-loop-stalls not checked for its tasks"
        )
    return out


_PLOT_SUFFIXES = (".png", ".svg", ".pdf")  # the formats of `gridtick bench --plot`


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
        if plot.suffix.lower() not in _PLOT_SUFFIXES:  # checked before the scan, as bench does
            raise UsageError(
                f"`--plot` must end in one of {', '.join(_PLOT_SUFFIXES)} (got {args.plot!r})"
            )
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
    seen: dict[object, str] = {}
    for log in logs:
        try:  # a hard link is the same file under another path
            st = os.stat(log)
            same: object = (st.st_dev, st.st_ino)
        except OSError:  # the scan names the file and the reason
            same = os.path.realpath(log)
        if same in seen:  # the same instances twice: refused, not a second run
            raise UsageError(f"LOG {log!r} is the same file as {seen[same]!r}")
        seen[same] = log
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
        strict=bool(getattr(args, "strict", False)),
        max_loop_stalls=_count(getattr(args, "max_loop_stalls", None), "--max-loop-stalls"),
        wide=bool(getattr(args, "wide", False)),
    )


# --- output ---------------------------------------------------------------------------------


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
        scanned = scan(
            o.logs, jobs=o.jobs, plot=o.plot_path is not None, phase=o.phase, strict=o.strict
        )
    except LogInputError as exc:
        print(f"gridtick audit: error: {exc}", file=sys.stderr)
        return 2
    for path, at, reason in scanned.cut:  # a writer killed mid-line: not corruption
        print(
            f"gridtick audit: warning: {path}:{at}: last line cut short ({reason}), left out "
            "(--strict refuses it)",
            file=sys.stderr,
        )
    if scanned.repeats:
        (a, line_a), (b, line_b) = scanned.repeats[0]
        print(
            f"gridtick audit: error: {b}:{line_b}: scheduler_started identical to "
            f"{a}:{line_a}: the same log given twice (a copy?); give each log once",
            file=sys.stderr,
        )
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
    replicas = _auditreplicas.replica_tasks(scanned, o.tasks)
    violations = _violations(reports, o, scanned.stops)
    violations += _auditreplicas.violations(replicas, reports)
    if o.max_loop_stalls is not None:
        for line in _unchecked_stalls(reports, scanned.stops):
            print(f"gridtick audit: warning: {line}", file=sys.stderr)

    human = sys.stderr if o.json_path == "-" else sys.stdout
    console = _auditout.console(human)
    failed = {i for i, r in enumerate(reports) if any(v.report is r for v in violations)}
    _auditout.print_table(console, reports, failed, wide=o.wide)
    _auditreplicas.render(console, replicas)
    from rich.text import Text

    # soft_wrap: one line per finding, whatever the width, so `grep FAIL` finds it whole.
    for v in violations:
        console.print(Text(f"FAIL {v.report.label}: {v.message}", style="red"), soft_wrap=True)
    if violations:
        summary = (
            f"{len(failed)} of {len(reports)} task(s) failed ({len(violations)} violation(s))"
        )
    else:
        summary = f"{len(reports)} task(s) within thresholds"
    console.print(Text(summary), soft_wrap=True)
    for line in _auditout.stall_lines(scanned, reports):
        console.print(Text(line))  # wrapped at the width, like the tables
    phase = None
    if o.phase:
        runs = {
            key: c.phase
            for key, c in scanned.cycles.items()
            if c.phase is not None and (o.tasks is None or key[4] in o.tasks)
        }
        phase = _logphase.pairs(runs, scanned.timebases)
        if phase:
            _logphase.print_table(console, phase, wide=o.wide)
        else:
            console.print(
                Text(
                    "--phase: no two processes to compare (the same task name and period, "
                    "with cycle events, on a realtime timebase or on one host)"
                ),
            )

    if o.json_path is not None:
        doc = _auditout.document(o, scanned, reports, violations, phase)
        if replicas:
            doc["replicas"] = _auditreplicas.to_json(replicas)
        _auditout.write_json(o.json_path, doc)
    if o.plot_path is not None:
        _auditout.plot(o.plot_path, scanned, reports)
    return 1 if violations else 0
