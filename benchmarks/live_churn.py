"""The live task set under load: change cost, churn beside a 1 kHz task, memory.

    python benchmarks/live_churn.py [--rounds 5] [--duration 2] [--loop asyncio|uvloop]
                                    [--priority N] [--cpus 1]

Real timer, each case in a fresh subprocess, rounds interleaved:

* ``cost``     10 000 tasks registered and running (2 000 of period 2 s at offsets
               0..1 999 ms, 8 000 of period 20 s): the time one ``add_cyclic`` and one
               ``remove`` take on the loop, 1 000 of each, median and p99
* ``quiet``    a 1 kHz control task beside 20 pollers of random periods in 5..50 ms,
               registered once: the control task's p99 lateness and skipped slots
* ``quiet2``   ``quiet`` again: the A/A pair, so the spread between two identical runs
               (the machine's noise) is measured in the same rounds as the A/B pair
* ``churn``    the same, but the pollers are replaced at 1 000 adds and 1 000 removes
               per second (a 1 kHz task half-way between the control task's slots adds
               a poller and removes the oldest; in ``quiet`` it does nothing): so the
               difference is the cost of the changes, not of the pollers' runs

then, in this process, memory: tracemalloc's traced size on a running scheduler
before, and after, adding and removing 10 000 tasks, twice (each time after the log
events and changes left behind are written, and a collection): a leak grows from the
first cycle to the second, the tables of dicts that once held 10 000 entries do not.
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
SETTLE_S = 2.5  # the memory case's wait before its baseline and after the removals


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


async def case_control(
    churn: bool, duration: float, gc_mode: str, priority: int | None, cpus: list[int] | None
) -> dict[str, Any]:
    import gridtick

    sched = gridtick.Scheduler(
        logger=_null_logger(), log_window=None, gc=gc_mode, priority=priority, cpus=cpus
    )
    sched.add_cyclic(noop, period_ns=P, name="control")
    rng = random.Random(2)
    names = [f"s{k}" for k in range(20)]
    for name in names:
        sched.add_cyclic(noop, period_ns=rng.randint(5, 50) * P, name=name)
    changes = 0
    added = 0

    def changer() -> None:
        # Half-way between the control task's slots, every 1 ms: one poller added and
        # the oldest removed (churn), or nothing (quiet). The changes a body asks for are
        # applied right after its pass, so they are spread as evenly as requests would be.
        nonlocal changes, added
        if not churn:
            return
        name = f"p{added}"
        added += 1
        sched.add_cyclic(noop, period_ns=rng.randint(5, 50) * P, name=name)
        names.append(name)
        sched.remove(names.pop(0))
        changes += 2

    sched.add_cyclic(changer, period_ns=P, offset_ns=P // 2, name="changer", group="changes")
    async with sched:
        cpu0 = time.thread_time_ns()  # the loop's thread: the work the set costs it
        await asyncio.sleep(duration)
        cpu = time.thread_time_ns() - cpu0
    stats = sched.stats()["control"]
    return {
        "p50_us": stats.lateness.p50_ns / 1e3,
        "p99_us": stats.lateness.p99_ns / 1e3,
        "skipped": stats.skipped_slots,
        "cycles": stats.cycles,
        "changes_per_s": changes / duration,
        "cpu_ms": cpu / 1e6,
    }


def memory() -> dict[str, float]:
    import gridtick

    def backlog(sched: Any) -> int:
        # What is still to be done after the changes: held changes and queued log events
        # (the 20 000 task_added/task_removed/slot_skipped events of a cycle are written
        # while the grid leaves time, a few seconds at 1 kHz, not at once).
        return len(sched._changes) + len(sched._events._queue) + len(sched._background.postponed)

    async def settle(sched: Any) -> tuple[int, float]:
        t0 = time.monotonic()
        await asyncio.sleep(SETTLE_S)
        while backlog(sched) and time.monotonic() - t0 < 60:
            await asyncio.sleep(0.05)
        gc.collect()
        return tracemalloc.get_traced_memory()[0], time.monotonic() - t0

    async def main() -> dict[str, float]:
        sched = gridtick.Scheduler(logger=_null_logger(), log_window=None)
        sched.add_cyclic(noop, period_ns=P, name="control")
        out: dict[str, float] = {}
        async with sched:
            # The baseline in the steady state: the wake journal and the fold buffers
            # have reached their working size (they fill and trim every ~2 s at 1 kHz).
            base, _ = await settle(sched)
            out["base_kib"] = base / 1024
            for cycle in (1, 2):  # a leak grows cycle by cycle; a dict's table does not
                for k in range(10_000):
                    sched.add_cyclic(noop, period_ns=(5 + k % 45) * P, name=f"t{k}")
                await asyncio.sleep(0.1)
                out[f"full{cycle}_kib"] = tracemalloc.get_traced_memory()[0] / 1024
                for k in range(10_000):
                    sched.remove(f"t{k}")
                after, waited = await settle(sched)
                out[f"after{cycle}_kib"] = after / 1024
                out[f"settle{cycle}_s"] = waited
                out[f"backlog{cycle}"] = backlog(sched)
        return out

    tracemalloc.start()
    try:
        return asyncio.run(main())
    finally:
        tracemalloc.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--duration", type=float, default=2.0)
    parser.add_argument("--priority", type=int, help="Scheduler(priority=) for the control runs")
    parser.add_argument("--cpus", help="Scheduler(cpus=), comma-separated")
    parser.add_argument("--loop", default="asyncio", choices=["asyncio", "uvloop"])
    parser.add_argument("--gc", default="auto", choices=["auto", "idle"], help="Scheduler(gc=)")
    parser.add_argument(
        "--compare",
        metavar="SRC",
        help="A/B: also run every case with this tree's src on the path first (A), rounds "
        "interleaved with this tree's (B)",
    )
    parser.add_argument("--case", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        if args.loop == "uvloop":
            import uvloop

            asyncio.set_event_loop_policy(uvloop.EventLoopPolicy())
        if args.case == "cost":
            result = asyncio.run(case_cost())
        elif args.case == "memory":
            result = memory()
        else:
            cpus = [int(c) for c in args.cpus.split(",")] if args.cpus else None
            churn = args.case == "churn"
            result = asyncio.run(case_control(churn, args.duration, args.gc, args.priority, cpus))
        print(json.dumps({"case": args.case, **result}))
        return
    trees = {"": None} if args.compare is None else {"A": args.compare, "B": None}
    results: dict[str, dict[str, list[dict[str, Any]]]] = {tree: {} for tree in trees}
    for r in range(args.rounds):
        order = ["quiet", "churn", "quiet2"] if r % 2 == 0 else ["quiet2", "churn", "quiet"]
        labels = list(trees) if r % 2 == 0 else list(trees)[::-1]  # A B, then B A
        for label in labels:
            for name in [*order, "cost"]:
                results[label].setdefault(name, []).append(_run_case(args, name, trees[label]))
    for label in trees:
        if label:
            shown = args.compare if label == "A" else "this tree"
            print(f"== {label}: {shown}")
        _report(args, results[label], _run_case(args, "memory", trees[label]))
    if args.compare is not None:
        a, b = results["A"]["churn"], results["B"]["churn"]
        ratio = [y["p99_us"] / x["p99_us"] for x, y in zip(a, b, strict=True)]
        print(
            f"churn p99 B/A per round: {' '.join(f'{x:.2f}' for x in ratio)}"
            f"   median {statistics.median(ratio):.2f}"
        )


def _run_case(args: argparse.Namespace, name: str, src: str | None) -> dict[str, Any]:
    """One case in a fresh process; ``src``: another tree's ``src`` on the path first."""
    extra = ["--priority", str(args.priority)] if args.priority is not None else []
    extra += ["--cpus", args.cpus] if args.cpus else []
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    proc = subprocess.run(
        [sys.executable, __file__, "--case", name, "--loop", args.loop,
         "--duration", str(args.duration), "--gc", args.gc, *extra],
        capture_output=True, text=True, check=True, env=env,
    )  # fmt: skip
    return dict(json.loads(proc.stdout))


