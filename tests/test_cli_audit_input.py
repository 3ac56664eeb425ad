"""``gridtick audit`` on bad input: clear errors (exit 2), never a traceback; parallel scans."""

from __future__ import annotations

import gzip
import json
import tempfile
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from auditlogs import (
    cycles,
    grid_log,
    one_error,
    report,
    run_audit,
    started,
    stopped,
    task_of,
    windows,
    write,
)
from gridtick._cli import _logscan, _logschema

# --- unreadable input -------------------------------------------------------------------------


def test_corrupt_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Bad JSON at line 17 exits 2 with one line naming the file and ':17'."""
    lines: list[dict[str, Any] | str] = list(cycles("control", 30))
    lines[16] = json.dumps(lines[16])[:-20]  # a line cut short, as by a crash mid-write
    log = write(tmp_path / "corrupt.log", lines)
    assert run_audit(log) == 2
    msg = one_error(capsys)
    assert f"{log}:17: not valid JSON" in msg


def test_text_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A non-blank line that is not JSON at all is unreadable input too."""
    log = write(tmp_path / "t.log", [*cycles("control", 5), "hello world"])
    assert run_audit(log) == 2
    assert f"{log}:6: not valid JSON: Expecting value (column 1)" in one_error(capsys)


def test_missing_file_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A missing file exits 2 naming it."""
    good = grid_log(tmp_path / "g.log")
    assert run_audit(good, tmp_path / "nope.log") == 2
    assert f"{tmp_path / 'nope.log'}: cannot open: No such file or directory" in one_error(capsys)


def test_directory_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A directory is not a log."""
    assert run_audit(tmp_path) == 2
    assert "cannot open" in one_error(capsys)


@pytest.mark.parametrize(
    ("field", "value", "rule"),
    [
        ("lateness_ns", "12", 'cycle event: "lateness_ns" must be an integer (got "12")'),
        ("index", 3.0, 'cycle event: "index" must be an integer (got 3.0)'),
        ("faulted", 0, 'cycle event: "faulted" must be true or false (got 0)'),
        ("skipped", True, 'cycle event: "skipped" must be an integer >= 0 (got true)'),
        ("skipped", -1, 'cycle event: "skipped" must be an integer >= 0 (got -1)'),
        ("pid", None, 'cycle event: "pid" must be an integer (got null)'),
        ("lateness_ns", 1 << 70, 'cycle event: "lateness_ns" must be within the int64 range'),
        ("index", -(1 << 64), 'cycle event: "index" must be within the int64 range'),
    ],
)
def test_ill_typed_field_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], field: str, value: Any, rule: str
) -> None:
    """A gridtick event with a field of the wrong type exits 2 naming file, line and field."""
    events = cycles("control", 10)
    events[6][field] = value
    log = write(tmp_path / "typed.log", events)
    assert run_audit(log) == 2
    assert one_error(capsys).startswith(f"gridtick audit: error: {log}:7: {rule}")


def test_missing_field_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gridtick event without one of its fields exits 2."""
    w = windows(cycles("control", 100))
    del w[0]["last_slot"]
    log = write(tmp_path / "m.log", [started(), *w])
    assert run_audit(log) == 2
    assert f'{log}:2: cycle_window event has no "last_slot" field' in one_error(capsys)


def test_infinite_drift_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """NaN is not JSON, and a drift that parses as infinity is refused."""
    w = windows(cycles("control", 100))
    w[0]["drift_ns_per_cycle"] = 12.5
    line = json.dumps(w[0]).replace('"drift_ns_per_cycle": 12.5', '"drift_ns_per_cycle": 1e999')
    assert run_audit(write(tmp_path / "i.log", [line])) == 2
    assert "drift_ns_per_cycle" in one_error(capsys)
    assert run_audit(write(tmp_path / "n.log", [json.dumps({**w[0], "x": float("nan")})])) == 2
    assert "NaN is not valid JSON" in one_error(capsys)


def test_empty_log_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An empty log, one of other apps' events or of lifecycle events only: exit 2."""
    empty = tmp_path / "empty.log"
    empty.write_text("")
    assert run_audit(empty) == 2
    assert f"no gridtick events found in {empty}" in one_error(capsys)
    other = write(tmp_path / "other.log", [{"event": "http_request", "path": "/"}, "", "[1, 2]"])
    assert run_audit(other) == 2
    assert "no gridtick events found" in one_error(capsys)
    lifecycle = write(tmp_path / "lifecycle.log", [started(), stopped()])
    assert run_audit(lifecycle) == 2
    assert f"no task events found in {lifecycle}" in one_error(capsys)


def test_invalid_utf8_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Bytes that are not UTF-8 are unreadable input, with the line number."""
    log = grid_log(tmp_path / "u.log")
    with open(log, "ab") as f:
        f.write(b'{"event": "cycle", "task": "\xff"}\n')
    assert run_audit(log) == 2
    assert "not valid UTF-8" in one_error(capsys)


def test_other_lines_are_ignored(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Blank lines, JSON non-objects, other events and indented lines do not disturb the audit."""
    events: list[dict[str, Any] | str] = [
        "",
        "   ",
        "[1, 2, 3]",
        '"just a string"',
        json.dumps({"event": "http_request", "status": 200}),
        json.dumps({"message": "no event key"}),
        json.dumps({"event": 42}),
        json.dumps({"event": ["cycle"]}),
    ]
    events += [f"  {json.dumps(e)}  " for e in cycles("control", 20)]
    code, doc = report(capsys, write(tmp_path / "mixed.log", events))
    assert code == 0
    assert task_of(doc, "control")["cycles"] == 20
    assert doc["events"] == 20 and doc["lines"] == len(events)


