"""Throughput of ``gridtick audit`` on a per-cycle log (1 000 000 lines by default).

Generates a realistic structlog JSON-lines log into /tmp: one GRID scheduler
with two 1 ms tasks logging per-cycle ``cycle`` events, a ``cycle_window`` per
task per 1000 cycles (with its lateness histogram), lifecycle events, the odd ``slot_skipped`` /
``task_overrun`` / ``task_failed``, and a few other-app lines. Each line is
``json.dumps`` of an insertion-ordered dict, event first, then level and
timestamp, as structlog's JSONRenderer writes it. Then it times the in-process
``gridtick audit`` ``run()`` on it and prints lines/s, CPU time and peak memory.

    python benchmarks/audit_throughput.py [--lines 1000000] [--jobs auto|N] [--keep]
    python benchmarks/audit_throughput.py --lines 10000000 --keep --rounds 3

``--rounds N`` runs the CLI instead, ``--jobs 1`` and the default interleaved, each in
a fresh process (wall time, CPU time with its workers, peak RSS of the largest
process), and prints the medians: on a shared machine one run is never enough.
``--compare SRC`` adds, interleaved in each round, the same runs of the gridtick
source tree at ``SRC`` (its ``src`` folder, put first on ``PYTHONPATH``): an A/B in
one invocation, under the same load.

    python benchmarks/audit_throughput.py --lines 3000000 --rounds 5 --compare /tmp/base/src

``--windows`` writes a default log instead (``cycle_window`` summaries only, each with
its lateness histogram, as the scheduler writes them without ``log_cycles``).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

PERIOD_NS = 1_000_000
TASKS = ("control", "io")
WINDOW_CYCLES = 1000
EPOCH_NS = 1_000_000_000_000


class _Task:
    def __init__(self, name: str, extra_lateness: int) -> None:
        self.name = name
        self.extra = extra_lateness
        self.slot = -1
        self.prev_start: int | None = None
        self.window: list[tuple[int, int, int, int, bool, bool]] = []
        self.fit = [0, 0, 0, 0, 0]  # n, Σx, Σy, Σxy, Σx²


def _hist(values: list[int]) -> list[int]:
    """A window's ``lateness_hist``, as the scheduler writes it."""
    from gridtick._record._histogram import Histogram, encode_buckets

    h = Histogram()
    h.record_many(values)
    return encode_buckets(h.counts_since({}))


