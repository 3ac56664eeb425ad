"""Scaling and memory of the dispatcher, side by side in one run.

    python benchmarks/scale.py [--duration 5] [--warmup 2.5] [--loop asyncio|uvloop]

Real timer, 1 ms base period, each case in a fresh subprocess, interleaved:

* ``raw``      a bare timerfd + add_reader loop (the floor)
* ``one``      one no-op coroutine task
* ``fanout``   100 no-op coroutine tasks due every tick (one lattice)
* ``many``     10 000 registered tasks: 2 000 of period 2 s at offsets 0..1 999 ms, so
               exactly one is due per tick, a different one each time, and 8 000 more
               of period 20 s that stay idle (take_due must not scan them)

CPU is counted from ``--warmup`` seconds after the start (default 2.5 s, past every
task's first run) to the end, so start-up and first runs are left out.

then, in this process, memory: 100 000 dispatches of one task through the real
dispatcher driven by a synchronous fake timer, tracemalloc growth between cycle
10 000 and 100 000, and the footprint of a registered task.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import subprocess
import sys
import time
import tracemalloc
from typing import Any

P = 1_000_000


def case(name: str, loop_name: str, duration: float, warmup: float) -> dict[str, Any]:
    import gridtick
    from gridtick._wake._timer import TimerFd

    factory = gridtick.loop_factory(loop_name)

    async def noop() -> None:
        pass

    async def run_raw() -> int:
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        timer = TimerFd()
        ticks = [0]
        n = int(duration * 1000)

        def on_readable() -> None:
            k = timer.read_expirations()
            if k:
                ticks[0] += k
                if ticks[0] >= n and not done.done():
                    done.set_result(None)

        timer.arm_absolute(time.monotonic_ns() + P, P)
        loop.add_reader(timer.fileno(), on_readable)
        await done
        loop.remove_reader(timer.fileno())
        timer.close()
        return ticks[0]

    sched = gridtick.Scheduler(log_window=None, logger=_null_logger())
    if name == "one":
        sched.add_cyclic(noop, period_ns=P, name="t")
    elif name == "fanout":
        for i in range(100):
            sched.add_cyclic(noop, period_ns=P, name=f"t{i}")
    elif name == "many":
        for i in range(2_000):
            sched.add_cyclic(noop, period_ns=2_000 * P, offset_ns=i * P, name=f"t{i}")
        for i in range(8_000):
            sched.add_cyclic(noop, period_ns=20_000 * P, offset_ns=i * P, name=f"idle{i}")

    marks: list[int] = []

    async def measured(coro: Any) -> Any:
        loop = asyncio.get_running_loop()
        loop.call_later(warmup, lambda: marks.append(time.process_time_ns()))
        return await coro

    gc.collect()
    gc.freeze()
    with asyncio.Runner(loop_factory=factory) as runner:
        if name == "raw":
            runner.run(measured(run_raw()))
        else:
            runner.run(measured(sched.run(duration=duration)))
    cpu = time.process_time_ns() - marks[0]
    ticks = round((duration - warmup) * 1000)
    dispatches = sum(s.cycles for s in sched.stats().values())
    return {"case": name, "ticks": ticks, "dispatches": dispatches, "cpu_ns_per_tick": cpu / ticks}


def _null_logger() -> Any:
    import logging

    import structlog

    return structlog.wrap_logger(
        structlog.PrintLogger(open(os.devnull, "w")),
        wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL),
    )


def memory() -> dict[str, float]:
    import gridtick

    class SyncTimer:
        def start(self, loop: Any, on_wake: Any, first: int, interval: int) -> None:
            self.on_wake = on_wake

        def drain(self) -> int:
            return 1

        def close(self) -> None:
            pass

    clock = [1_000_000_000]
    timer = SyncTimer()
    sched = gridtick.Scheduler(
        clock=lambda: clock[0], timer=lambda: timer, log_window=1.0, logger=_null_logger()
    )

    async def noop() -> None:
        pass

    sched.add_cyclic(noop, period_ns=P, name="t")
    out: dict[str, float] = {}

    async def main() -> None:
        loop = asyncio.get_running_loop()
        run = loop.create_task(sched.run())
        await asyncio.sleep(0)
        done = loop.create_future()
        cycles = [0]

        def ticks() -> None:  # from a loop callback, as a timerfd wake is
            for _ in range(100):
                clock[0] += P
                timer.on_wake()
            cycles[0] += 100
            if cycles[0] == 10_000:
                gc.collect()
                out["traced_at_10k_kib"] = tracemalloc.get_traced_memory()[0] / 1024
            if cycles[0] >= 100_000:
                done.set_result(None)
            else:
                loop.call_soon(ticks)  # folds and log flushes run in between, as between ticks

        tracemalloc.start()
        loop.call_soon(ticks)
        await done
        gc.collect()
        out["traced_at_100k_kib"] = tracemalloc.get_traced_memory()[0] / 1024
        tracemalloc.stop()
        assert sched.stats()["t"].cycles == 100_000
        assert sched.stats()["t"].faults == 0
        sched.stop()
        await run

    asyncio.run(main())
    out["growth_kib"] = out["traced_at_100k_kib"] - out["traced_at_10k_kib"]

    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    many = gridtick.Scheduler(logger=_null_logger())
    for i in range(1000):
        many.add_cyclic(noop, period_ns=P, name=f"t{i}")
    out["bytes_per_registered_task"] = (tracemalloc.get_traced_memory()[0] - before) / 1000
    tracemalloc.stop()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--warmup", type=float, default=2.5)
    parser.add_argument("--loop", default="asyncio", choices=["asyncio", "uvloop"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--case", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.case:
        print(json.dumps(case(args.case, args.loop, args.duration, args.warmup)))
        return
    results: dict[str, list[float]] = {}
    for _ in range(args.rounds):
        for name in ("raw", "one", "fanout", "many"):
            proc = subprocess.run(
                [sys.executable, __file__, "--case", name, "--loop", args.loop,
                 "--duration", str(args.duration), "--warmup", str(args.warmup)],
                capture_output=True, text=True, check=True,
            )  # fmt: skip
            results.setdefault(name, []).append(json.loads(proc.stdout)["cpu_ns_per_tick"])
    best = {name: min(values) / 1000 for name, values in results.items()}
    print(f"CPU per 1 ms tick ({args.loop}, best of {args.rounds} rounds, µs):")
    for name, value in best.items():
        print(f"  {name:7s} {value:8.1f}")
    per_task = (best["fanout"] - best["raw"]) / 100
    marginal = (best["fanout"] - best["one"]) / 99
    print(f"fan-out: {per_task:.2f} µs per task dispatch (above raw), marginal {marginal:.2f} µs")
    print(f"many/one per-tick ratio: {best['many'] / best['one']:.2f}")
    mem = memory()
    print(
        f"memory: {mem['traced_at_10k_kib']:.0f} KiB traced at cycle 10 000, "
        f"{mem['traced_at_100k_kib']:.0f} KiB at 100 000 (growth {mem['growth_kib']:+.1f} KiB); "
        f"{mem['bytes_per_registered_task']:.0f} B per registered task before it runs"
    )


if __name__ == "__main__":
    main()
