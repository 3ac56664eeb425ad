"""benchmarks/service_load.py, short: a Worker keeps its 1 kHz grid beside a loaded aiohttp API."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.realtime

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "service_load.py"
CLIENTS = 16
SECONDS = 3.0
PRIORITY = 50
KEEP_WITH_PRIORITY = 0.95  # the figure: 1 slot of ~4 000 skipped
KEEP_WITHOUT_PRIORITY = 0.50  # the issue's: ~3 % skipped; the shared loop there kept 25 %


def fifo_permitted() -> bool:
    """Whether this process may put a thread under SCHED_FIFO (tried in a throwaway thread)."""
    allowed: list[bool] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (PermissionError, OSError):
            allowed.append(False)
        else:
            allowed.append(True)

    thread = threading.Thread(target=attempt)
    thread.start()
    thread.join()
    return allowed == [True]


def one_run(setup: str, priority: int | None) -> dict[str, Any]:
    """One run of the benchmark in a fresh process, as its rounds do: the parsed result."""
    cmd = [sys.executable, str(BENCH), "--one", setup, "--clients", str(CLIENTS)]
    cmd += ["--duration", str(SECONDS)]
    if priority is not None:
        cmd += ["--priority", str(priority)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    assert len(lines) == 1, proc.stdout + proc.stderr
    result: dict[str, Any] = json.loads(lines[0].removeprefix("RESULT "))
    return result


def describe(r: dict[str, Any]) -> str:
    return (
        f"{r['setup']}{' + FIFO ' + str(r['priority']) if r['priority'] else ''}, "
        f"{r['clients']} clients: p50 {r['p50_ns'] / 1e3:.0f} µs, p99 {r['p99_ns'] / 1e3:.0f} µs, "
        f"p99.9 {r['p999_ns'] / 1e3:.0f} µs, skipped {r['skipped']} of {r['slots']} slots, "
        f"{r['req_per_s']:.0f} req/s"
    )


def test_worker_keeps_its_slots_under_load(capsys: pytest.CaptureFixture[str]) -> None:
    """16 clients: the Worker task keeps >= 95 % of slots (50 % without FIFO); shared shown."""
    priority = PRIORITY if fifo_permitted() else None
    worker = one_run("process", priority)
    shared = one_run("shared", None)
    with capsys.disabled():
        print(f"\n  service load ({SECONDS:g} s): {describe(worker)}")
        print(f"  service load ({SECONDS:g} s): {describe(shared)} (reported, not asserted)")

    assert worker["status"] == "ok", worker
    assert worker["setup"] == "process"
    assert worker["priority"] == priority
    assert worker["req_per_s"] > 50  # the service was under load while the task ran
    expected_slots = SECONDS * 1000
    assert 0.9 * expected_slots <= worker["slots"] <= 1.1 * expected_slots + 200
    kept = worker["cycles"] / worker["slots"]
    bound = KEEP_WITH_PRIORITY if priority is not None else KEEP_WITHOUT_PRIORITY
    assert kept >= bound, describe(worker)
    assert shared["status"] == "ok", shared
    assert shared["slots"] > 0
