"""The smallest gridtick program: one 1 kHz task, then its timing statistics.

A cyclic ``async def`` task receives a ``gridtick.Cycle`` each run. Here it
generates a 5 Hz sine from ``cycle.slot`` (the grid slot, so the signal's
time base has no jitter even when a wake is late). ``gridtick.run`` runs the
scheduler in a fresh event loop (uvloop when installed), stops it after
``--duration`` seconds or on Ctrl-C, and returns each task's ``TaskStats``.

Run::

    python examples/minimal.py                 # 3 s
    python examples/minimal.py --duration 10 --loop asyncio
"""

from __future__ import annotations

import argparse
import math

import gridtick

PERIOD_S = 0.001  # 1 kHz


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=3.0, help="seconds (default 3)")
    parser.add_argument("--loop", choices=["auto", "asyncio", "uvloop"], default="auto")
    args = parser.parse_args()

    sched = gridtick.Scheduler()
    signal_value = 0.0

    @sched.cyclic(period=PERIOD_S, name="sine")
    async def sine(cycle: gridtick.Cycle) -> None:
        nonlocal signal_value
        t = cycle.slot * PERIOD_S  # grid time: exact, whatever the wake-up jitter
        signal_value = math.sin(2 * math.pi * 5.0 * t)

    stats = gridtick.run(sched, duration=args.duration, loop=args.loop)
    print(gridtick.format_stats(stats))
    print(f"last value: {signal_value:+.3f}")


if __name__ == "__main__":
    main()