def _report(
    args: argparse.Namespace, results: dict[str, list[dict[str, Any]]], mem: dict[str, Any]
) -> None:
    med = statistics.median
    cost = results["cost"]
    print(f"change cost with 10 000 tasks ({args.loop}, median of {args.rounds} rounds, µs):")
    for key in ("add_p50_us", "add_p99_us", "remove_p50_us", "remove_p99_us"):
        values = [c[key] for c in cost]
        print(f"  {key:14s} {med(values):7.1f}   rounds {' '.join(f'{v:.1f}' for v in values)}")
    prio = f", priority={args.priority}" if args.priority is not None else ""
    print(f"1 kHz control task, {args.duration:g} s per run ({args.loop}, gc={args.gc}{prio}):")
    for name in ("quiet", "quiet2", "churn"):
        rows = results[name]
        p99 = [x["p99_us"] for x in rows]
        skipped = [x["skipped"] for x in rows]
        rate = med([x["changes_per_s"] for x in rows])
        print(
            f"  {name:6s} p99 {med(p99):7.1f} µs (rounds {' '.join(f'{v:.0f}' for v in p99)})  "
            f"skipped {med(skipped):.0f} (rounds {' '.join(map(str, skipped))})  "
            f"changes/s {rate:.0f}"
        )
    # Per round: churn against the mean of the two quiet runs beside it (A/B), and the
    # two quiet runs against each other (A/A, the noise the A/B ratio is judged by);
    # the loop's CPU time per change, churn minus the mean of the two quiet runs.
    ab, aa, per_change = [], [], []
    for c, q1, q2 in zip(results["churn"], results["quiet"], results["quiet2"], strict=True):
        ab.append(c["p99_us"] / ((q1["p99_us"] + q2["p99_us"]) / 2))
        aa.append(max(q1["p99_us"], q2["p99_us"]) / min(q1["p99_us"], q2["p99_us"]))
        changes = max(c["changes_per_s"] * args.duration, 1)
        per_change.append((c["cpu_ms"] - (q1["cpu_ms"] + q2["cpu_ms"]) / 2) * 1e3 / changes)
    print(f"  churn/quiet p99 per round (A/B): {' '.join(f'{x:.2f}' for x in ab)}"
          f"   median {med(ab):.2f}")  # fmt: skip
    print(f"  quiet/quiet2 p99 per round (A/A, larger/smaller): "
          f"{' '.join(f'{x:.2f}' for x in aa)}   median {med(aa):.2f}")  # fmt: skip
    print(f"  loop CPU per change (churn - quiet): {med(per_change):.1f} µs"
          f"   rounds {' '.join(f'{x:.1f}' for x in per_change)}")  # fmt: skip
    print(f"memory (tracemalloc): {mem['base_kib']:.0f} KiB before")
    for c in (1, 2):
        print(
            f"  cycle {c}: {mem[f'full{c}_kib']:.0f} KiB with 10 000 tasks added, "
            f"{mem[f'after{c}_kib']:.0f} KiB after removing them "
            f"({mem[f'after{c}_kib'] - mem['base_kib']:+.1f} KiB; backlog written in "
            f"{mem[f'settle{c}_s']:.1f} s, {mem[f'backlog{c}']:.0f} left)"
        )


if __name__ == "__main__":
    main()
