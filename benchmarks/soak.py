"""Soak: a long GRID run, and whether time and memory both stay flat.

    python benchmarks/soak.py [--cycles 600000] [--period 1ms] [--loop auto] [--json FILE]

Runs one no-op 1 kHz task (the default is 600 000 cycles: 10 minutes) with the
real timer and the scheduler's own telemetry, logging a ``cycle_window`` every
10 s to a JSON-lines file, and reports |final lateness|, drift, p99.9 lateness,
skipped slots, and memory growth from the end of the first window to the end:
RSS (from /proc) and the Python heap, as allocated blocks (by default) or as
bytes traced by tracemalloc (``--tracemalloc``). Tracing every allocation makes
the batched accounting several times slower, enough to skip slots, so it is off
by default. The pass mark for memory is < 1 MiB of RSS growth (and of traced
growth, with ``--tracemalloc``). ``gridtick audit`` can check the log it leaves.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tracemalloc
from pathlib import Path
from typing import Any

import structlog

import gridtick
from gridtick._cli._units import parse_duration_ns


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def heap_now(traced: bool) -> int:
    """Traced bytes (tracemalloc on), else allocated blocks of the Python allocator."""
    return tracemalloc.get_traced_memory()[0] if traced else sys.getallocatedblocks()


def soak(cycles: int, period_ns: int, loop: str, log_path: Path, traced: bool) -> dict[str, Any]:
    samples: list[tuple[int, int, int]] = []  # (cycle, rss, heap)
    with log_path.open("w") as log_file:
        logger = structlog.wrap_logger(
            structlog.WriteLogger(log_file),
            processors=[
                structlog.processors.add_log_level,
                structlog.processors.format_exc_info,
                structlog.processors.JSONRenderer(),
            ],
        )
        sched = gridtick.Scheduler(logger=logger, log_window=10.0)
        done = [0]

        async def tick() -> None:
            done[0] += 1

        sched.add_cyclic(tick, period_ns=period_ns, name="soak")

        async def sample() -> None:
            while True:
                await asyncio.sleep(10)
                samples.append((done[0], rss_bytes(), heap_now(traced)))

        async def main() -> None:
            sampler = asyncio.get_running_loop().create_task(sample())
            try:
                await sched.run(duration_ns=cycles * period_ns)
            finally:
                sampler.cancel()
            samples.append((done[0], rss_bytes(), heap_now(traced)))

        if traced:
            tracemalloc.start()
        with asyncio.Runner(loop_factory=gridtick.loop_factory(loop)) as runner:
            runner.run(main())
        if traced:
            tracemalloc.stop()
    stats = sched.stats()["soak"]
    first, last = samples[0], samples[-1]
    return {
        "cycles": stats.cycles,
        "skipped_slots": stats.skipped_slots,
        "final_lateness_ns": stats.last_lateness_ns,
        "drift_ns_per_cycle": stats.drift_ns_per_cycle,
        "lateness_ns": {
            "p50": stats.lateness.p50_ns,
            "p99": stats.lateness.p99_ns,
            "p999": stats.lateness.p999_ns,
            "max": stats.lateness.max_ns,
        },
        "rss_growth_bytes": last[1] - first[1],
        "heap_growth": last[2] - first[2],
        "heap_unit": "bytes traced" if traced else "allocated blocks",
        "samples": samples,
        "log": str(log_path),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=600_000)
    parser.add_argument("--period", default="1ms")
    parser.add_argument("--loop", default="auto", choices=["auto", "asyncio", "uvloop"])
    parser.add_argument("--log", type=Path, default=Path("soak.jsonl"))
    parser.add_argument("--json", type=Path)
    parser.add_argument(
        "--tracemalloc", action="store_true", help="measure the heap in traced bytes (slower)"
    )
    args = parser.parse_args()
    period_ns = parse_duration_ns(args.period, flag="--period")
    result = soak(args.cycles, period_ns, args.loop, args.log, args.tracemalloc)
    mib = 1024 * 1024
    print(
        f"cycles {result['cycles']}, skipped {result['skipped_slots']}, "
        f"final lateness {result['final_lateness_ns'] / 1000:.1f} µs, "
        f"drift {result['drift_ns_per_cycle']:+.3f} ns/cycle, "
        f"p50 {result['lateness_ns']['p50'] / 1000:.1f} µs, "
        f"p99.9 {result['lateness_ns']['p999'] / 1000:.1f} µs, "
        f"max {result['lateness_ns']['max'] / 1000:.1f} µs"
    )
    heap = (
        f"{result['heap_growth'] / mib:+.3f} MiB traced"
        if args.tracemalloc
        else f"{result['heap_growth']:+d} allocated blocks"
    )
    print(
        f"memory growth after the first 10 s: RSS {result['rss_growth_bytes'] / mib:+.3f} MiB, "
        f"Python heap {heap} (log: {result['log']})"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    flat = result["rss_growth_bytes"] < mib and (
        not args.tracemalloc or result["heap_growth"] < mib
    )
    return 0 if flat else 1


if __name__ == "__main__":
    sys.exit(main())
