"""What ``sched.stats()`` costs, with 1 and with 100 tasks.

Run: ``python benchmarks/stats_cost.py [--rounds 15] [--tasks 1 100]``. Each task
set runs on virtual time (``gridtick.testing``) with wake latencies drawn from
20-400 µs, so the histograms hold a few hundred buckets each, as on a real host.
Periods are 1-10 ms. Per round, two figures are taken:

* *after 100 ms*: ``stats()`` after another 100 ms of the run (what a worker's
  statistics stream or a metrics scrape sees: every busy task changed);
* *unchanged*: ``stats()`` again, right away (a paused or slow task).

Prints the median and the 25th-75th percentile spread over the rounds, in µs per
call and per task (thread CPU time, so the loop's own work does not count).
"""

from __future__ import annotations

import argparse
import asyncio
import platform
import random
import statistics
import time

from gridtick.testing import VirtualTime

MS = 1_000_000


async def measure(tasks: int, rounds: int) -> dict[str, list[float]]:
    """µs per ``stats()`` call: after 100 ms of new cycles, and unchanged."""
    rng = random.Random(1)
    vt = VirtualTime(wake_latency_ns=lambda _: rng.randrange(20_000, 400_000))
    sched = vt.scheduler(log_window=None)
    for i in range(tasks):
        sched.add_cyclic(lambda: None, period_ns=MS * (1 + i % 10), name=f"t{i}")
    out: dict[str, list[float]] = {"after 100 ms": [], "unchanged": []}
    clock = time.thread_time_ns
    async with sched:
        await vt.advance(2_000 * MS)  # a run that has filled its histograms
        sched.stats()
        for _ in range(rounds):
            await vt.advance(100 * MS)
            t0 = clock()
            sched.stats()
            t1 = clock()
            sched.stats()
            t2 = clock()
            out["after 100 ms"].append((t1 - t0) / 1e3)
            out["unchanged"].append((t2 - t1) / 1e3)
        vt.close()
    return out


def main() -> None:
    """Measure and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--tasks", type=int, nargs="+", default=[1, 100])
    args = parser.parse_args()
    print(f"Python {platform.python_version()}, {args.rounds} rounds; µs of thread CPU time")
    print(f"{'tasks':>5s} {'case':14s} {'per call':>9s} {'p25':>8s} {'p75':>8s} {'per task':>9s}")
    for n in args.tasks:
        for case, xs in asyncio.run(measure(n, args.rounds)).items():
            q = statistics.quantiles(xs, n=4)
            med = statistics.median(xs)
            print(f"{n:5d} {case:14s} {med:9.0f} {q[0]:8.0f} {q[2]:8.0f} {med / n:9.1f}")


if __name__ == "__main__":
    main()
