"""Phase across processes on CLOCK_REALTIME: ``timebase="realtime"`` (no configuration).

    python benchmarks/realtime_phase.py [--rounds 3] [--duration 3] [--stagger 0.3]
                                        [--loop asyncio|uvloop] [--lead auto|150us]
                                        [--json FILE]

Two processes stand in for two hosts with synchronised clocks: on one host they read
the same CLOCK_REALTIME, so what is measured is what gridtick adds on top of the clock
synchronisation (the wake and dispatch of each process), not the synchronisation
itself. The second process starts ``--stagger`` seconds after the first; each runs one
1 ms GRID task for ``--duration`` seconds and records ``time.time_ns()`` at every
start (``time.monotonic_ns()`` on the monotonic timebase). Slots are matched by
their nominal instant (``Cycle.nominal_ns``, on the grid's clock) and the two starts of
the same slot compared. For comparison, each
round also runs the same pair on the monotonic timebase with ``align=True`` (the
one-host way); the two alternate, so both see the same host load. ``--lead`` gives
every child the precision wake (``Scheduler(lead=...)``, SPEC §10).

Reported per timebase: ``|a - b|`` p50 / p99 per round, and the median over rounds of
the per-round p50.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Any

from _twoproc import P, pair, percentile, quiet_logger, run_and_dump


def child(duration: float, timebase: str, loop_name: str, lead: str | None) -> None:
    """One process: a 1 ms task recording its start stamps; JSON on stdout."""
    import gridtick

    stamps: list[tuple[int, int]] = []
    stamp = stamps.append
    realtime = timebase == "realtime"
    now = time.time_ns if realtime else time.monotonic_ns  # the clock of the grid

    def tick(cycle: gridtick.Cycle) -> None:
        stamp((cycle.nominal_ns, now()))  # the slot (on the grid's clock) and its start

    sched = gridtick.Scheduler(
        timebase=timebase,
        align=not realtime,
        lead=lead,
        log_window=None,
        logger=quiet_logger(),
    )
    sched.add_cyclic(tick, period_ns=P, name="t")
    run_and_dump(sched, loop_name, duration, stamps=stamps)


def run_pair(
    duration: float, timebase: str, loop_name: str, stagger: float, lead: str | None
) -> list[dict[str, Any]]:
    """Two children, the second ``stagger`` s after the first; their JSON results."""
    cmd = [sys.executable, __file__, "--child", timebase, "--duration", str(duration)]
    cmd += ["--loop", loop_name] + (["--lead", lead] if lead else [])
    return pair(cmd, duration, stagger)


def gaps(results: list[dict[str, Any]]) -> list[int]:
    """``|a - b|`` of the two starts of every slot both processes ran."""
    a, b = ({slot: start for slot, start in r["stamps"]} for r in results)
    return [abs(a[k] - b[k]) for k in sorted(a.keys() & b.keys())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=3.0, help="seconds per process")
    parser.add_argument("--stagger", type=float, default=0.3, help="start gap, seconds")
    parser.add_argument("--loop", default="asyncio", choices=["asyncio", "uvloop", "auto"])
    parser.add_argument("--lead", help="the precision wake of every child: auto or 150us")
    parser.add_argument("--json", help="also write the figures to this file")
    parser.add_argument("--child", choices=["realtime", "monotonic"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.duration, args.child, args.loop, args.lead)
        return
    print(
        f"two processes, 1 ms GRID task, {args.duration:g} s each, second started "
        f"{args.stagger * 1000:g} ms later, loop={args.loop}, lead={args.lead}, "
        f"{args.rounds} rounds"
    )
    figures: dict[str, list[dict[str, Any]]] = {"realtime": [], "monotonic+align": []}
    for round_ in range(args.rounds):
        for timebase, key in (("realtime", "realtime"), ("monotonic", "monotonic+align")):
            results = run_pair(args.duration, timebase, args.loop, args.stagger, args.lead)
            found = gaps(results)
            row = {
                "matched_slots": len(found),
                "gap_p50_ns": percentile(found, 50),
                "gap_p99_ns": percentile(found, 99),
                "skipped": [r["skipped"] for r in results],
                "lateness_p50_ns": [r["lateness_p50_ns"] for r in results],
                "lateness_p99_ns": [r["lateness_p99_ns"] for r in results],
            }
            figures[key].append(row)
            print(
                f"round {round_ + 1} {key:>16}: {row['matched_slots']} slots, |a - b| p50 "
                f"{row['gap_p50_ns'] / 1000:7.1f} µs  p99 {row['gap_p99_ns'] / 1000:8.1f} µs"
                f"  lateness p50 {[v // 1000 for v in row['lateness_p50_ns']]} µs"
            )
    for key, rows in figures.items():
        p50s = [row["gap_p50_ns"] for row in rows]
        p99s = [row["gap_p99_ns"] for row in rows]
        print(
            f"{key:>16}: |a - b| p50 median {statistics.median(p50s) / 1000:.1f} µs "
            f"(rounds {min(p50s) / 1000:.1f} to {max(p50s) / 1000:.1f}), p99 median "
            f"{statistics.median(p99s) / 1000:.1f} µs"
        )
    if args.json:
        with open(args.json, "w") as out:
            json.dump(
                {
                    "loop": args.loop,
                    "lead": args.lead,
                    "duration_s": args.duration,
                    "runs": figures,
                },
                out,
            )


if __name__ == "__main__":
    main()
