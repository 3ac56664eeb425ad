"""``gridtick audit`` on the log of a killed writer: its last line cut short is left out."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

import pytest

from auditlogs import grid_log, one_error, report, run_audit
from gridtick._cli import _logscan

CUT = b'{"event": "cycle", "scheduler": "main", "pid": 100, "task": "con'


def _cut_log(tmp_path: Path, tail: bytes = CUT, name: str = "g.log") -> tuple[Path, int]:
    """A clean log with ``tail`` appended (no newline); and the number of its last line."""
    log = grid_log(tmp_path / name)
    data = log.read_bytes()
    log.write_bytes(data + tail)
    return log, data.count(b"\n") + 1


def _warning(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_a_cut_last_line_is_a_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The report is that of the log without the cut line, with one warning on stderr
    naming the file and the line."""
    clean = grid_log(tmp_path / "clean.log")
    _, expected = report(capsys, clean)
    log, last = _cut_log(tmp_path)
    code, doc = report(capsys, log)
    assert code == 0
    assert doc["tasks"] == expected["tasks"] and doc["lines"] == expected["lines"] + 1
    assert run_audit(log, "--json", tmp_path / "out.json") == 0
    assert _warning(capsys.readouterr().err) == (
        f"gridtick audit: warning: {log}:{last}: last line cut short (not valid JSON: "
        "Unterminated string starting at (column 61)), left out (--strict refuses it)"
    )


def test_strict_refuses_a_cut_last_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--strict`` keeps the refusal: exit 2, one line naming the file and line."""
    log, last = _cut_log(tmp_path)
    assert run_audit(log, "--strict") == 2
    assert one_error(capsys) == (
        f"gridtick audit: error: {log}:{last}: not valid JSON: Unterminated string "
        "starting at (column 61)"
    )


def test_a_cut_line_before_the_last_is_still_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The same cut line anywhere but last is corruption: exit 2, even without --strict;
    so is a bad last line that has its newline."""
    log, last = _cut_log(tmp_path, CUT + b"\n" + json.dumps({"event": "other"}).encode())
    assert run_audit(log) == 2
    assert one_error(capsys).startswith(f"gridtick audit: error: {log}:{last}: not valid JSON")
    log, last = _cut_log(tmp_path, CUT + b"\n", name="nl.log")
    assert run_audit(log) == 2
    assert one_error(capsys).startswith(f"gridtick audit: error: {log}:{last}: not valid JSON")


@pytest.mark.parametrize(
    ("tail", "code", "warned"),
    [
        (json.dumps({"event": "http_request", "status": 200}).encode(), 0, False),  # whole
        (json.dumps({"event": "scheduler_stopped"}).encode(), 2, False),  # read: its fields
        (b"   ", 0, False),  # blank
        ('{"event": "task_failed", "error": "caf\u00e9'.encode()[:-1], 0, True),  # mid-character
        (b"{", 0, True),
    ],
)
def test_only_a_last_line_that_is_not_json_is_left_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], tail: bytes, code: int, warned: bool
) -> None:
    """A last line without newline that is whole JSON (or blank) is read as any other."""
    log, last = _cut_log(tmp_path, tail)
    assert run_audit(log) == code
    err = capsys.readouterr().err
    assert (f"warning: {log}:{last}: last line cut short" in err) is warned, err
    if code == 2:
        assert f"error: {log}:{last}: scheduler_stopped event has no" in err
    if tail.startswith(b'{"event": "task_failed"'):
        assert "(not valid UTF-8)" in err


def test_gzip_and_several_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gzipped log's cut last line, and one warning per file whose last line is cut."""
    a, last_a = _cut_log(tmp_path, name="a.log")
    b, last_b = _cut_log(tmp_path, name="b.log")
    packed = tmp_path / "b.log.gz"
    packed.write_bytes(gzip.compress(b.read_bytes()))
    b.unlink()
    code = run_audit(a, packed, "--max-drift", "1e9")
    err = capsys.readouterr().err
    # the second file repeats the first one's log: refused for that, not the cut
    assert code == 2 and f"{packed}:1: scheduler_started identical to {a}:1" in err
    assert f"warning: {a}:{last_a}: last line cut short" in err
    assert f"warning: {packed}:{last_b}: last line cut short" in err
    assert len(err.strip().splitlines()) == 3


def test_parallel_scan_names_the_files_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Split across chunks, the cut line keeps its line number in the file."""
    log, last = _cut_log(tmp_path)
    size = log.stat().st_size
    cut = size // 2
    monkeypatch.setattr(
        _logscan, "_chunks", lambda p, jobs: [(p, 0, cut, cut), (p, cut, size, size - cut)]
    )

    def in_process(plan: list[Any], jobs: int, plot: bool, *rest: bool) -> list[Any]:
        return [_logscan.scan_chunk(p, a, b, plot, *rest) for p, a, b, _ in plan]

    monkeypatch.setattr(_logscan, "_scan_parallel", in_process)
    assert run_audit(log, "--jobs", "2") == 0
    assert f"warning: {log}:{last}: last line cut short" in capsys.readouterr().err
    assert run_audit(log, "--jobs", "2", "--strict") == 2
    assert one_error(capsys).startswith(f"gridtick audit: error: {log}:{last}: not valid JSON")
