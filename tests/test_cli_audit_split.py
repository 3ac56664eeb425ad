"""gridtick audit: how much of each task's lateness was the host's, the loop's, the pass's."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from auditlogs import one_error, report, run_audit, task_of, write, write_captured
from gridtick.testing import VirtualTime

P = 1_000_000


async def _virtual_log(path: Path) -> Path:
    """A scheduler whose ticks wait 300 µs behind other callbacks, 20 µs for the host."""
    vt = VirtualTime(wake_latency_ns=20_000, loop_delay_ns=300_000)
    sched = vt.scheduler(log_window=0.05)
    sched.add_cyclic(lambda: vt.consume(50_000), period_ns=P, name="first")
    sched.add_cyclic(lambda: None, period_ns=P, name="second")
    with capture_logs() as logs:
        await vt.run(sched, 200 * P, step_ns=10 * P)
    return write_captured(path, logs)


@pytest.mark.asyncio
async def test_audit_reports_the_split_and_calls_the_task_loop_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Windows of a scheduler with a busy loop: the parts per task, and 'loop-bound'."""
    log = await _virtual_log(tmp_path / "run.jsonl")
    code, doc = report(capsys, log)
    assert code == 0
    pid = os.getpid()
    first, second = task_of(doc, "first", pid), task_of(doc, "second", pid)
    assert first["lateness_split"] == {
        "cycles": 200,
        "host_mean_ns": 20_000,
        "loop_mean_ns": 300_000,
        "dispatch_mean_ns": 0,
        "bound": "loop",
    }
    assert second["lateness_split"]["dispatch_mean_ns"] == 50_000  # behind the first
    assert second["lateness_ns"]["mean"] == 370_000
    run_audit(log, "--wide")
    table = capsys.readouterr().out
    assert table.count("loop-bound") == 2


def test_audit_split_is_absent_from_logs_without_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A window without the split fields (uvloop, older logs) reports null, table '—'."""
    from auditlogs import cycles, started, stopped, windows

    a = cycles("t", 100)
    log = write(tmp_path / "old.jsonl", [started(), *windows(a), stopped()])
    code, doc = report(capsys, log)
    assert code == 0
    assert task_of(doc, "t")["lateness_split"] is None


def test_audit_split_fields_come_together(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A window with split_cycles but not the means is refused, naming the field."""
    from auditlogs import cycles, started, windows

    (window, *_) = windows(cycles("t", 100))
    window["split_cycles"] = 100
    window["lateness_host_mean_ns"] = 5
    log = write(tmp_path / "bad.jsonl", [started(), window])
    assert run_audit(log) == 2
    assert one_error(capsys).endswith(
        'cycle_window event has "split_cycles" but no "lateness_loop_mean_ns"'
    )
    window["lateness_loop_mean_ns"] = "x"
    window["lateness_dispatch_mean_ns"] = 0
    log = write(tmp_path / "bad.jsonl", [started(), window])
    assert run_audit(log) == 2
    assert one_error(capsys).endswith(
        'cycle_window event: "lateness_loop_mean_ns" must be an integer (got "x")'
    )
