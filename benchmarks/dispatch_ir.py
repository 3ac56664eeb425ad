"""Instructions per tick of the real dispatcher, for a load-independent A/B.

    valgrind --tool=callgrind python benchmarks/dispatch_ir.py one 1000
    valgrind --tool=callgrind python benchmarks/dispatch_ir.py one 6000

(instructions per tick = the difference of the two totals / 5 000; ``fanout`` for 100
tasks due per tick; ``realtime`` for one task on ``timebase="realtime"``). N ticks are
driven synchronously from loop callbacks, as timerfd wakes are, with an injected clock:
no timer, no sleeps, so the count repeats exactly whatever else the machine is doing.
Compare two trees with ``PYTHONPATH=tree/src``.
"""

from __future__ import annotations

import asyncio
import logging
import sys
from typing import Any

import structlog

import gridtick

P = 1_000_000


class SyncTimer:
    on_clock_step: Any = None  # a realtime master timer's step report (never called here)

    def start(self, loop: Any, on_wake: Any, first: int, interval: int) -> None:
        self.on_wake = on_wake

    def rearm(self, first: int, interval: int) -> None:
        pass

    def drain(self) -> int:
        return 1

    def close(self) -> None:
        pass


async def noop() -> None:
    pass


def main() -> None:
    case, n = sys.argv[1], int(sys.argv[2])
    clock = [1_000_000_000]
    timer = SyncTimer()
    log = structlog.wrap_logger(
        structlog.PrintLogger(sys.stderr),
        wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL),
    )
    options: dict[str, Any] = {"clock": lambda: clock[0]}
    if case == "realtime":  # CLOCK_REALTIME read as the monotonic clock plus an offset

        class Wall:
            def now_ns(self) -> int:
                return clock[0] + 1_765_000_000 * 10**9

            def monotonic_ns(self) -> int:
                return clock[0]

        options = {"timebase": "realtime", "clock": Wall()}
    sched = gridtick.Scheduler(**options, timer=lambda: timer, log_window=None, logger=log)
    for k in range(100 if case == "fanout" else 1):
        sched.add_cyclic(noop, period_ns=P, name=f"t{k}")

    async def run() -> None:
        loop = asyncio.get_running_loop()
        task = loop.create_task(sched.run())
        await asyncio.sleep(0)
        done = loop.create_future()
        left = [n]

        def tick() -> None:
            clock[0] += P
            timer.on_wake()
            left[0] -= 1
            if left[0]:
                loop.call_soon(tick)
            else:
                done.set_result(None)

        loop.call_soon(tick)
        await done
        sched.stop()
        await task

    asyncio.run(run())


if __name__ == "__main__":
    main()
