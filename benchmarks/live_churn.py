"""The live task set under load: change cost, churn beside a 1 kHz task, memory.

    python benchmarks/live_churn.py [--rounds 3] [--duration 3] [--loop asyncio|uvloop]

Real timer, each case in a fresh subprocess, rounds interleaved:

* ``cost``     10 000 tasks registered and running (2 000 of period 2 s at offsets
               0..1 999 ms, 8 000 of period 20 s): the time one ``add_cyclic`` and one
               ``remove`` take on the loop, 1 000 of each, median and p99
* ``quiet``    a 1 kHz control task alone: its p99 lateness and skipped slots
* ``churn``    the same, plus 1 000 adds and 1 000 removes per second (a task of a
               random period in 5..50 ms added and the oldest removed, every 1 ms)

then, in this process, memory: tracemalloc's traced size on a running scheduler
before, and after, adding and removing 10 000 tasks (after a collection).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import random
import statistics
import subprocess
import sys
import time
import tracemalloc
from typing import Any

import structlog

P = 1_000_000


def _null_logger() -> Any:
    return structlog.wrap_logger(
        structlog.PrintLogger(open(os.devnull, "w")),
        processors=[structlog.processors.JSONRenderer()],
    )


async def noop() -> None:
    pass


def _populate(sched: Any) -> None:
    for k in range(2000):
        sched.add_cyclic(noop, period_ns=2000 * P, offset_ns=k * P, name=f"a{k}")
    for k in range(8000):
        sched.add_cyclic(noop, period_ns=20_000 * P, name=f"b{k}")


async def case_cost() -> dict[str, Any]:
    import gridtick

    sched = gridtick.Scheduler(logger=_null_logger(), log_window=None)
    _populate(sched)
    adds: list[int] = []
    removes: list[int] = []
    async with sched:
        await asyncio.sleep(0.2)
        clock = time.perf_counter_ns
        for k in range(1000):
            t0 = clock()
            sched.add_cyclic(noop, period_ns=(5 + k % 45) * P, name=f"c{k}")
            t1 = clock()
            sched.remove(f"c{k}")
            t2 = clock()
            adds.append(t1 - t0)
            removes.append(t2 - t1)
            if k % 50 == 0:
                await asyncio.sleep(0.001)  # let ticks run between the changes
    return {
        "case": "cost",
        "add_p50_us": statistics.median(adds) / 1e3,
        "add_p99_us": sorted(adds)[989] / 1e3,
        "remove_p50_us": statistics.median(removes) / 1e3,
        "remove_p99_us": sorted(removes)[989] / 1e3,
    }


async def case_control(churn: bool, duration: float) -> dict[str, Any]:
    import gridtick

    sched = gridtick.Scheduler(logger=_null_logger(), log_window=None)
    sched.add_cyclic(noop, period_ns=P, name="control")
    names: list[str] = []
    changes = 0

    async def churner() -> None:
        # 1 000 adds and 1 000 removes per second, whatever the loop's timer resolution
        nonlocal changes
        rng = random.Random(1)
        k = 0
        t0 = time.monotonic()
        while True:
            await asyncio.sleep(0.001)
            while k < (time.monotonic() - t0) * 1000:
                name = f"p{k}"
                k += 1
                sched.add_cyclic(noop, period_ns=rng.randint(5, 50) * P, name=name)
                names.append(name)
                changes += 1
                if len(names) > 20:
                    sched.remove(names.pop(0))
                    changes += 1

    async with sched:
        task = asyncio.get_running_loop().create_task(churner()) if churn else None
        await asyncio.sleep(duration)
        if task is not None:
            task.cancel()
    stats = sched.stats()["control"]
    return {
        "case": "churn" if churn else "quiet",
        "p50_us": stats.lateness.p50_ns / 1e3,
        "p99_us": stats.lateness.p99_ns / 1e3,
        "skipped": stats.skipped_slots,
        "cycles": stats.cycles,
        "changes_per_s": changes / duration,
    }


def memory() -> dict[str, float]:
    import gridtick

    async def main() -> dict[str, float]:
        sched = gridtick.Scheduler(logger=_null_logger(), log_window=None)
        sched.add_cyclic(noop, period_ns=P, name="control")
        async with sched:
            await asyncio.sleep(0.1)
            gc.collect()
            base = tracemalloc.get_traced_memory()[0]
            for k in range(10_000):
                sched.add_cyclic(noop, period_ns=(5 + k % 45) * P, name=f"t{k}")
            await asyncio.sleep(0.1)
            full = tracemalloc.get_traced_memory()[0]
            for k in range(10_000):
                sched.remove(f"t{k}")
            await asyncio.sleep(0.1)
            gc.collect()
            after = tracemalloc.get_traced_memory()[0]
        return {"base_kib": base / 1024, "full_kib": full / 1024, "after_kib": after / 1024}

    tracemalloc.start()
    try:
        return asyncio.run(main())
    finally:
        tracemalloc.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--duration", type=float, default=3.0)
    parser.add_argument("--loop", default="asyncio", choices=["asyncio", "uvloop"])
    parser.add_argument("--case", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        if args.loop == "uvloop":
            import uvloop

            asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
        if args.case == "cost":
            result = asyncio.run(case_cost())
        else:
            result = asyncio.run(case_control(args.case == "churn", args.duration))
        print(json.dumps(result))
        return
    results: dict[str, list[dict[str, Any]]] = {}
    for r in range(args.rounds):
        order = ["quiet", "churn", "cost"] if r % 2 == 0 else ["churn", "quiet", "cost"]
        for name in order:
            proc = subprocess.run(
                [sys.executable, __file__, "--case", name, "--loop", args.loop,
                 "--duration", str(args.duration)],
                capture_output=True, text=True, check=True,
            )  # fmt: skip
            results.setdefault(name, []).append(json.loads(proc.stdout))
    med = statistics.median
    cost = results["cost"]
    print(f"change cost with 10 000 tasks ({args.loop}, median of {args.rounds} rounds, µs):")
    for key in ("add_p50_us", "add_p99_us", "remove_p50_us", "remove_p99_us"):
        values = [c[key] for c in cost]
        print(f"  {key:14s} {med(values):7.1f}   rounds {' '.join(f'{v:.1f}' for v in values)}")
    print(f"1 kHz control task, {args.duration:g} s per run ({args.loop}):")
    for name in ("quiet", "churn"):
        rows = results[name]
        p99 = [x["p99_us"] for x in rows]
        skipped = [x["skipped"] for x in rows]
        rate = med([x["changes_per_s"] for x in rows])
        print(
            f"  {name:6s} p99 {med(p99):7.1f} µs (rounds {' '.join(f'{v:.0f}' for v in p99)})  "
            f"skipped {med(skipped):.0f} (rounds {' '.join(map(str, skipped))})  "
            f"changes/s {rate:.0f}"
        )
    ratios = [
        c["p99_us"] / q["p99_us"] for c, q in zip(results["churn"], results["quiet"], strict=True)
    ]
    print(f"  churn/quiet p99 per round: {' '.join(f'{x:.2f}' for x in ratios)}")
    mem = memory()
    print(
        f"memory (tracemalloc): {mem['base_kib']:.0f} KiB before, {mem['full_kib']:.0f} KiB "
        f"with 10 000 tasks added, {mem['after_kib']:.0f} KiB after removing them "
        f"({mem['after_kib'] - mem['base_kib']:+.1f} KiB)"
    )


if __name__ == "__main__":
    main()
