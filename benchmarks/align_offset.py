"""Phase alignment across processes: ``align=True`` on the shared CLOCK_MONOTONIC timeline.

    python benchmarks/align_offset.py [--duration 3] [--loop asyncio|uvloop] [--stagger 0.137]

Starts two processes on this host, the second ``--stagger`` seconds after the first,
each running one 1 ms GRID task for ``--duration`` seconds; the task records
``time.monotonic_ns()`` at every start. Both epochs are rounded up to a multiple of
1 ms on CLOCK_MONOTONIC, so the same slot should start at the same instant in both.
Reported, for ``align=True`` and for ``align=False`` (the control: epochs anywhere in
the millisecond):

* ``|a - b|``: per slot both processes ran (matched by ``stamp // 1 ms``), how far
  apart the two starts were;
* ``phase``: ``stamp % 1 ms`` per process, where in the millisecond the starts land
  (with alignment: the wake-to-start latency; without: a random offset plus it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

from _twoproc import P, pair, percentile, quiet_logger, run_and_dump


def child(duration: float, align: bool, loop_name: str) -> None:
    """One process: a 1 ms task recording its start stamps; JSON on stdout."""
    import gridtick

    stamps: list[int] = []
    stamp = stamps.append
    now = time.monotonic_ns

    def tick() -> None:
        stamp(now())

    sched = gridtick.Scheduler(align=align, log_window=None, logger=quiet_logger())
    sched.add_cyclic(tick, period_ns=P, name="t")
    run_and_dump(sched, loop_name, duration, pid=os.getpid(), stamps=stamps)


def run_pair(duration: float, align: bool, loop_name: str, stagger: float) -> list[dict[str, Any]]:
    """Run two children, the second ``stagger`` s after the first; their JSON results."""
    cmd = [sys.executable, __file__, "--child", "--duration", str(duration), "--loop", loop_name]
    if not align:
        cmd.append("--no-align")
    return pair(cmd, duration, stagger)


def fmt_us(ns: float) -> str:
    return f"{ns / 1000:8.1f} µs"


def report(align: bool, results: list[dict[str, Any]]) -> dict[str, Any]:
    a, b = ({s // P: s for s in reversed(r["stamps"])} for r in results)  # first stamp per ms
    common = sorted(a.keys() & b.keys())
    gaps = [abs(a[k] - b[k]) for k in common]
    summary: dict[str, Any] = {
        "align": align,
        "matched_slots": len(common),
        "gap_ns": {q: percentile(gaps, q) for q in (50, 99, 100)},
        "processes": [],
    }
    print(f"\nalign={align}: {len(common)} slots run by both processes")
    print(
        f"  |a - b|      p50 {fmt_us(summary['gap_ns'][50])}   p99 "
        f"{fmt_us(summary['gap_ns'][99])}   max {fmt_us(summary['gap_ns'][100])}"
    )
    for name, r in zip("ab", results, strict=True):
        phases = [s % P for s in r["stamps"]]
        proc = {
            "epoch_mod_ms_ns": r["epoch_ns"] % P,
            "cycles": len(r["stamps"]),
            "skipped": r["skipped"],
            "phase_ns": {q: percentile(phases, q) for q in (50, 99)},
            "lateness_ns": {50: r["lateness_p50_ns"], 99: r["lateness_p99_ns"]},
        }
        summary["processes"].append(proc)
        print(
            f"  phase {name}      p50 {fmt_us(proc['phase_ns'][50])}   p99 "
            f"{fmt_us(proc['phase_ns'][99])}   epoch % 1 ms = {proc['epoch_mod_ms_ns']:>6} ns"
            f"   cycles {proc['cycles']}, skipped {proc['skipped']}, lateness p50/p99 "
            f"{r['lateness_p50_ns'] / 1000:.1f}/{r['lateness_p99_ns'] / 1000:.1f} µs"
        )
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=3.0, help="seconds per process")
    parser.add_argument("--loop", default="asyncio", choices=["asyncio", "uvloop", "auto"])
    parser.add_argument("--stagger", type=float, default=0.137, help="start gap, seconds")
    parser.add_argument("--json", help="also write the figures to this file")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--no-align", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.duration, not args.no_align, args.loop)
        return
    print(
        f"two processes, 1 ms GRID task, {args.duration:g} s each, second started "
        f"{args.stagger * 1000:g} ms later, loop={args.loop}"
    )
    figures = [
        report(align, run_pair(args.duration, align, args.loop, args.stagger))
        for align in (True, False)
    ]
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"loop": args.loop, "duration_s": args.duration, "runs": figures}, out)


if __name__ == "__main__":
    main()
