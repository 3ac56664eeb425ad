"""``gridtick bench``: the A/B of SPEC §7 (GRID vs LEGACY vs a bare timerfd).

Each run is a fresh ``python -m gridtick._cli._bench_worker`` process, so no
run inherits another's heap or loop state. Runs are interleaved (for each
loop, every mode in the order given, round after round: 3 rounds of 1 s by
default, the table showing medians) so slow machine drift hits all modes
alike. Every mode's lateness is summarised by the same code in the worker.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import _fit
from ._bench_worker import LOOPS, MODES, WorkerConfig
from ._benchplot import plot_runs
from ._fit import Column
from ._units import UsageError, format_ns, parse_duration_ns, parse_positive_int

__all__ = ["BenchPlan", "add_arguments", "plan_from_args", "print_table", "run"]

_DEFAULT_MODES = ("grid", "grid+lead", "legacy", "raw")
_DEFAULT_LOOPS = ("asyncio", "uvloop")
_SERIES_POINTS = 5000
_PLOT_SUFFIXES = (".png", ".svg", ".pdf")
_WORKER_GRACE_S = 30.0
"""Beyond ``--duration``, how long a worker may take (start-up, stats) before it is killed."""


@dataclass(frozen=True, slots=True)
class BenchPlan:
    """The validated flags of one ``gridtick bench`` invocation."""

    period_ns: int
    duration_ns: int
    modes: tuple[str, ...]
    loops: tuple[str, ...]
    tasks: int = 1
    cpu: int | None = None
    fifo: int | None = None
    slack_ns: int | None = 1000
    gc: str = "auto"
    json_path: Path | None = None
    plot_path: Path | None = None
    rounds: int = 3
    warnings: tuple[str, ...] = field(default=())
    lead: str = "auto"
    cpu_latency_us: int | None = None

    def configs(self) -> list[WorkerConfig]:
        """One worker per (round, loop, mode), in that nesting: the interleaved run order."""
        return [
            WorkerConfig(
                mode=mode,
                loop=loop,
                period_ns=self.period_ns,
                duration_ns=self.duration_ns,
                tasks=self.tasks,
                cpu=self.cpu,
                fifo=self.fifo,
                slack_ns=self.slack_ns,
                gc=self.gc,
                series_points=_SERIES_POINTS if self.plot_path is not None else 0,
                lead=self.lead,
                cpu_latency_us=self.cpu_latency_us,
            )
            for _ in range(self.rounds)
            for loop in self.loops
            for mode in self.modes
        ]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Declare ``gridtick bench``'s flags (values are validated by ``plan_from_args``)."""
    parser.description = (
        "A/B benchmark: GRID vs LEGACY dispatch, each on asyncio and uvloop, plus a raw "
        "baseline (a bare absolute timerfd read from loop.add_reader, no framework). "
        "Each run is a fresh subprocess; runs are interleaved."
    )
    parser.add_argument(
        "--period", default="1ms", help="cycle period, with a unit: ns, us, ms, s (default 1ms)"
    )
    parser.add_argument("--duration", default="1s", help="length of each run (default 1s)")
    parser.add_argument(
        "--mode",
        default=None,
        help=f"comma-separated modes, run in this order (default {','.join(_DEFAULT_MODES)})",
    )
    parser.add_argument(
        "--loop",
        default=None,
        help=f"comma-separated event loops (default {','.join(_DEFAULT_LOOPS)}; "
        "uvloop is skipped with a warning if it is not installed and was not asked for)",
    )
    parser.add_argument(
        "--tasks",
        default="1",
        help="no-op cyclic tasks of the same period in grid/legacy runs; lateness is task "
        "t0's, CPU is per tick (raw has no tasks: it is the bare wake)",
    )
    parser.add_argument(
        "--rounds",
        default="3",
        help="repeat every run this many times, interleaved; the table shows each "
        "figure's median over the rounds, and each ratio's median over the rounds' ratios "
        "(default 3)",
    )
    parser.add_argument(
        "--lead",
        default="auto",
        help="the precision wake of grid+lead runs: auto or a duration such as 150us",
    )
    parser.add_argument(
        "--cpu-latency",
        metavar="US",
        default=None,
        help="hold a PM QoS CPU latency request of US µs around every run (needs root)",
    )
    parser.add_argument("--json", metavar="FILE", default=None, help="write the runs as JSON")
    parser.add_argument(
        "--plot",
        metavar="FILE.png",
        default=None,
        help="draw lateness over cycles for every run (needs matplotlib: gridtick[plot])",
    )
    parser.add_argument("--cpu", metavar="N", default=None, help="pin each worker to CPU N")
    parser.add_argument(
        "--fifo", metavar="PRIO", default=None, help="run each worker SCHED_FIFO at PRIO"
    )
    parser.add_argument(
        "--slack",
        metavar="DURATION",
        default="1us",
        help="timer slack of every run's thread (gridtick's default 1us; 'kernel' leaves it)",
    )
    parser.add_argument(
        "--gc",
        choices=("auto", "idle"),
        default="auto",
        help="the scheduler's garbage-collector mode in grid/legacy runs",
    )
    parser.add_argument(
        "--wide",
        action="store_true",
        help=(
            "print every column, in as many tables as the width needs (default: the columns "
            "that fit the terminal, or 100 columns when piped, most needed first)"
        ),
    )