def test_gzip_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gzipped log audits like the plain one."""
    plain = grid_log(tmp_path / "g.log")
    packed = tmp_path / "g.log.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    _, doc_plain = report(capsys, plain)
    code, doc_gz = report(capsys, packed)
    assert code == 0
    assert doc_gz["tasks"] == doc_plain["tasks"]


def test_truncated_gzip_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A gzip stream cut short is unreadable input."""
    packed = tmp_path / "g.log.gz"
    packed.write_bytes(gzip.compress(grid_log(tmp_path / "g.log").read_bytes())[:-40])
    assert run_audit(packed) == 2
    assert f"{packed}:" in one_error(capsys)


# --- parallel scan ----------------------------------------------------------------------------


def test_parallel_scan_matches_sequential(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Splitting a file across worker processes gives exactly the sequential report."""
    log = grid_log(tmp_path / "g.log", n=2000, skips={700: 3}, faults=[1500])
    _, sequential = report(capsys, log, "--jobs", "1")
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    code, parallel = report(capsys, log, "--jobs", "3")
    assert code == 0
    assert parallel == sequential


def test_parallel_scan_reports_absolute_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A break or a bad line in a later chunk is reported with its line in the whole file."""
    events: list[dict[str, Any] | str] = list(cycles("control", 3000))
    del events[2500]
    log = write(tmp_path / "late.log", events)
    monkeypatch.setattr(_logscan, "PARALLEL_MIN_BYTES", 1)
    code, doc = report(capsys, log, "--jobs", "2")
    assert code == 1
    assert task_of(doc, "control")["slot_accounting"]["problem"].startswith(f"{log}:2501:")
    events[2700] = "{oops"
    write(log, events)
    assert run_audit(log, "--jobs", "2") == 2
    assert f"{log}:2701: not valid JSON" in one_error(capsys)


# --- never a traceback ------------------------------------------------------------------------

_EVENT_NAMES = sorted(_logschema.SPECS)
_json_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-3, max_value=3)
    | st.floats()
    | st.text(max_size=8)
)
_json_values = st.recursive(
    _json_scalars,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=6,
)


@st.composite
def _event_line(draw: st.DrawFn) -> str:
    """A JSON line shaped like a gridtick event: all fields right, or one wrong or missing."""
    name = draw(st.sampled_from(_EVENT_NAMES))
    spec = _logschema.SPECS[name]
    spoiled = draw(st.integers(0, 4 * len(spec)))  # mostly past the end: nothing spoiled
    obj: dict[str, Any] = {"event": name}
    for i, (key, kind) in enumerate(spec):
        if i == spoiled:
            if draw(st.booleans()):
                obj[key] = draw(_json_values)
            continue  # missing
        if kind == _logschema.STR:
            obj[key] = draw(st.sampled_from(["main", "t", "[red]", "\ud800"]))
        elif kind == _logschema.BOOL:
            obj[key] = draw(st.booleans())
        elif kind == _logschema.FLOAT:
            obj[key] = draw(st.floats(allow_nan=False, allow_infinity=False))
        elif kind == _logschema.INT_OR_NULL:
            obj[key] = draw(st.none() | st.integers(0, 5))
        elif kind == _logschema.COUNT:
            obj[key] = draw(st.integers(0, 5))
        else:
            obj[key] = draw(st.integers(-2, 5) | st.integers())
    for key, _ in _logschema.OPTIONAL.get(name, ()):  # newer fields: absent, right or wrong
        if draw(st.booleans()):
            obj[key] = draw(st.integers(0, 3) | _json_values)
    text = json.dumps(obj)
    if draw(st.integers(0, 49)) == 0:
        text = text[: draw(st.integers(0, len(text)))]
    return text


_json_lines = st.one_of(*[_event_line()] * 8, _json_values.map(json.dumps), st.just(""))
_lines = st.lists(_json_lines, max_size=25) | st.lists(_json_lines | st.text(max_size=30))


def _audit_bytes(data: bytes, *argv: str) -> int:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.log"
        path.write_bytes(data)
        return run_audit(path, *argv)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_random_bytes_never_raise(data: bytes) -> None:
    """Arbitrary bytes end in exit 0, 1 or 2, never an exception."""
    assert _audit_bytes(data) in (0, 1, 2)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_lines, st.sampled_from([(), ("--max-p99", "1us", "--max-faults", "0")]))
def test_random_json_lines_never_raise(lines: list[str], argv: tuple[str, ...]) -> None:
    """Event-shaped, truncated and random JSON lines end in exit 0, 1 or 2, never raise."""
    code = _audit_bytes("\n".join(lines).encode("utf-8", "surrogatepass"), *argv)
    event(f"exit {code}")
    assert code in (0, 1, 2)
