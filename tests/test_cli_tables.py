"""The tables of ``gridtick bench`` and ``gridtick audit`` fit the width, and cut no cell."""

from __future__ import annotations

import fcntl
import io
import json
import os
import struct
import subprocess
import sys
import termios
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
from rich.cells import cell_len

from auditlogs import cycles, run_audit, started, stopped, windows, write
from gridtick._cli import _auditout, _fit, bench
from gridtick._cli._auditreport import reports
from gridtick._cli._logscan import scan

WIDTHS = [80, 100, 160]
LONG = "conveyor_speed_controller"


def audit_log(path: Path) -> Path:
    """Two processes (so pid names the rows), three tasks, one with a long name."""
    a1, a2 = cycles("control", 300, pid=100), cycles("io", 300, pid=100, lateness=lambda i: 9000)
    b1 = cycles(LONG, 300, pid=200, scheduler="edge", lateness=lambda i: 1_234_567 + i)
    return write(
        path,
        [
            started(pid=100),
            *a1,
            *a2,
            *windows(a1),
            *windows(a2),
            stopped(pid=100),
            started(pid=200, scheduler="edge"),
            *b1,
            *windows(b1, with_ci=True),
            stopped(pid=200, scheduler="edge"),
        ],
    )


def plain(cell: Any) -> str:
    return cell if isinstance(cell, str) else str(cell.plain)


def assert_fits(out: str, width: int) -> None:
    """No line wider than ``width`` and nothing cut with an ellipsis."""
    assert out.strip()
    for line in out.splitlines():
        assert cell_len(line) <= width, f"{cell_len(line)} > {width}: {line!r}"
    assert "…" not in out


def row_cells(out: str, label: Sequence[str]) -> list[list[str]]:
    """The cells of each table row whose first cells are ``label``, one list per table."""
    found = []
    for line in out.splitlines():
        if line.startswith("│"):
            cells = [c.strip() for c in line.strip().strip("│").split("│")]
            if cells[: len(label)] == list(label):
                found.append(cells[len(label) :])
    return found


def expected_audit(log: Path) -> list[_fit.Column]:
    """The audit table's columns for ``log``, as the command builds them."""
    scanned = scan([str(log)], jobs=1, plot=False, phase=False)
    return _auditout.columns(reports(scanned, 1000.0), set())


def audit_text(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    width: int,
    *argv: object,
) -> str:
    monkeypatch.setenv("COLUMNS", str(width))
    assert run_audit(*argv) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("width", WIDTHS)
def test_audit_fits_and_cuts_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], width: int
) -> None:
    """At 80/100/160 columns the default table fits, every cell shown is whole, the task,
    scheduler and pid (which tell the rows apart) and the p99 are shown, and what is left out
    is named."""
    log = audit_log(tmp_path / "a.log")
    out = audit_text(monkeypatch, capsys, width, log)
    assert_fits(out, width)
    columns = expected_audit(log)
    keys = [c for c in columns if c.key]
    assert [c.name for c in keys] == ["task", "scheduler", "pid"]
    rest = [c for c in columns if not c.key]
    for i in range(3):
        label = [plain(k.cells[i]) for k in keys]
        (shown,) = row_cells(out, label)
        row = [plain(c.cells[i]) for c in rest]
        it = iter(row)  # whole cells, in the table's order
        assert all(cell in it for cell in shown), (shown, row)
        p99 = next(c for c in rest if c.name == "p99")
        assert plain(p99.cells[i]) in shown
    assert "(--wide shows every column)" in out


@pytest.mark.parametrize("width", WIDTHS)
def test_audit_wide_shows_every_column(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], width: int
) -> None:
    """--wide: every column and every cell, in tables that each fit, keys repeated in each."""
    log = audit_log(tmp_path / "a.log")
    out = audit_text(monkeypatch, capsys, width, log, "--wide")
    assert_fits(out, width)
    columns = expected_audit(log)
    keys = [c for c in columns if c.key]
    rest = [c for c in columns if not c.key]
    for i in range(3):
        parts = row_cells(out, [plain(k.cells[i]) for k in keys])
        assert [cell for part in parts for cell in part] == [plain(c.cells[i]) for c in rest]
    for c in columns:
        for line in c.header.split("\n"):
            assert line in out
    assert "not shown" not in out
    if width == 80:
        assert "(continued)" in out


