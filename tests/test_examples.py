"""The runnable examples in ``examples/``: each runs, exits cleanly and says what it should."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import aiohttp
import pytest

from helpers import read_until

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
TIMEOUT_S = 20.0  # generous: only reached if an example hangs

pytestmark = pytest.mark.realtime

LOOPS = [
    "asyncio",
    pytest.param(
        "uvloop",
        marks=pytest.mark.skipif(
            importlib.util.find_spec("uvloop") is None, reason="uvloop not installed"
        ),
    ),
]


def run_example(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )


def stats_row(out: str, task: str) -> list[str]:
    """The cells of ``task``'s row in an example's statistics table."""
    for line in out.splitlines():
        cells = line.split()
        if cells and cells[0] == task:
            return cells
    raise AssertionError(f"no statistics row for {task!r} in:\n{out}")


async def http_get(url: str) -> tuple[int, str, bytes]:
    """GET ``url`` with aiohttp (no proxy from the environment): status, content type, body."""
    timeout = aiohttp.ClientTimeout(total=5)
    async with aiohttp.ClientSession(timeout=timeout) as http, http.get(url) as response:
        return response.status, response.content_type, await response.read()


@pytest.mark.parametrize("loop", LOOPS)
def test_minimal(tmp_path: Path, loop: str) -> None:
    """minimal.py runs a 1 kHz task and prints a statistics row with about 1000 cycles/s."""
    result = run_example("minimal.py", "--duration", "0.5", "--loop", loop, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "p99.9 µs" in result.stdout
    cycles = int(stats_row(result.stdout, "sine")[1])
    assert 250 <= cycles <= 501  # 500 slots in 0.5 s, fewer if a loaded machine skips some


@pytest.mark.parametrize("loop", LOOPS)
def test_service(tmp_path: Path, loop: str) -> None:
    """service.py serves live stats as JSON over HTTP; SIGINT stops it (exit 0) with a summary."""
    proc = subprocess.Popen(
        [sys.executable, str(EXAMPLES / "service.py"), "--port", "0", "--loop", loop],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        bufsize=0,
    )
    try:
        port = int(read_until(proc, r"listening on http://127\.0\.0\.1:(\d+)/", 10.0)[1])
        time.sleep(0.2)  # let the 1 kHz task run a while
        status, content_type, body = asyncio.run(http_get(f"http://127.0.0.1:{port}/stats"))
        assert (status, content_type) == (200, "application/json")
        stats: dict[str, Any] = json.loads(body)
        assert stats["sensor_filter"]["cycles"] > 0
        assert stats["sensor_filter"]["period_ns"] == 1_000_000
        status, _, body = asyncio.run(http_get(f"http://127.0.0.1:{port}/"))
        assert status == 200
        assert b"sensor filter:" in body

        with socket.create_connection(("127.0.0.1", port)):  # an idle client must not block
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err.decode()
    assert b"Traceback" not in err
    text = out.decode()
    assert "final statistics" in text
    assert int(stats_row(text, "sensor_filter")[1]) > 0


def test_robot_loop(tmp_path: Path) -> None:
    """robot_loop.py tracks its trajectory, logs cycle_window for all 3 tasks, audits the log."""
    log = tmp_path / "robot.jsonl"
    result = run_example(
        "robot_loop.py", "--duration", "1.2", "--log", str(log), "--cycles", cwd=tmp_path
    )
    audit_available = importlib.util.find_spec("gridtick._cli.audit") is not None
    if audit_available:
        # The example's own gate passes on a loaded machine too: its drift verdicts rest
        # on intervals (noise is never drifting), and no other threshold is set.
        assert result.returncode == 0, result.stdout + result.stderr
        assert "$ gridtick audit" in result.stdout
        assert "drifting" not in result.stdout
    else:
        assert result.returncode == 0, result.stderr
        assert "audit skipped" in result.stdout

    match = re.search(r"tracking error: rms ([\d.]+) mm", result.stdout)
    assert match is not None, result.stdout
    assert float(match[1]) < 50.0  # the cart follows a 0.4 m stroke; unstable would be metres
    for task, slots in (("control", 1200), ("estimator", 120), ("planner", 12)):
        assert slots // 2 <= int(stats_row(result.stdout, task)[1]) <= slots + 1

    events = [json.loads(line) for line in log.read_text().splitlines()]
    windows = {e["task"] for e in events if e["event"] == "cycle_window"}
    assert windows == {"control", "estimator", "planner"}
    assert any(e["event"] == "cycle" and e["task"] == "control" for e in events)
    assert [e["event"] for e in events if e["event"].startswith("scheduler_")] == [
        "scheduler_started",
        "scheduler_stopped",
    ]