def generate(path: Path, lines: int, seed: int = 1) -> int:
    """Write exactly ``lines`` lines (at least 10) to ``path``; return the count."""
    rng = random.Random(seed)
    t0 = datetime(2025, 1, 1, 12, 0, 0, tzinfo=UTC)
    who = {"scheduler": "main", "pid": 4242}
    tasks = [_Task(name, k * 3000) for k, name in enumerate(TASKS)]
    n = 0
    with open(path, "w", encoding="utf-8") as f:

        def emit(event: str, level: str, at_ns: int, **fields: Any) -> None:
            nonlocal n
            stamp = (t0 + timedelta(microseconds=at_ns // 1000)).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
            d = {"event": event, **who, **fields, "level": level, "timestamp": stamp}
            f.write(json.dumps(d) + "\n")
            n += 1

        def close_window(t: _Task, end_ns: int) -> None:
            win, fit = t.window, t.fit
            lats = sorted(w[2] for w in win)
            c = len(lats)
            den = fit[0] * fit[4] - fit[1] ** 2
            emit(
                "cycle_window",
                "info",
                end_ns,
                task=t.name,
                period_ns=PERIOD_NS,
                cycles=c,
                first_index=win[0][0],
                last_index=win[-1][0],
                first_slot=win[0][1],
                last_slot=win[-1][1],
                skipped=sum(w[3] for w in win),
                overruns=sum(w[4] for w in win),
                faults=sum(w[5] for w in win),
                lateness_min_ns=lats[0],
                lateness_mean_ns=sum(lats) // c,
                lateness_max_ns=lats[-1],
                lateness_p99_ns=lats[max(0, -(-99 * c // 100) - 1)],
                lateness_hist=_hist(lats),
                drift_ns_per_cycle=(fit[0] * fit[3] - fit[1] * fit[2]) / den if den else 0.0,
                window_start_ns=end_ns - c * PERIOD_NS,
                window_end_ns=end_ns,
            )
            win.clear()

        emit(
            "scheduler_started",
            "info",
            0,
            mode="grid",
            epoch_ns=EPOCH_NS,
            base_period_ns=PERIOD_NS,
            tasks=len(TASKS),
            loop="asyncio",
        )
        index = 0
        # Stop early enough to close the open windows and log scheduler_stopped.
        while n + 3 * len(TASKS) + 1 < lines:
            for t in tasks:
                skipped = 1 if index and rng.random() < 0.0005 else 0
                t.slot += 1 + skipped
                nominal = EPOCH_NS + (t.slot + 1) * PERIOD_NS
                lateness = int(rng.lognormvariate(11.0, 0.35)) + t.extra  # ~60 µs, long tail
                start = nominal + lateness
                overrun = rng.random() < 0.0002
                exec_ns = PERIOD_NS + 1000 if overrun else int(rng.uniform(5_000, 40_000))
                faulted = rng.random() < 0.0001
                actual = None if t.prev_start is None else start - t.prev_start
                jitter = None if actual is None else abs(actual - (1 + skipped) * PERIOD_NS)
                t.prev_start = start
                at = start - EPOCH_NS
                emit(
                    "cycle",
                    "debug",
                    at,
                    task=t.name,
                    index=index,
                    slot=t.slot,
                    nominal_ns=nominal,
                    start_ns=start,
                    end_ns=start + exec_ns,
                    lateness_ns=lateness,
                    actual_period_ns=actual,
                    jitter_ns=jitter,
                    exec_ns=exec_ns,
                    skipped=skipped,
                    faulted=faulted,
                    overrun=overrun,
                )
                if skipped:
                    emit(
                        "slot_skipped",
                        "warning",
                        at,
                        task=t.name,
                        index=index,
                        skipped=skipped,
                        slot=t.slot,
                    )
                if overrun:
                    emit(
                        "task_overrun",
                        "warning",
                        at,
                        task=t.name,
                        index=index,
                        exec_ns=exec_ns,
                        period_ns=PERIOD_NS,
                    )
                if faulted:
                    emit(
                        "task_failed",
                        "error",
                        at,
                        task=t.name,
                        index=index,
                        error="ValueError('sensor timeout')",
                        exception='Traceback (most recent call last):\n  File "app.py", '
                        "line 12, in control\nValueError: sensor timeout",
                    )
                t.window.append((index, t.slot, lateness, skipped, overrun, faulted))
                fit = t.fit
                fit[0] += 1
                fit[1] += index
                fit[2] += lateness
                fit[3] += index * lateness
                fit[4] += index * index
                if len(t.window) == WINDOW_CYCLES:
                    close_window(t, at + exec_ns)
            index += 1
        end = (index + 1) * PERIOD_NS
        for t in tasks:
            if t.window:
                close_window(t, end)
        while n < lines - 1:  # pad with another library's lines, which audit ignores
            emit("http_request", "info", end, method="GET", path="/health", status=200)
        emit("scheduler_stopped", "info", end, reason="duration", cycles=index * len(TASKS))
    return n


def generate_windows(path: Path, lines: int, seed: int = 1) -> int:
    """A default log (``cycle_window`` summaries only, no ``cycle`` events) of exactly
    ``lines`` lines: the two tasks' 1 s windows of 1000 runs each, their lateness drawn
    like ``generate``'s (64 samples, reused in turn: the histograms are what is read)."""
    rng = random.Random(seed)
    samples = []
    for _ in range(64):
        lats = sorted(int(rng.lognormvariate(11.0, 0.35)) for _ in range(WINDOW_CYCLES))
        samples.append((lats, _hist(lats)))
    who = {"scheduler": "main", "pid": 4242}
    n = 0
    with open(path, "w", encoding="utf-8") as f:

        def emit(event: str, **fields: Any) -> None:
            nonlocal n
            f.write(json.dumps({"event": event, **who, **fields, "level": "info"}) + "\n")
            n += 1

        emit(
            "scheduler_started",
            mode="grid",
            epoch_ns=EPOCH_NS,
            base_period_ns=PERIOD_NS,
            tasks=len(TASKS),
            loop="asyncio",
        )
        w = 0
        while n < lines - 1:
            for k, task in enumerate(TASKS):
                lats, hist = samples[(w + k) % len(samples)]
                first = w * WINDOW_CYCLES
                emit(
                    "cycle_window",
                    task=task,
                    period_ns=PERIOD_NS,
                    cycles=WINDOW_CYCLES,
                    first_index=first,
                    last_index=first + WINDOW_CYCLES - 1,
                    first_slot=first,
                    last_slot=first + WINDOW_CYCLES - 1,
                    skipped=0,
                    overruns=0,
                    faults=0,
                    lateness_min_ns=lats[0],
                    lateness_mean_ns=sum(lats) // WINDOW_CYCLES,
                    lateness_max_ns=lats[-1],
                    lateness_p99_ns=lats[989],
                    lateness_hist=hist,
                    drift_ns_per_cycle=0.0,
                    window_start_ns=w * 1_000_000_000,
                    window_end_ns=(w + 1) * 1_000_000_000,
                )
                if n >= lines - 1:
                    break
            w += 1
        emit("scheduler_stopped", reason="duration", cycles=w * WINDOW_CYCLES * len(TASKS))
    return n


def _audit_once(path: Path, jobs: str, src: str | None = None) -> tuple[float, float, float, int]:
    """One ``gridtick audit`` in a fresh process (gridtick from ``src`` if given): wall s,
    CPU s (with its workers), peak RSS MiB of the largest process, exit status."""
    argv = [sys.executable, "-m", "gridtick", "audit", str(path), "--json", os.devnull]
    if jobs != "auto":
        argv += ["--jobs", jobs]
    env = None
    if src is not None:
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    t = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024, proc.returncode


def _rounds(
    path: Path, lines: int, rounds: int, jobs: list[str], compare: str | None = None
) -> None:
    """Interleaved rounds of each ``--jobs`` setting (and of the tree at ``compare``, the
    two in alternating order), each run in a fresh process; medians."""
    trees: list[str | None] = [None] if compare is None else [None, compare]
    variants = [(j, src) for j in jobs for src in trees]
    results: dict[str, list[tuple[float, float, float, int]]] = {}
    for r in range(rounds):
        for j, src in variants if r % 2 == 0 else variants[::-1]:
            label = j if src is None else f"{j} [{src}]"
            wall, cpu, rss, rc = _audit_once(path, j, src)
            results.setdefault(label, []).append((wall, cpu, rss, rc))
            print(
                f"round {r + 1} --jobs {label}: exit {rc}, {wall:.2f} s = "
                f"{lines / wall:,.0f} lines/s, CPU {cpu:.2f} s ({lines / cpu:,.0f} lines "
                f"per CPU-second), peak RSS {rss:.0f} MiB",
                flush=True,
            )
    for label in sorted(results):
        runs = results[label]
        walls = [w for w, *_ in runs]
        rate = [lines / w for w in walls]
        cpus = [c for _, c, _, _ in runs]
        print(
            f"--jobs {label}: median {lines / statistics.median(walls):,.0f} lines/s "
            f"(rounds {min(rate):,.0f}..{max(rate):,.0f}), median CPU "
            f"{statistics.median(cpus):.2f} s ({min(cpus):.2f}..{max(cpus):.2f}), "
            f"peak RSS {max(r for _, _, r, _ in runs):.0f} MiB"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lines", type=int, default=1_000_000)
    parser.add_argument("--jobs", default="auto", help="`gridtick audit --jobs` (default auto)")
    parser.add_argument("--path", default="/tmp/gridtick-audit-bench.log")
    parser.add_argument("--keep", action="store_true", help="reuse the log if it exists")
    parser.add_argument(
        "--windows",
        action="store_true",
        help="a default log instead: cycle_window summaries only, no cycle events",
    )
    parser.add_argument(
        "--tracemalloc", action="store_true", help="also trace allocations (much slower)"
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=0,
        help="instead: N interleaved rounds of `--jobs 1` and the default, fresh processes",
    )
    parser.add_argument(
        "--compare",
        metavar="SRC",
        help="with --rounds: also run the gridtick tree at SRC (a `src` folder), interleaved",
    )
    ns = parser.parse_args()
    path = Path(ns.path)
    if ns.keep and path.exists():
        with open(path, "rb") as f:  # small reads: a child's peak RSS starts from ours
            lines = sum(chunk.count(b"\n") for chunk in iter(lambda: f.read(1 << 20), b""))
    else:
        t = time.perf_counter()
        lines = (generate_windows if ns.windows else generate)(path, ns.lines)
        print(
            f"generated {lines:,} lines ({path.stat().st_size / 1e6:.0f} MB) "
            f"in {time.perf_counter() - t:.1f} s -> {path}"
        )
    if ns.rounds:
        _rounds(path, lines, ns.rounds, ["1", "auto"], ns.compare)
        return 0
    from gridtick._cli import audit  # not before the rounds: their children start from us

    audit_parser = argparse.ArgumentParser(prog="gridtick audit")
    audit.add_arguments(audit_parser)
    argv = [str(path), "--json", os.devnull]
    if ns.jobs != "auto":
        argv += ["--jobs", ns.jobs]
    args = audit_parser.parse_args(argv)
    if ns.tracemalloc:
        tracemalloc.start()
    before_children = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    cpu = time.process_time()
    rc = audit.run(args)
    wall = time.perf_counter() - t
    cpu = time.process_time() - cpu
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    worker_cpu = (
        children.ru_utime + children.ru_stime - before_children.ru_utime - before_children.ru_stime
    )
    peak = tracemalloc.get_traced_memory()[1] if ns.tracemalloc else None
    rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"exit {rc}: {lines:,} lines in {wall:.2f} s = {lines / wall:,.0f} lines/s "
        f"(--jobs {ns.jobs}; CPU: this process {cpu:.2f} s, workers {worker_cpu:.2f} s)"
    )
    print(
        f"peak RSS of this process {rss_mib:.1f} MiB"
        + ("" if peak is None else f", tracemalloc peak {peak / 2**20:.2f} MiB")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