def test_audit_json_is_the_same_with_wide(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """--json - writes the same document whatever the width and --wide; the table goes to
    stderr, fitted."""
    log = audit_log(tmp_path / "a.log")
    docs = []
    for width, wide in ((80, ()), (240, ("--wide",))):
        monkeypatch.setenv("COLUMNS", str(width))
        assert run_audit(log, "--json", "-", *wide) == 0
        captured = capsys.readouterr()
        docs.append(json.loads(captured.out))
        assert_fits(captured.err, width)
    assert docs[0] == docs[1]


def _piped(args: list[str], columns: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    if columns is not None:
        env["COLUMNS"] = columns
    proc = subprocess.run(
        [sys.executable, "-m", "gridtick", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_audit_piped_is_100_columns_unless_columns_says(tmp_path: Path) -> None:
    """Piped without COLUMNS: 100 columns, --wide too (in more tables); COLUMNS=140 is used."""
    log = str(audit_log(tmp_path / "a.log"))
    assert_fits(_piped(["audit", log], None), 100)
    wide = _piped(["audit", log, "--wide"], None)
    assert_fits(wide, 100)
    assert "(continued)" in wide
    at_140 = _piped(["audit", log, "--wide"], "140")
    assert_fits(at_140, 140)
    assert max(cell_len(line) for line in at_140.splitlines()) > 100


def test_failures_stay_one_line_each(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A FAIL line is whole on one line (for grep), the table above it fits."""
    monkeypatch.setenv("COLUMNS", "80")
    log = audit_log(tmp_path / "a.log")
    assert run_audit(log, "--max-p99", "1us") == 1
    out = capsys.readouterr().out
    fails = [line for line in out.splitlines() if line.startswith("FAIL")]
    assert len(fails) == 3 and all("exceeds --max-p99 1us" in line for line in fails)
    assert_fits("\n".join(line for line in out.splitlines() if not line.startswith("FAIL")), 80)


# --- bench ------------------------------------------------------------------------------------


def bench_runs() -> list[dict[str, Any]]:
    """One round of every mode on both loops, with every figure the table shows."""
    runs = []
    for loop in ("asyncio", "uvloop"):
        for k, mode in enumerate(("grid", "grid+lead", "legacy", "raw")):
            base = 10_000 * (k + 1) + (5_000 if loop == "uvloop" else 0)
            runs.append(
                {
                    "round": 1,
                    "mode": mode,
                    "loop": loop,
                    "python": "3.12.0",
                    "cycles": 1000 - k,
                    "lateness_ns": {
                        "p50": base,
                        "p99": 7 * base,
                        "p999": 9 * base,
                        "max": 40 * base,
                    },
                    "drift_ns_per_cycle": -1234.5 * (k - 1),
                    "drift_ci_ns_per_cycle": 5123.0,
                    "final_lateness_ns": 2 * base,
                    "skipped_slots": k,
                    "cpu_ns_per_cycle": 201_700 + k,
                    "spin_ns_per_cycle": 150_000,
                    "preempted_spins": 3,
                    "early_starts": 0,
                    "stats": {
                        "lateness_split": {
                            "host_mean_ns": 20_000,
                            "loop_mean_ns": 300_000 + k,
                            "dispatch_mean_ns": 1_000,
                        }
                    },
                }
            )
    return runs


def bench_text(width: int, *, wide: bool) -> str:
    import argparse

    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    plan = bench.plan_from_args(parser.parse_args(["--rounds", "1", "--loop", "asyncio"]))
    stream = io.StringIO()
    bench.print_table(_fit.console(stream, width), plan, bench_runs(), wide=wide)
    return stream.getvalue()


@pytest.mark.parametrize("width", WIDTHS)
@pytest.mark.parametrize("wide", [False, True])
def test_bench_fits_and_cuts_nothing(width: int, wide: bool) -> None:
    """The bench table fits 80/100/160 columns; p50 and p99 first; --wide has every cell."""
    out = bench_text(width, wide=wide)
    assert_fits(out, width)
    columns = bench._columns(bench_runs())
    rest = [c for c in columns if not c.key]
    for i in range(8):
        parts = row_cells(out, [plain(columns[0].cells[i]), plain(columns[1].cells[i])])
        cells = [cell for part in parts for cell in part]
        row = [plain(c.cells[i]) for c in rest]
        if wide:
            assert cells == row
        else:
            it = iter(row)
            assert all(cell in it for cell in cells)
            assert {c.name for c in rest[1:3]} == {"p50 µs", "p99 µs"}
            assert row[1] in cells and row[2] in cells  # p50, p99
    assert ("not shown" in out) is not wide


def test_bench_wide_headers_and_caption() -> None:
    """--wide shows every header; the caption explains the columns it shows, only those."""
    out = bench_text(100, wide=True)
    for c in bench._columns(bench_runs()):
        for line in c.header.split("\n"):
            assert line in out
    assert "x raw = ratio to raw" in out and "host / loop / dispatch" in out
    narrow = bench_text(80, wide=False)
    assert "host / loop / dispatch" not in narrow  # those columns left out at 80


# --- the layout itself ------------------------------------------------------------------------


def test_key_wider_than_the_console_folds_instead_of_cutting() -> None:
    """A name wider than the console wraps onto more lines: every character is still shown."""
    name = "a_very_long_task_name_" * 4
    columns = [
        _fit.Column("task", [name], "left", key=True),
        _fit.Column("p99", ["12.5"], rank=1),
    ]
    stream = io.StringIO()
    _fit.print_table(_fit.console(stream, 40), columns, wide=False)
    out = stream.getvalue()
    assert_fits(out, 40)
    rows = [line.strip("│").strip() for line in out.splitlines() if line.startswith("│")]
    assert "".join(rows) == name  # the one column that fits: the task, over three lines


def test_empty_columns_are_left_out_by_default() -> None:
    """A column with nothing in it (every cell —) is left out, and named, unless --wide."""
    columns = [
        _fit.Column("task", ["t"], "left", key=True),
        _fit.Column("spin", ["—"], rank=1),
        _fit.Column("p99", ["1.0"], rank=2),
    ]
    parts, left_out = _fit.layout(columns, 100, wide=False)
    assert ([c.name for c in parts[0]], [c.name for c in left_out]) == (["task", "p99"], ["spin"])
    parts, left_out = _fit.layout(columns, 100, wide=True)
    assert ([c.name for c in parts[0]], left_out) == (["task", "spin", "p99"], [])


def test_width_comes_from_columns_then_the_terminal_then_100(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """COLUMNS wins; else a terminal's own width (a pty set to 123 columns); else 100."""
    monkeypatch.delenv("COLUMNS", raising=False)
    assert _fit.terminal_width(io.StringIO()) == _fit.PIPE_WIDTH == 100
    leader, follower = os.openpty()
    try:
        fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 123, 0, 0))
        with open(follower, "w", closefd=False) as tty:
            assert _fit.terminal_width(tty) == 123
            monkeypatch.setenv("COLUMNS", "90")
            assert _fit.terminal_width(tty) == 90
            monkeypatch.setenv("COLUMNS", "wide")  # not a width: ignored
            assert _fit.terminal_width(tty) == 123
    finally:
        os.close(leader)
        os.close(follower)


def _closed_reader(args: list[str]) -> subprocess.CompletedProcess[str]:
    """``gridtick ARGS`` writing into a pipe whose reader has already gone (``| head``)."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        return subprocess.run(
            [sys.executable, "-m", "gridtick", *args],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        os.close(write_end)


@pytest.mark.parametrize("json_to", ["file", "stdout"])
def test_audit_into_a_closed_pipe_keeps_its_verdict(tmp_path: Path, json_to: str) -> None:
    """``gridtick audit LOG | head``: no traceback, the report file written, and the exit
    status the audit's own (0 here), not 1, which would read as a violated threshold."""
    log = str(audit_log(tmp_path / "a.log"))
    doc = tmp_path / "audit.json"
    target = str(doc) if json_to == "file" else "-"
    proc = _closed_reader(["audit", log, "--json", target])
    assert proc.returncode == 0, proc.stderr
    if json_to == "file":
        assert proc.stderr == ""
        assert json.loads(doc.read_text())["violations"] == []
    else:  # the table goes to stderr, the report into the closed pipe
        assert "Traceback" not in proc.stderr and "task(s) within thresholds" in proc.stderr
    failing = _closed_reader(["audit", log, "--max-p99", "1ns"])
    assert (failing.returncode, failing.stderr) == (1, "")


def test_bench_into_a_closed_pipe_still_writes_its_json(tmp_path: Path) -> None:
    """``gridtick bench --json F | head``: the runs are not lost with the table."""
    runs = tmp_path / "runs.json"
    args = ["bench", "--mode", "raw", "--loop", "asyncio", "--duration", "20ms"]
    proc = _closed_reader([*args, "--rounds", "1", "--json", str(runs)])
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert [r["mode"] for r in json.loads(runs.read_text())["runs"]] == ["raw"]
