"""Bytes a ``cycle_window`` adds to the log: a 1 kHz task, 1 s windows, real time.

Runs one scheduler with one 1 ms task (a short body) for ``--seconds`` on the real
timer, renders every event as structlog's ``JSONRenderer`` writes it (event first,
then level and timestamp), and prints the size of each full window's line (the last,
partial one left out), with the median and range, and how many lateness buckets the
window's histogram held. Each round runs in a fresh process; ``--compare SRC`` adds,
interleaved, the same run of the gridtick source tree at ``SRC`` (its ``src`` folder,
put first on ``PYTHONPATH``): an A/B in one invocation, under the same load.

    python benchmarks/window_bytes.py --seconds 6 --rounds 3 --compare /tmp/base/src
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys


def _child(seconds: float) -> None:
    """One run; prints ``[line bytes, histogram buckets, cycles]`` per full window (JSON)."""
    import asyncio

    import structlog

    import gridtick

    lines: list[str] = []

    class _Sink:
        def msg(self, message: str) -> None:
            lines.append(message)

        info = debug = warning = error = msg

    logger = structlog.wrap_logger(
        _Sink(),
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            structlog.processors.JSONRenderer(),
        ],
    )
    sched = gridtick.Scheduler(name="main", logger=logger, log_window=1.0)
    sched.add_cyclic(lambda: None, period_ns=1_000_000, name="control")
    asyncio.run(sched.run(duration=seconds))
    windows = [json.loads(line) | {"_bytes": len(line) + 1} for line in lines]
    windows = [w for w in windows if w["event"] == "cycle_window"][:-1]  # the last: partial
    out = [[w["_bytes"], _buckets(w.get("lateness_hist")), w["cycles"]] for w in windows]
    print(json.dumps(out))


def _buckets(hist: list[int] | None) -> int | None:
    return None if hist is None else sum(1 for v in hist[1:] if v > 0)


def _run(seconds: float, src: str | None) -> list[list[int | None]]:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([src, *filter(None, [env.get("PYTHONPATH")])])
    argv = [sys.executable, __file__, "--child", str(seconds)]
    done = subprocess.run(argv, env=env, check=True, capture_output=True, text=True)
    result: list[list[int | None]] = json.loads(done.stdout)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--compare", metavar="SRC", help="also run the gridtick tree at SRC")
    parser.add_argument("--child", type=float, help=argparse.SUPPRESS)
    ns = parser.parse_args()
    if ns.child is not None:
        _child(ns.child)
        return 0
    trees: list[str | None] = [None] if ns.compare is None else [None, ns.compare]
    sizes: dict[str, list[int]] = {}
    buckets: dict[str, list[int]] = {}
    for r in range(ns.rounds):
        for src in trees if r % 2 == 0 else trees[::-1]:
            label = "this tree" if src is None else src
            rows = _run(ns.seconds, src)
            sizes.setdefault(label, []).extend(int(b or 0) for b, _, _ in rows)
            buckets.setdefault(label, []).extend(int(k) for _, k, _ in rows if k is not None)
            shown = [f"{b} B/{n} runs" for b, _, n in rows]
            print(f"round {r + 1} {label}: {', '.join(shown)}", flush=True)
    for label, values in sizes.items():
        held = buckets.get(label) or []
        also = (
            f", histogram buckets median {statistics.median(held):.0f} ({min(held)}..{max(held)})"
            if held
            else ""
        )
        print(
            f"{label}: {len(values)} windows, bytes per cycle_window median "
            f"{statistics.median(values):.0f} ({min(values)}..{max(values)}){also}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
