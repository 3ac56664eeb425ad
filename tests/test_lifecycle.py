"""Lifecycle on the real timer: no fd leaks, signals stop cleanly, SIGSTOP is accounted."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import structlog

import gridtick

P = 1_000_000


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.realtime
def test_no_fd_leak_over_1000_start_stop_cycles() -> None:
    """1 000 schedulers started and stopped (by duration, stop() or cancel) leak no fd."""

    async def main() -> None:
        logger = structlog.wrap_logger(
            None, wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL)
        )
        for i in range(1000):
            sched = gridtick.Scheduler(log_window=None, logger=logger)
            sched.add_cyclic(lambda: None, period_ns=100_000, name="t")
            if i % 3 == 0:
                await sched.run(duration_ns=200_000)
            elif i % 3 == 1:
                async with sched:
                    await asyncio.sleep(0)
            else:
                run = asyncio.get_running_loop().create_task(sched.run())
                await asyncio.sleep(0)
                run.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await run
            assert sched.state is gridtick.SchedulerState.CLOSED

    asyncio.run(main())  # warm up whatever the loop itself opens once
    before = open_fds()
    asyncio.run(main())
    assert open_fds() == before


def _quiet() -> object:
    import logging

    import structlog

    return structlog.wrap_logger(
        structlog.PrintLogger(open(os.devnull, "w")),
        wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL),
    )


SCRIPT = textwrap.dedent(
    """
    import json, sys, structlog, gridtick
    structlog.configure(processors=[structlog.processors.JSONRenderer()],
                        logger_factory=structlog.PrintLoggerFactory(sys.stderr))
    sched = gridtick.Scheduler(log_window=None)
    sched.add_cyclic(lambda: None, period_ns=1_000_000, name="t")
    print("ready", flush=True)
    stats = gridtick.run(sched, duration=float(sys.argv[1]), loop=sys.argv[2])
    s = stats["t"]
    print(json.dumps({"cycles": s.cycles, "skipped": s.skipped_slots,
                      "epoch": sched.epoch_ns, "state": sched.state.value}), flush=True)
    """
)


def start(tmp_path: Path, duration: float, loop: str = "asyncio") -> subprocess.Popen[str]:
    script = tmp_path / "sched.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(duration), loop],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.realtime
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_stops_cleanly_with_exit_0(tmp_path: Path, sig: signal.Signals) -> None:
    """gridtick.run turns SIGINT/SIGTERM into a clean stop: exit 0, summary logged."""
    proc = start(tmp_path, 30.0)
    time.sleep(0.5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    result = json.loads(out.strip().splitlines()[-1])
    assert result["state"] == "closed"
    assert result["cycles"] > 100
    events = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    stopped = [e for e in events if e["event"] == "scheduler_stopped"]
    assert len(stopped) == 1 and stopped[0]["reason"] == "stopped"
    assert "Traceback" not in err


@pytest.mark.realtime
def test_sigstop_sigcont_accounts_the_missed_slots(tmp_path: Path) -> None:
    """A process stopped for 300 ms and continued keeps running; the slots are skipped."""
    proc = start(tmp_path, 1.5)
    time.sleep(0.4)
    proc.send_signal(signal.SIGSTOP)
    time.sleep(0.3)
    proc.send_signal(signal.SIGCONT)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    result = json.loads(out.strip().splitlines()[-1])
    assert 250 <= result["skipped"] <= 600
    assert 1400 <= result["cycles"] + result["skipped"] <= 1500  # a late first run: fewer
    events = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert any(e["event"] == "loop_stalled" and e["blocked_ns"] > 250_000_000 for e in events)
