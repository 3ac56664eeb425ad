"""Reference probes: the usual asyncio ways to wait for a period, without gridtick.

``gridtick bench`` measures GRID, LEGACY (``call_at`` re-armed relative to
``loop.time()``) and a bare timerfd loop. This measures the two other ways the
README and Benchmarks mention, the same way and in the same JSON shape (``runs``,
one object per run, summarised by the bench worker's own ``summarize``), so
their rows can be re-measured beside a bench run:

- ``sleep``: ``while True: await asyncio.sleep(period)``. The n-th wake is
  compared with slot n of the grid ``epoch + k*period``: its slip shows as it is.
- ``absolute``: ``loop.call_at`` to absolute targets ``t0 + k*period`` on the
  loop's clock; lateness against the same grid on ``CLOCK_MONOTONIC``.

Each run is a fresh process; rounds are interleaved (for each round, each loop,
each way), as in ``gridtick bench``. The stamp is ``time.monotonic_ns()`` at the
start of the callback (``absolute``) or after the await returns (``sleep``).

Run::

    python benchmarks/probes.py --duration 20 --rounds 3 --json probes.json
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import importlib
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

from gridtick._cli._bench_worker import summarize

WAYS = ("sleep", "absolute")
LOOPS = ("asyncio", "uvloop")


async def _sleep(period_ns: int, cycles: int) -> list[int]:
    period_s = period_ns / 1e9
    epoch = time.monotonic_ns()
    lateness = []
    for k in range(1, cycles + 1):
        await asyncio.sleep(period_s)
        lateness.append(time.monotonic_ns() - (epoch + k * period_ns))
    return lateness


async def _absolute(period_ns: int, cycles: int) -> list[int]:
    loop = asyncio.get_running_loop()
    done = loop.create_future()
    lateness: list[int] = []
    t0 = loop.time()
    epoch = time.monotonic_ns()

    def wake(k: int) -> None:
        lateness.append(time.monotonic_ns() - (epoch + k * period_ns))
        if k == cycles:
            done.set_result(None)
        else:
            loop.call_at(t0 + (k + 1) * period_ns / 1e9, wake, k + 1)

    loop.call_at(t0 + period_ns / 1e9, wake, 1)
    await done
    return lateness


def measure(way: str, loop: str, period_ns: int, duration_ns: int) -> dict[str, Any]:
    """One run in this process: the bench worker's summary of every wake's lateness."""
    factory: Any = asyncio.new_event_loop
    if loop == "uvloop":
        factory = importlib.import_module("uvloop").new_event_loop
    probe = _sleep if way == "sleep" else _absolute
    cycles = duration_ns // period_ns
    gc.collect()
    gc.freeze()  # as the bench worker does for every mode
    cpu0, wall0 = time.process_time_ns(), time.monotonic_ns()
    with asyncio.Runner(loop_factory=factory) as runner:
        lateness = runner.run(probe(period_ns, cycles))
    cpu, wall = time.process_time_ns() - cpu0, time.monotonic_ns() - wall0
    return {
        "mode": way,
        "loop": loop,
        "period_ns": period_ns,
        **summarize(lateness),
        "skipped_slots": 0,
        "cpu_ns_per_cycle": round(cpu / len(lateness)),
        "tasks": 0,
        "duration_ns": duration_ns,
        "wall_ns": wall,
        "cpu_ns": cpu,
        "python": sys.version.split()[0],
    }


def run_all(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every (round, loop, way) in a fresh process, interleaved."""
    period_ns = round(args.period * 1e6)
    duration_ns = round(args.duration * 1e9)
    runs = []
    for k in range(1, args.rounds + 1):
        for loop in args.loop.split(","):
            for way in args.way.split(","):
                cmd = [sys.executable, __file__, "--one", way, loop]
                cmd += [str(period_ns), str(duration_ns)]
                out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
                run = json.loads(out.strip().splitlines()[-1])
                run["round"] = k
                runs.append(run)
                p, drift = run["lateness_ns"], run["drift_ns_per_cycle"]
                print(
                    f"round {k} {loop:<7} {way:<8} p50 {p['p50'] / 1e3:,.0f} µs  "
                    f"p99 {p['p99'] / 1e3:,.0f} µs  drift {drift:+,.0f} ns/cycle",
                    flush=True,
                )
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--period", type=float, default=1.0, help="ms (default 1)")
    parser.add_argument("--duration", type=float, default=20.0, help="s per run (default 20)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--way", default=",".join(WAYS))
    parser.add_argument("--loop", default=",".join(LOOPS))
    parser.add_argument("--json", help="write the runs to this file")
    parser.add_argument("--one", nargs=4, metavar=("WAY", "LOOP", "PERIOD_NS", "DURATION_NS"))
    args = parser.parse_args(argv)
    if args.one:
        way, loop, period_ns, duration_ns = args.one
        print(json.dumps(measure(way, loop, int(period_ns), int(duration_ns))))
        return 0
    for name, given, allowed in (("--way", args.way, WAYS), ("--loop", args.loop, LOOPS)):
        bad = set(given.split(",")) - set(allowed)
        if bad:
            parser.error(f"{name} must be a comma-separated list of {', '.join(allowed)}")
    runs = run_all(args)
    for loop in dict.fromkeys(r["loop"] for r in runs):
        for way in dict.fromkeys(r["mode"] for r in runs):
            mine = [r for r in runs if (r["loop"], r["mode"]) == (loop, way)]
            p50 = statistics.median(r["lateness_ns"]["p50"] for r in mine)
            drift = statistics.median(r["drift_ns_per_cycle"] for r in mine)
            print(f"{loop:<7} {way:<8} median p50 {p50 / 1e3:,.0f} µs, drift {drift:+,.0f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as out:
            json.dump({"runs": runs, "cpus": os.cpu_count()}, out, indent=2)
            out.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
