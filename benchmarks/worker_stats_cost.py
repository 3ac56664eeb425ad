"""What streaming statistics costs a ``gridtick.Worker``'s child at 1 kHz.

Interleaved rounds of the same child (one 1 ms task, asyncio loop) with the
statistics stream on (``stats_interval``, default 100 ms) and off (``None``):
the child's CPU time per second of dispatch (start-up excluded), and the CPU the stream itself
measured (``stats_stream_cpu_ns`` of ``worker_stopped``), and the task's p99
lateness. Prints medians and the spread over rounds.

    python benchmarks/worker_stats_cost.py [--rounds 5] [--seconds 4] [--tasks 1]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
from pathlib import Path
from typing import Any

import gridtick

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # worker_targets


class Capture:
    """A structlog-shaped logger keeping the parent's worker_stopped events."""

    def __init__(self) -> None:
        self.stopped: list[dict[str, Any]] = []

    def bind(self, **_: object) -> Capture:
        return self

    def info(self, event: str, **fields: Any) -> None:
        if event == "worker_stopped":
            self.stopped.append(fields)

    def _drop(self, *_: object, **__: object) -> None:
        pass

    debug = warning = error = critical = _drop


async def one(interval: float | None, seconds: float, tasks: int) -> dict[str, Any]:
    log = Capture()
    worker = gridtick.Worker(
        "worker_targets:ticking",
        kwargs={"tasks": tasks},
        stats_interval=interval,
        logger=log,
        loop="asyncio",
        duration=seconds,
    )
    await worker.start()
    await worker.wait()
    return {**log.stopped[-1], "p99_ns": worker.stats()["t0"].lateness.p99_ns}


async def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--tasks", type=int, default=1)
    parser.add_argument("--interval", type=float, default=0.1)
    args = parser.parse_args()
    on: list[float] = []
    off: list[float] = []
    stream: list[float] = []
    p99_on: list[float] = []
    p99_off: list[float] = []
    for _ in range(args.rounds):
        a = await one(args.interval, args.seconds, args.tasks)
        b = await one(None, args.seconds, args.tasks)
        on.append(a["run_cpu_ns"] / args.seconds / 1e7)  # % of a core
        off.append(b["run_cpu_ns"] / args.seconds / 1e7)
        stream.append(a["stats_stream_cpu_ns"] / args.seconds / 1e7)
        p99_on.append(a["p99_ns"] / 1e3)
        p99_off.append(b["p99_ns"] / 1e3)
        print(
            f"round: on {on[-1]:.2f} %  off {off[-1]:.2f} %  stream itself {stream[-1]:.2f} % "
            f"({a['stats_snapshots']} snapshots); lateness p99 on {p99_on[-1]:.0f} µs, "
            f"off {p99_off[-1]:.0f} µs"
        )
    diffs = [x - y for x, y in zip(on, off, strict=True)]
    print(
        f"child CPU, % of a core, median [min, max] over {args.rounds} rounds, "
        f"{args.tasks} task(s) at 1 kHz, snapshot every {args.interval * 1e3:g} ms:\n"
        f"  stream on  {statistics.median(on):.2f} [{min(on):.2f}, {max(on):.2f}]\n"
        f"  stream off {statistics.median(off):.2f} [{min(off):.2f}, {max(off):.2f}]\n"
        f"  on - off   {statistics.median(diffs):.2f} [{min(diffs):.2f}, {max(diffs):.2f}]\n"
        f"  stream itself {statistics.median(stream):.2f} [{min(stream):.2f}, {max(stream):.2f}]\n"
        f"t0 lateness p99, µs: stream on {statistics.median(p99_on):.0f} "
        f"[{min(p99_on):.0f}, {max(p99_on):.0f}], off {statistics.median(p99_off):.0f} "
        f"[{min(p99_off):.0f}, {max(p99_off):.0f}]"
    )


if __name__ == "__main__":
    asyncio.run(main())
