"""The runnable examples in ``examples/``: each runs, exits cleanly and says what it should."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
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


def fifo_permitted() -> bool:
    """Whether this process may put a thread under SCHED_FIFO (tried in a throwaway thread)."""
    allowed: list[bool] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except OSError:
            allowed.append(False)
        else:
            allowed.append(True)

    thread = threading.Thread(target=attempt)
    thread.start()
    thread.join()
    return allowed == [True]


def process_gone(pid: int) -> bool:
    """No such process, or only a zombie (reaped by whoever its parent is now)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


async def drive_robot_cell(base: str) -> dict[str, Any]:
    """Move the setpoint over HTTP and watch the measurement follow; what was seen."""
    async with aiohttp.ClientSession() as http:
        async with http.get(f"{base}/state") as r:
            before = await r.json()
        async with http.put(f"{base}/setpoint", json={"setpoint": 1.0}) as r:
            assert r.status == 200, await r.text()
            assert await r.json() == {"setpoint": 1.0, "mode": "track"}
        async with http.put(f"{base}/setpoint", json={"setpoint": "high"}) as r:
            refused = (r.status, (await r.json())["error"])
        async with http.get(f"{base}/setpoint") as r:
            setpoint = await r.json()
        deadline = time.monotonic() + 10.0
        while True:
            async with http.get(f"{base}/state") as r:
                after = await r.json()
            if abs(after["position"] - 1.0) < 0.01 or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.05)
        async with http.get(f"{base}/stats") as r:
            stats = (r.status, r.content_type, await r.json())
    return {
        "before": before,
        "after": after,
        "refused": refused,
        "setpoint": setpoint,
        "stats": stats,
    }


def test_robot_cell(tmp_path: Path) -> None:
    """robot_cell.py: a PUT setpoint is reached by the worker; one log audits; nothing left."""
    log = tmp_path / "cell.jsonl"
    cmd = [sys.executable, str(EXAMPLES / "robot_cell.py"), "--port", "0", "--log", str(log)]
    if fifo_permitted():
        cmd += ["--priority", "50"]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
    )
    try:
        match = read_until(
            proc,
            r"worker pid (\d+), image (/dev/shm/\S+)\nlistening on http://127\.0\.0\.1:(\d+)/",
            30.0,
        )
        child, segment, port = int(match[1]), Path(match[2]), int(match[3])
        assert segment.exists()
        seen = asyncio.run(drive_robot_cell(f"http://127.0.0.1:{port}"))
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err.decode()
    assert b"Traceback" not in err

    assert abs(seen["before"]["position"]) < 1e-6  # at rest on setpoint 0 before the PUT
    assert seen["before"]["cycles"] > 0
    assert abs(seen["after"]["position"] - 1.0) < 0.01, seen["after"]
    assert seen["after"]["cycles"] > seen["before"]["cycles"]
    assert seen["refused"] == (400, "`setpoint` must be a number in rad (got 'high')")
    assert seen["setpoint"] == {"setpoint": 1.0, "mode": "track"}
    status, content_type, stats = seen["stats"]
    assert (status, content_type) == (200, "application/json")
    assert stats["controller"]["period_ns"] == 1_000_000
    assert stats["controller"]["cycles"] > 0
    assert int(stats_row(out.decode(), "controller")[1]) >= stats["controller"]["cycles"]

    deadline = time.monotonic() + 5.0
    while not process_gone(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert process_gone(child)
    assert not segment.exists()
    events = [json.loads(line) for line in log.read_text().splitlines()]
    pids = {e["event"]: e["pid"] for e in events}
    assert pids["worker_started"] == proc.pid  # the parent's events ...
    assert pids["setpoint_changed"] == proc.pid
    assert pids["cycle_window"] == child  # ... and the worker's, in one log
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", str(log)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert audit.returncode == 0, audit.stdout + audit.stderr
    assert "controller" in audit.stdout


def test_robot_loop_with_lead(tmp_path: Path) -> None:
    """robot_loop.py --lead auto: the wake's cost is printed, no early start, audit passes."""
    log = tmp_path / "robot.jsonl"
    result = run_example(
        "robot_loop.py", "--duration", "1.0", "--log", str(log), "--lead", "auto", cwd=tmp_path
    )
    assert result.returncode == 0, result.stdout + result.stderr
    match = re.search(r"precision wake: lead (\d+) µs, .* (\d+) early starts", result.stdout)
    assert match is not None, result.stdout
    assert 20 <= int(match[1]) <= 500 and int(match[2]) == 0
    stopped = [json.loads(line) for line in log.read_text().splitlines()][-1]
    assert stopped["event"] == "scheduler_stopped" and stopped["early_starts"] == 0


def test_robot_loop_rejects_a_bad_lead(tmp_path: Path) -> None:
    """robot_loop.py --lead soon: a one-line usage error naming the argument, exit 2."""
    result = run_example("robot_loop.py", "--lead", "soon", cwd=tmp_path)
    assert result.returncode == 2
    assert "`lead` must be a number with an optional unit" in result.stderr
    assert "Traceback" not in result.stderr


def test_robot_loop_logs_outside_the_current_directory(tmp_path: Path) -> None:
    """robot_loop.py without --log writes into a new temporary directory, says where, and
    leaves nothing in the directory it was run from (nor the directory, on a bad flag)."""
    result = run_example("robot_loop.py", "--duration", "0.3", cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    match = re.search(r"writing the log to (\S+) \(--log PATH to choose\)", result.stdout)
    assert match is not None, result.stdout
    log = Path(match[1])
    try:
        assert log.parent.parent == Path(tempfile.gettempdir())
        assert log.parent.name.startswith("gridtick-robot-")
        assert '"event": "scheduler_started"' in log.read_text()
        assert list(tmp_path.iterdir()) == []
    finally:
        shutil.rmtree(log.parent)
    refused = run_example("robot_loop.py", "--lead", "soon", cwd=tmp_path)
    assert refused.returncode == 2
    match = re.search(r"writing the log to (\S+) ", refused.stdout)
    assert match is not None and not Path(match[1]).parent.exists()  # removed again


def test_service_log_passes_audit(tmp_path: Path) -> None:
    """service.py --log PATH: a JSON-lines log that `gridtick audit` passes, named at exit."""
    log = tmp_path / "service.jsonl"
    cmd = [sys.executable, str(EXAMPLES / "service.py"), "--port", "0", "--log", str(log)]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
    )
    try:
        read_until(proc, r"listening on http://127\.0\.0\.1:(\d+)/", 10.0)
        time.sleep(1.5)  # a cycle_window every second
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err.decode()
    assert f"log: {log} (check it with: gridtick audit {log})" in out.decode()
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", str(log), "--json", "-"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert audit.returncode == 0, audit.stdout + audit.stderr
    (task,) = json.loads(audit.stdout)["tasks"]
    assert (task["task"], task["source"]) == ("sensor_filter", "windows")
    assert task["cycles"] > 0 and task["slot_accounting"]["status"] == "ok"
