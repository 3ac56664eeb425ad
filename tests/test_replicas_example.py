"""examples/replicas.py under uvicorn --workers 3: a worker SIGKILLed, its Modbus devices
moved to the others, no device polled twice in a slot, and gridtick audit over the logs."""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "replicas.py"
DEVICES = 4


def load_example() -> ModuleType:
    """examples/replicas.py as a module (examples/ is not a package)."""
    spec = importlib.util.spec_from_file_location("replicas_example", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks itself up there
    spec.loader.exec_module(module)
    return module


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def wait_for_windows(log: Path, tasks: list[str], timeout: float) -> None:
    """Wait until ``log`` holds a ``cycle_window`` with runs for each of ``tasks``."""
    give_up = time.monotonic() + timeout
    while True:
        seen: set[str] = set()
        with contextlib.suppress(FileNotFoundError):
            for line in log.read_text().splitlines():
                with contextlib.suppress(ValueError):
                    event = json.loads(line)
                    if event.get("event") == "cycle_window" and event.get("cycles"):
                        seen.add(event.get("task"))
        if seen >= set(tasks):
            return
        assert time.monotonic() < give_up, (log.name, sorted(seen), tasks)
        time.sleep(0.1)


async def device_reads(host: str, port: int, unit: int) -> int:
    """The device's count of polls, read at address 1 (not counted as a poll)."""
    from pymodbus.client import AsyncModbusTcpClient

    client = AsyncModbusTcpClient(host, port=port, timeout=2, retries=1)
    assert await client.connect()
    try:
        reply = await client.read_holding_registers(1, count=1, device_id=unit)
        assert not reply.isError(), reply
        return int(reply.registers[0])
    finally:
        client.close()


def test_kill_a_worker_then_audit_the_three_logs(tmp_path: Path) -> None:
    """Three uvicorn workers poll 4 devices, each by one worker; SIGKILL of one moves its
    devices to the others within a few slots; the audit over the logs finds no double
    start (exit 0), the handovers, and as many starts as the devices counted polls."""
    ex = load_example()
    config = ex.Config(tmp_path, ex.HOST, ex.free_port(), DEVICES, 100)
    port = ex.free_port()
    base = f"http://{ex.HOST}:{port}"
    devices = ex.start_devices(config)
    server = ex.start_workers(config, port)
    pids: set[int] = set()
    try:
        stats = ex.wait_for(f"{base}/stats", ex.all_owned(3), 60.0)
        pids |= {int(m.split(":")[1]) for m in stats["worker"]["members"]}
        owners = {name: o["pid"] for name, o in stats["owners"].items()}
        time.sleep(1.5)
        victim = max(set(owners.values()), key=list(owners.values()).count)
        moved = sorted(name for name, pid in owners.items() if pid == victim)
        # a loaded host may write the first window summaries late: kill only once the
        # victim's log shows its devices' runs, so the audit can see what it owned
        wait_for_windows(tmp_path / "logs" / f"worker-{victim}.jsonl", moved, 30.0)
        os.kill(victim, signal.SIGKILL)
        killed_at = time.monotonic()
        after = ex.wait_for(
            f"{base}/stats",
            lambda s: all(o is not None and o["pid"] != victim for o in s["owners"].values()),
            20.0,
        )
        took = time.monotonic() - killed_at
        assert all(after["owners"][name]["pid"] != victim for name in moved)
        time.sleep(1.5)
        stats = ex.get_json(f"{base}/stats")
        pids |= {int(m.split(":")[1]) for m in stats["worker"]["members"]}
    finally:
        server.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            server.wait(30)
        if server.poll() is None:
            server.kill()
            server.wait()
        for pid in pids:  # workers the supervisor left behind (it was killed)
            with contextlib.suppress(ProcessLookupError):
                if alive(pid):
                    os.kill(pid, signal.SIGKILL)
    try:
        polls = [
            asyncio.run(device_reads(ex.HOST, config.modbus_port, unit))
            for unit in range(1, DEVICES + 1)
        ]
    finally:
        devices.terminate()
        devices.communicate()  # and its stdout closed
    assert server.returncode == 0, server.returncode  # a clean stop of every worker
    assert took < 10.0, took  # seen from outside: the status files lag up to 0.5 s

    logs = sorted((tmp_path / "logs").glob("*.jsonl"))
    assert f"worker-{victim}.jsonl" in {p.name for p in logs}
    assert len(logs) >= 3  # uvicorn may also have restarted the killed worker
    audit = subprocess.run(
        [sys.executable, "-m", "gridtick", "audit", *map(str, logs), "--json", "-"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert audit.returncode == 0, audit.stderr + audit.stdout[-3000:]
    doc = json.loads(audit.stdout)
    by_task = {t["task"]: t for t in doc["replicas"]}
    assert sorted(by_task) == [f"device-{u}" for u in range(1, DEVICES + 1)]
    assert all(not t["double_starts"] for t in by_task.values())
    runs = {name: sum(o["runs"] for o in t["owners"]) for name, t in by_task.items()}
    for unit, reads in enumerate(polls, 1):
        name = f"device-{unit}"
        # every logged start polled it; the killed worker's last window (0.5 s) is unlogged
        assert runs[name] <= reads <= runs[name] + 10, (name, reads, runs[name])
    # the victim's devices at the kill (the status files may lag a rebalance by 0.5 s)
    died = [
        h
        for t in by_task.values()
        for h in t["handovers"]
        if h["from_pid"] == victim and h["reason"] is None
    ]
    assert died and {
        t["task"] for t in by_task.values() if any(h in died for h in t["handovers"])
    } <= set(moved), (died, moved)
    for h in died:
        # Local: the next slot after the death (a few on a loaded host); the dead worker's
        # last window (up to 5 slots at 0.5 s) is not in its log: the audit sees them too
        assert h["slots"] <= 12, h
