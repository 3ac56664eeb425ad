"""Instructions per tick of the real dispatcher, for a load-independent A/B.

    valgrind --tool=callgrind python benchmarks/dispatch_ir.py one 1000
    valgrind --tool=callgrind python benchmarks/dispatch_ir.py one 6000

(instructions per tick = the difference of the two totals / 5 000; ``fanout`` for 100
tasks due per tick; ``fanout-one`` for 100 ``placement="one"`` tasks due per tick, all
owned by this replica (``replicas=`` an in-memory coordinator whose lease lives with the
process and whose background never wakes, so the count repeats; ``align=True``), to
compare with ``fanout`` (with ``--step-clock``, 200 and 700 ticks: 956 044 Ir per tick
against 940 872, +1.6 %); ``realtime`` for one task on ``timebase="realtime"``; a third
argument ``probe`` gives the timer a select probe, so the wakes' host/loop split and the
tasks' lateness split are measured too, as on asyncio). N ticks are driven synchronously
from loop callbacks, as timerfd wakes are, with an injected clock: no timer, no sleeps, so
the count repeats exactly whatever else the machine is doing. Compare two trees with
``PYTHONPATH=tree/src``.

``--time`` prints the CPU time per tick of the ticks alone (start-up and stop left out),
in-process and hot; ``bare`` is the same tick loop with no scheduler (the harness's own
cost). ``--step-clock`` makes both clocks one counter that moves on 100 ns at every read
and to the tick's instant at each tick, so a run's lateness is its place in the pass, as
on a real wake, and the count repeats exactly (by default the telemetry clock is the
real one while the grid's moves 1 ms a tick: every run looks ever earlier than its slot).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
from typing import Any

import structlog

import gridtick

P = 1_000_000


class Probe:
    """Stands in for the selector probe: a select called 200 µs after the tick, woken 20 µs
    after the next one (the split's arithmetic, every tick)."""

    call_ns = return_ns = 0

    def remove(self) -> None:
        pass


class SyncTimer:
    on_clock_step: Any = None  # a realtime master timer's step report (never called here)
    probe: Probe | None = None

    def start(self, loop: Any, on_wake: Any, first: int, interval: int) -> None:
        self.on_wake = on_wake
        self.first = first

    def rearm(self, first: int, interval: int) -> None:
        pass

    def drain(self) -> int:
        return 1

    def close(self) -> None:
        pass


async def noop() -> None:
    pass


def bare() -> None:
    pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("case", choices=["one", "fanout", "fanout-one", "realtime", "bare"])
    parser.add_argument("n", type=int, help="ticks to drive")
    parser.add_argument("probe", nargs="?", choices=["probe"], help="measure the split")
    parser.add_argument("--time", action="store_true", help="print CPU ns per tick")
    parser.add_argument("--step-clock", action="store_true", help="see the docstring")
    args = parser.parse_args()
    case, n = args.case, args.n
    clock = [1_000_000_000]
    timer = SyncTimer()
    probe = timer.probe = Probe() if args.probe else None
    log = structlog.wrap_logger(
        structlog.PrintLogger(sys.stderr),
        wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL),
    )

    def step() -> int:
        clock[0] += 100
        return clock[0]

    if args.step_clock:
        options: dict[str, Any] = {"clock": step, "telemetry_clock": step}
    else:
        options = {"clock": lambda: clock[0]}
    if case == "realtime":  # CLOCK_REALTIME read as the monotonic clock plus an offset

        class Wall:
            def now_ns(self) -> int:
                return clock[0] + 1_765_000_000 * 10**9

            def monotonic_ns(self) -> int:
                return clock[0]

        options = {"timebase": "realtime", "clock": Wall()}
    placement = "each"
    if case == "fanout-one":
        from gridtick.testing import MemoryCoordinator, MemoryStore

        class Quiet(MemoryCoordinator):
            async def changed(self, timeout: float) -> None:
                await asyncio.get_running_loop().create_future()  # until the stop

        options.update(replicas=Quiet(MemoryStore(), ttl_ns=0), align=True)
        placement = "one"
    sched = gridtick.Scheduler(**options, timer=lambda: timer, log_window=None, logger=log)
    for k in range(100 if case.startswith("fanout") else 1):
        sched.add_cyclic(noop, period_ns=P, name=f"t{k}", placement=placement)
    cpu = [0, 0]

    async def run() -> None:
        loop = asyncio.get_running_loop()
        task = loop.create_task(sched.run()) if case != "bare" else None
        await asyncio.sleep(0)
        while task is not None and not hasattr(timer, "on_wake"):  # replicas join first
            await asyncio.sleep(0)
        done = loop.create_future()
        left = [n]
        on_wake = timer.on_wake if task is not None else bare

        def tick() -> None:
            if args.step_clock:  # the tick's instant (the reads moved the clock on)
                clock[0] = timer.first + (n - left[0]) * P
            else:
                clock[0] += P
            if probe is not None:
                probe.call_ns, probe.return_ns = clock[0] - P + 200_000, clock[0] + 20_000
            on_wake()
            left[0] -= 1
            if left[0]:
                loop.call_soon(tick)
            else:
                cpu[1] = time.process_time_ns()
                done.set_result(None)

        loop.call_soon(tick)
        cpu[0] = time.process_time_ns()
        await done
        if task is not None:
            sched.stop()
            await task

    asyncio.run(run())
    if args.time:
        print(f"{(cpu[1] - cpu[0]) / n:.0f}")


if __name__ == "__main__":
    main()
