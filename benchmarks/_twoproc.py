"""Shared parts of the two-process phase benchmarks (``align_offset``, ``realtime_phase``).

Each benchmark starts two copies of itself as children, the second a little after
the first; each child runs one 1 ms GRID task that stamps its starts and prints
one JSON object. What is common: the quiet logger, running the scheduler and
dumping its figures, starting the pair and reading it back, and a percentile.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from typing import Any

P = 1_000_000  # the task's period, ns


def quiet_logger() -> Any:
    """A structlog logger that drops everything (the children print only JSON)."""
    import logging

    import structlog

    return structlog.wrap_logger(
        structlog.ReturnLogger(),
        wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL),
    )


def run_and_dump(sched: Any, loop_name: str, duration: float, **fields: Any) -> None:
    """Run ``sched`` (one task ``t``) for ``duration`` s; its figures and ``fields`` as JSON."""
    import asyncio
    import gc

    import gridtick

    gc.collect()
    gc.freeze()
    with asyncio.Runner(loop_factory=gridtick.loop_factory(loop_name)) as runner:
        runner.run(sched.run(duration=duration))
    stats = sched.stats()["t"]
    fields |= {
        "epoch_ns": sched.epoch_ns,
        "skipped": stats.skipped_slots,
        "lateness_p50_ns": stats.lateness.p50_ns,
        "lateness_p99_ns": stats.lateness.p99_ns,
    }
    json.dump(fields, sys.stdout)


def pair(cmd: list[str], duration: float, stagger: float) -> list[dict[str, Any]]:
    """Run ``cmd`` twice, the second ``stagger`` s after the first; their JSON results."""
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE)
    time.sleep(stagger)
    second = subprocess.Popen(cmd, stdout=subprocess.PIPE)
    results = []
    for proc in (first, second):
        out, _ = proc.communicate(timeout=duration + 60)
        if proc.returncode:
            raise SystemExit(f"child {proc.pid} failed with exit code {proc.returncode}")
        results.append(json.loads(out))
    return results


def percentile(values: list[int], q: float) -> int:
    """Nearest-rank percentile of ``values`` (q in 0..100)."""
    ordered = sorted(values)
    if not ordered:
        return 0
    rank = max(1, -(-len(ordered) * q // 100))
    return ordered[int(rank) - 1]