def _parse_list(text: str, *, flag: str, allowed: Sequence[str]) -> tuple[str, ...]:
    items = tuple(item.strip() for item in text.split(","))
    rule = f"a comma-separated list of {', '.join(allowed)}"
    for item in items:
        if item not in allowed:
            raise UsageError(f"`{flag}` must be {rule} (got {text!r})")
    if len(set(items)) != len(items):
        raise UsageError(f"`{flag}` must not repeat an entry (got {text!r})")
    return items


def _have_module(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ImportError:
        return False
    return True


def _output_path(text: str, *, flag: str, suffixes: Sequence[str] = ()) -> Path:
    path = Path(text)
    if suffixes and path.suffix.lower() not in suffixes:
        raise UsageError(f"`{flag}` must end in one of {', '.join(suffixes)} (got {text!r})")
    parent = path.parent
    if not parent.is_dir():
        raise UsageError(f"`{flag}` must be in an existing directory (got {text!r})")
    if path.is_dir():
        raise UsageError(f"`{flag}` must be a file, not a directory (got {text!r})")
    return path


def plan_from_args(args: argparse.Namespace) -> BenchPlan:
    """Validate every flag before any run starts; ``UsageError`` names the bad one."""
    period_ns = parse_duration_ns(args.period, flag="--period")
    duration_ns = parse_duration_ns(args.duration, flag="--duration")
    if duration_ns < period_ns:
        raise UsageError(
            f"`--duration` must be at least one `--period` ({args.period}) (got {args.duration!r})"
        )
    modes = (
        _DEFAULT_MODES
        if args.mode is None
        else _parse_list(args.mode, flag="--mode", allowed=MODES)
    )
    warnings: list[str] = []
    if args.loop is None:
        loops: tuple[str, ...] = _DEFAULT_LOOPS
        if not _have_module("uvloop"):
            loops = ("asyncio",)
            warnings.append(
                "uvloop is not installed: skipping the uvloop runs "
                "(pip install 'gridtick[uvloop]' to include them)"
            )
    else:
        loops = _parse_list(args.loop, flag="--loop", allowed=LOOPS)
        if "uvloop" in loops and not _have_module("uvloop"):
            raise UsageError(
                "`--loop uvloop` needs uvloop, which is not installed: "
                "pip install 'gridtick[uvloop]'"
            )
    tasks = parse_positive_int(args.tasks, flag="--tasks")
    rounds = parse_positive_int(args.rounds, flag="--rounds")
    lead = _parse_lead(args.lead, period_ns)
    cpu_latency = (
        None
        if args.cpu_latency is None
        else parse_positive_int(args.cpu_latency, flag="--cpu-latency", minimum=0)
    )
    cpu = None if args.cpu is None else _parse_cpu(args.cpu)
    fifo = None if args.fifo is None else _parse_fifo(args.fifo)
    slack_ns = None if args.slack == "kernel" else parse_duration_ns(args.slack, flag="--slack")
    json_path = None if args.json is None else _output_path(args.json, flag="--json")
    plot_path = None
    if args.plot is not None:
        plot_path = _output_path(args.plot, flag="--plot", suffixes=_PLOT_SUFFIXES)
        if not _have_module("matplotlib"):
            raise UsageError(
                "`--plot` needs matplotlib, which is not installed: pip install 'gridtick[plot]'"
            )
    return BenchPlan(
        period_ns=period_ns,
        duration_ns=duration_ns,
        modes=modes,
        loops=loops,
        tasks=tasks,
        cpu=cpu,
        fifo=fifo,
        slack_ns=slack_ns,
        gc=args.gc,
        json_path=json_path,
        plot_path=plot_path,
        rounds=rounds,
        warnings=tuple(warnings),
        lead=lead,
        cpu_latency_us=cpu_latency,
    )


def _parse_lead(text: str, period_ns: int) -> str:
    if text == "auto":
        return text
    ns = parse_duration_ns(text, flag="--lead")
    if ns >= period_ns:
        raise UsageError(f"`--lead` must be shorter than `--period` (got {text!r})")
    return text


def _parse_cpu(text: str) -> int:
    cpu = parse_positive_int(text, flag="--cpu", minimum=0)
    if not hasattr(os, "sched_setaffinity"):
        raise UsageError(f"`--cpu` needs os.sched_setaffinity (Linux) (got {text!r})")
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise UsageError(
            f"`--cpu` must be one of the CPUs this process may use, "
            f"{', '.join(map(str, allowed))} (got {text!r})"
        )
    return cpu


def _parse_fifo(text: str) -> int:
    if not hasattr(os, "SCHED_FIFO"):
        raise UsageError(f"`--fifo` needs SCHED_FIFO (Linux) (got {text!r})")
    lo = os.sched_get_priority_min(os.SCHED_FIFO)
    hi = os.sched_get_priority_max(os.SCHED_FIFO)
    return parse_positive_int(text, flag="--fifo", minimum=lo, maximum=hi)


# --- running the workers -----------------------------------------------------------------


class _WorkerFailed(Exception):
    """A worker crashed (not a user mistake): exit 1 with its stderr tail."""


def _worker_command(config: WorkerConfig) -> list[str]:
    cmd = [
        sys.executable,
        "-m",
        "gridtick._cli._bench_worker",
        "--mode",
        config.mode,
        "--loop",
        config.loop,
        "--period-ns",
        str(config.period_ns),
        "--duration-ns",
        str(config.duration_ns),
        "--tasks",
        str(config.tasks),
        "--series-points",
        str(config.series_points),
    ]
    if config.cpu is not None:
        cmd += ["--cpu", str(config.cpu)]
    if config.fifo is not None:
        cmd += ["--fifo", str(config.fifo)]
    cmd += ["--slack-ns", str(config.slack_ns or 0), "--gc", config.gc, "--lead", config.lead]
    if config.cpu_latency_us is not None:
        cmd += ["--cpu-latency-us", str(config.cpu_latency_us)]
    return cmd


def _run_worker(config: WorkerConfig, on_tick: Any) -> dict[str, Any]:
    """Run one worker to completion, calling ``on_tick(elapsed_s)`` while it runs."""
    limit = config.duration_ns / 1e9 + _WORKER_GRACE_S
    start = time.monotonic()
    proc = subprocess.Popen(
        _worker_command(config),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        while True:
            try:
                out, err = proc.communicate(timeout=0.25)
                break
            except subprocess.TimeoutExpired:
                elapsed = time.monotonic() - start
                if elapsed > limit:
                    proc.kill()
                    proc.communicate()
                    raise _WorkerFailed(
                        f"{config.mode}/{config.loop} run did not finish within {limit:.0f} s"
                    ) from None
                on_tick(elapsed)
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        raise
    lines = out.strip().splitlines()
    result: Any = None
    if lines:
        try:
            result = json.loads(lines[-1])
        except json.JSONDecodeError:
            result = None
    if isinstance(result, dict) and "error" in result and proc.returncode == 2:
        raise UsageError(str(result["error"]))
    if proc.returncode != 0 or not isinstance(result, dict):
        tail = "\n".join(err.strip().splitlines()[-5:]) or "(no output)"
        raise _WorkerFailed(
            f"{config.mode}/{config.loop} run failed (exit {proc.returncode}):\n{tail}"
        )
    return result


def _run_all(plan: BenchPlan) -> list[dict[str, Any]]:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    configs = plan.configs()
    per_round = len(configs) // plan.rounds
    run_s = plan.duration_ns / 1e9
    results: list[dict[str, Any]] = []
    progress = Progress(
        TextColumn("{task.description:<16}"),
        BarColumn(),
        TextColumn("run {task.fields[run]}/{task.fields[runs]}"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        transient=True,
        refresh_per_second=4,  # the parent shares the machine with the worker: stay quiet
    )
    with progress:
        bar = progress.add_task("starting", total=len(configs) * run_s, run=0, runs=len(configs))
        for i, config in enumerate(configs):
            done_s = i * run_s
            progress.update(bar, description=f"{config.mode}/{config.loop}", run=i + 1)

            def on_tick(elapsed: float, done_s: float = done_s) -> None:
                progress.update(bar, completed=done_s + min(elapsed, run_s))

            result = _run_worker(config, on_tick)
            result["round"] = i // per_round + 1
            results.append(result)
            progress.update(bar, completed=(i + 1) * run_s)
    return results


# --- reporting ---------------------------------------------------------------------------


def _us(ns: float | None, fmt: str = ",.1f") -> str:
    return "—" if ns is None else format(ns / 1000, fmt)


def _ratio(ratio: float | None) -> str:
    return "—" if ratio is None else f"{ratio:.2f}x"


def _count(value: float | None) -> str:
    return "—" if value is None else f"{value:g}"


_ROW_FIGURES: tuple[tuple[str, Callable[[dict[str, Any]], Any]], ...] = (
    ("cycles", lambda r: r["cycles"]),
    ("p50", lambda r: r["lateness_ns"]["p50"]),
    ("p99", lambda r: r["lateness_ns"]["p99"]),
    ("p999", lambda r: r["lateness_ns"]["p999"]),
    ("max", lambda r: r["lateness_ns"]["max"]),
    ("drift", lambda r: r["drift_ns_per_cycle"]),
    ("drift_ci", lambda r: r.get("drift_ci_ns_per_cycle")),
    ("final", lambda r: r["final_lateness_ns"]),
    ("skipped", lambda r: r["skipped_slots"]),
    ("cpu", lambda r: r["cpu_ns_per_cycle"]),
    ("host_part", lambda r: _split_part(r, "host_mean_ns")),
    ("loop_part", lambda r: _split_part(r, "loop_mean_ns")),
    ("dispatch_part", lambda r: _split_part(r, "dispatch_mean_ns")),
    ("spin", lambda r: r.get("spin_ns_per_cycle")),
    ("preempted", lambda r: r.get("preempted_spins")),
    ("early", lambda r: r.get("early_starts")),
)


def _split_part(run: dict[str, Any], part: str) -> Any:
    """A mean part of the task's lateness split (``None``: raw, uvloop, LEGACY)."""
    split = (run.get("stats") or {}).get("lateness_split")
    return None if split is None else split[part]


def _median(values: Sequence[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.median(present) if present else None


def _summarize(runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (mode, loop) in run order: each figure's median over the rounds, and
    the median over the rounds of the p50/p99 ratios to the same round's raw run."""
    raw = {(r["round"], r["loop"]): r for r in runs if r["mode"] == "raw"}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["mode"], r["loop"]), []).append(r)
    rows = []
    for (mode, loop), members in groups.items():
        row: dict[str, Any] = {"mode": mode, "loop": loop, "rounds": len(members)}
        for name, get in _ROW_FIGURES:
            row[name] = _median([get(r) for r in members])
        for q in ("p50", "p99"):
            ratios = []
            for r in members:
                base = raw.get((r["round"], loop))
                value = r["lateness_ns"][q]
                base_value = base["lateness_ns"][q] if base else None
                if value is not None and base_value:
                    ratios.append(value / base_value)
            row[f"{q}_ratio"] = _median(ratios)
        rows.append(row)
    return rows


def _title(plan: BenchPlan, runs: Sequence[dict[str, Any]]) -> str:
    python = runs[0]["python"] if runs else sys.version.split()[0]
    title = (
        f"gridtick bench: period {format_ns(plan.period_ns)}, {format_ns(plan.duration_ns)} "
        f"per run, tasks {plan.tasks}, Python {python}"
    )
    if plan.rounds > 1:
        title += f", median of {plan.rounds} rounds"
    if plan.cpu is not None:
        title += f", CPU {plan.cpu}"
    if plan.fifo is not None:
        title += f", SCHED_FIFO {plan.fifo}"
    if plan.slack_ns != 1000:
        title += ", timer slack " + ("kernel" if plan.slack_ns is None else f"{plan.slack_ns} ns")
    if plan.gc != "auto":
        title += f", gc {plan.gc}"
    if "grid+lead" in plan.modes:
        title += f", lead {plan.lead}"
    if plan.cpu_latency_us is not None:
        title += f", PM QoS {plan.cpu_latency_us} µs"
    return title


def _columns(runs: Sequence[dict[str, Any]]) -> list[Column]:
    """The table's columns in the order shown, ranked by how soon a reader needs them."""
    rows = _summarize(runs)

    def each(get: Callable[[dict[str, Any]], str]) -> list[str]:
        return [get(row) for row in rows]

    def drift(row: dict[str, Any]) -> str:
        value, ci = row["drift"], row["drift_ci"]
        shown = "—" if value is None else f"{value:+,.1f}"
        if value is not None and ci is not None:
            shown += f" ± {ci:,.0f}"
        return shown

    return [
        Column("mode", each(lambda r: r["mode"]), "left", key=True),
        Column("loop", each(lambda r: r["loop"]), "left", key=True),
        Column("cycles", each(lambda r: _count(r["cycles"])), rank=10),
        Column("p50\nµs", each(lambda r: _us(r["p50"])), rank=1),
        Column("p99\nµs", each(lambda r: _us(r["p99"])), rank=2),
        Column("p99.9\nµs", each(lambda r: _us(r["p999"])), rank=9),
        Column("max\nµs", each(lambda r: _us(r["max"])), rank=5),
        Column("drift ± 95 %\nns/cyc", each(drift), rank=6),
        Column("final\nµs", each(lambda r: _us(r["final"])), rank=11),
        Column("skipped", each(lambda r: _count(r["skipped"])), rank=4),
        Column("CPU\nµs/cyc", each(lambda r: _us(r["cpu"])), rank=7),
        Column("spin\nµs/cyc", each(lambda r: _us(r["spin"])), rank=12),
        Column("preempted", each(lambda r: _count(r["preempted"])), rank=16),
        Column("early", each(lambda r: _count(r["early"])), rank=17),
        Column("p50\nx raw", each(lambda r: _ratio(r["p50_ratio"])), rank=8),
        Column("p99\nx raw", each(lambda r: _ratio(r["p99_ratio"])), rank=3),
        Column("host\nµs", each(lambda r: _us(r["host_part"])), rank=14),
        Column("loop\nµs", each(lambda r: _us(r["loop_part"])), rank=13),
        Column("dispatch\nµs", each(lambda r: _us(r["dispatch_part"])), rank=15),
    ]


def print_table(
    out: Any, plan: BenchPlan, runs: Sequence[dict[str, Any]], *, wide: bool = False
) -> None:
    """The table on the console ``out``, fitted to its width (``_fit``); the caption
    explains only the columns shown."""
    columns = _columns(runs)
    parts, _ = _fit.layout(columns, out.width, wide=wide)
    shown = {c.name for part in parts for c in part}
    caption = "lateness = start - grid point (µs)"
    if shown & {"p50 x raw", "p99 x raw"}:
        caption += "; x raw = ratio to raw on the same loop"
        if plan.rounds > 1:
            caption += " in the same round"
    if shown & {"host µs", "loop µs", "dispatch µs"}:
        caption += (
            "; host / loop / dispatch = mean parts of the lateness: the wake, callbacks ahead "
            "of the tick, the dispatch pass (— where the loop cannot be probed)"
        )
    _fit.print_table(out, columns, wide=wide, title=_title(plan, runs), caption=caption)


def _write_json(path: Path, runs: Sequence[dict[str, Any]]) -> None:
    # The per-cycle series only feeds the plot; the file keeps SPEC §7's shape (+ extras).
    clean = [{k: v for k, v in r.items() if k != "series"} for r in runs]
    try:
        path.write_text(json.dumps({"runs": clean}, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"`--json` cannot write {str(path)!r}: {exc.strerror}") from None


def run(args: argparse.Namespace) -> int:
    """Run ``gridtick bench``; 0 = done, 1 = a worker crashed, 2 = a usage error."""
    from rich.console import Console

    plan = plan_from_args(args)
    err = Console(stderr=True)
    for warning in plan.warnings:
        err.print(f"gridtick bench: warning: {warning}", style="yellow", highlight=False)
    try:
        runs = _run_all(plan)
    except _WorkerFailed as exc:
        print(f"gridtick bench: error: {exc}", file=sys.stderr)
        return 1
    print_table(_fit.console(sys.stdout), plan, runs, wide=bool(getattr(args, "wide", False)))
    if plan.json_path is not None:
        _write_json(plan.json_path, runs)
        err.print(f"wrote {plan.json_path}", highlight=False)
    if plan.plot_path is not None:
        plot_runs(plan.plot_path, runs, plan.period_ns, plan.duration_ns, _SERIES_POINTS)
        err.print(f"wrote {plan.plot_path}", highlight=False)
    return 0
