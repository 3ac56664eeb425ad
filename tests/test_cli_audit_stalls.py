"""gridtick audit: each scheduler's stalled wakes, and how many of them the host owed."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from auditlogs import grid_log, one_error, report, run_audit, stopped, write, write_captured
from gridtick.testing import VirtualTime

P = 1_000_000
START = 1_000_000_000  # VirtualTime's clock at the start: the epoch


async def _stalled_log(path: Path) -> Path:
    """200 ms of a 1 kHz task: the host delivers slot 40's wake 2.5 ms late, and the loop
    keeps slot 120's waiting 3.5 ms behind other callbacks."""
    vt = VirtualTime(
        wake_latency_ns=lambda e: 2_500_000 if e == START + 40 * P else 20_000,
        loop_delay_ns=lambda e: 3_500_000 if e == START + 120 * P else 0,
    )
    sched = vt.scheduler(log_window=0.05, log_cycles=True, name="main")
    sched.add_cyclic(lambda: None, period_ns=P, name="tick")
    with capture_logs() as logs:
        await vt.run(sched, 200 * P)
    return write_captured(path, logs)


@pytest.mark.asyncio
async def test_the_report_says_whose_the_stalls_were(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One stall the host's, one the loop's: in the JSON and as a line of the text."""
    log = await _stalled_log(tmp_path / "run.jsonl")
    code, doc = report(capsys, log)
    assert code == 0
    host = doc["tasks"][0]["host"]  # the scheduler's own (a bound field)
    assert doc["schedulers"] == [
        {
            "host": host,
            "pid": os.getpid(),
            "scheduler": "main",
            "reason": "duration",
            "loop_stalls": 2,
            "host_stalls": 1,
        }
    ]
    assert run_audit(log) == 0
    out = capsys.readouterr().out
    assert (
        f"stalls: scheduler 'main' (pid {os.getpid()}, host {host}): 2 wake(s), "
        "1 the host's, 1 the loop's" in out
    )


def test_a_log_without_the_stall_fields_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Older logs: no counts (null) and no line; stalls without a split: not measured."""
    code, doc = report(capsys, grid_log(tmp_path / "old.jsonl"))
    assert code == 0
    assert [(s["loop_stalls"], s["host_stalls"]) for s in doc["schedulers"]] == [(None, None)]
    grid = grid_log(tmp_path / "ok.jsonl").read_text().splitlines()
    log = write(tmp_path / "uv.jsonl", [*grid[:-1], {**stopped(), "loop_stalls": 4}])
    assert run_audit(log) == 0
    out = capsys.readouterr().out
    assert (
        "stalls: scheduler 'main' (pid 100): 4 wake(s), not split into the host's and the "
        "loop's (uvloop, or a log before 0.2)" in " ".join(out.split())  # wrapped at 100
    )


@pytest.mark.parametrize(
    ("field", "value", "shown"),
    [("host_stalls", "x", '"x"'), ("loop_stalls", -1, "-1"), ("host_stalls", 1.5, "1.5")],
)
def test_a_bad_stall_count_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, value: object, shown: str
) -> None:
    """Exit 2, the field and the rule named, the line given."""
    grid = grid_log(tmp_path / "ok.jsonl").read_text().splitlines()
    log = write(tmp_path / "bad.jsonl", [*grid[:-1], {**stopped(), field: value}])
    assert run_audit(log) == 2
    assert one_error(capsys) == (
        f"gridtick audit: error: {log}:{len(grid)}: scheduler_stopped event: "
        f'"{field}" must be an integer >= 0 (got {shown})'
    )


@pytest.mark.asyncio
async def test_max_loop_stalls_gates_on_the_schedulers_count(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--max-loop-stalls``: a task fails when its scheduler stalled more often; a log
    without the count is not checked; a bad value is exit 2."""
    log = await _stalled_log(tmp_path / "run.jsonl")
    assert run_audit(log, "--max-loop-stalls", "2") == 0
    capsys.readouterr()
    code, doc = report(capsys, log, "--max-loop-stalls", "1")
    assert code == 1 and doc["thresholds"]["max_loop_stalls"] == 1
    (v,) = doc["violations"]
    assert (v["task"], v["check"], v["value"], v["limit"]) == ("tick", "max_loop_stalls", 2, 1)
    assert v["message"] == "2 stalled wakes of its scheduler exceed --max-loop-stalls 1"
    assert run_audit(log, "--max-loop-stalls", "0") == 1
    assert "FAIL tick (host " in capsys.readouterr().out
    assert run_audit(grid_log(tmp_path / "old.jsonl"), "--max-loop-stalls", "0") == 0
    capsys.readouterr()
    assert run_audit(log, "--max-loop-stalls", "-1") == 2
    assert one_error(capsys).startswith("gridtick audit: error: `--max-loop-stalls` must be")


@pytest.mark.asyncio
async def test_max_loop_stalls_warns_where_it_cannot_judge(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A killed process's log (no ``scheduler_stopped``) or one without the count passes
    ``--max-loop-stalls`` with a warning naming the scheduler; one with it, without."""
    lines = (await _stalled_log(tmp_path / "run.jsonl")).read_text().splitlines()
    killed = tmp_path / "killed.jsonl"
    killed.write_text("\n".join(ln for ln in lines if "scheduler_stopped" not in ln) + "\n")
    assert run_audit(killed, "--max-loop-stalls", "0") == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gridtick audit: warning: scheduler 'main' (pid ")
    assert err[0].endswith(
        "logged no scheduler_stopped (killed before it stopped?): --max-loop-stalls not "
        "checked for its tasks"
    )
    assert run_audit(killed) == 0  # no gate asked for: nothing to warn about
    assert capsys.readouterr().err == ""
    assert run_audit(grid_log(tmp_path / "old.jsonl"), "--max-loop-stalls", "0") == 0
    assert capsys.readouterr().err == (
        "gridtick audit: warning: scheduler 'main' (pid 100) logged scheduler_stopped without "
        "loop_stalls: --max-loop-stalls not checked for its tasks\n"
    )
    assert run_audit(tmp_path / "run.jsonl", "--max-loop-stalls", "2") == 0
    assert capsys.readouterr().err == ""
