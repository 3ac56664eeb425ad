"""``gridtick audit``'s block path (``_logfast``) against the line-by-line reference.

The reference is ``_logscan._lines`` alone (``scan_block`` made to decline every
block); the fast path decodes blocks with msgspec, line by line where a block
does not decode whole, and hands the lines it cannot take to the reference in
their place. Both must give the same report (JSON and table), the same exit
code and the same messages, line numbers included, on logs that mix everything:
other libraries' lines, blank lines, several hosts and processes, restarts,
gaps, skipped slots, pauses and reschedules, ``--phase``; at block sizes that
cut lines anywhere.
"""

from __future__ import annotations

import json
import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from auditlogs import (
    cycles,
    interleave,
    paused,
    rescheduled,
    resumed,
    run_audit,
    started,
    stopped,
    windows,
    write,
)
from gridtick._cli import _logfast, _logscan

Events = list[dict[str, Any] | str]

_FOREIGN = [
    "",
    "   ",
    "\t",
    '{"msg": "caf\u00e9 ouvert \u2014 another library, not ASCII"}',
    '{"event": "http_request", "method": "GET", "status": 200}',
    '{"msg": "no event field"}',
    '{"event": 7}',
    '{"event": null, "pid": 1}',
    "null",
    "[1, 2, 3]",
    "42",
    '"a string"',
    "{}",
]
"""Lines ``gridtick audit`` reads past (not gridtick events, or blank)."""

_BAD = [
    '{"event": "cycle", "task": "t',  # truncated
    "{} {}",  # two values
    '{"event": "cycle"}, {"event": "cycle"}',  # two values, a comma between
    "plain text from another library",
    "caf\u00e9 \u2014 plain text, not ASCII",
    "NaN",
]
"""Lines the audit refuses (exit 2, with the line's number)."""


def _who(e: dict[str, Any], host: str | None) -> dict[str, Any]:
    return e if host is None else {**e, "host": host}


def _process(rng: random.Random, pid: int, host: str | None, tasks: int, n: int) -> Events:
    """One scheduler's events: tasks with skips, faults, overruns, one pause and one
    reschedule, a gap now and then, windows for the tasks that have none of those."""
    streams = []
    tail: list[dict[str, Any]] = []
    for k in range(tasks):
        name = f"t{k}"
        skips = {i: rng.randint(1, 3) for i in rng.sample(range(1, n), 3)}
        faults = rng.sample(range(n), 2)
        overruns = rng.sample(range(n), 1)
        kind = rng.choice(["plain", "pause", "reschedule", "gap", "late"])
        lateness: Callable[[int], int]
        if kind == "late":
            lateness = lambda i: 40_000 + 900 * i + rng.randint(0, 5_000)  # noqa: E731
        else:
            seed = rng.randint(0, 1 << 30)
            lateness = lambda i, seed=seed: 50_000 + (i * 7919 + seed) % 20_000  # noqa: E731
        at = rng.randint(n // 4, 3 * n // 4)
        pauses = {at: 7} if kind == "pause" else None
        evs: list[dict[str, Any]] = cycles(
            name,
            n,
            pid=pid,
            skips=skips,
            faults=faults,
            overruns=overruns,
            lateness=lateness,
            pauses=pauses,
        )
        if kind == "pause":
            i = next(j for j, e in enumerate(evs) if e["index"] == at)
            evs[i:i] = [paused(name, pid=pid), resumed(name, 7, pid=pid)]
        elif kind == "reschedule":
            cut = at
            later = cycles(name, n - cut, pid=pid, first=cut, first_slot=0, lateness=lateness)
            evs = [*evs[:cut], rescheduled(name, 1, pid=pid), *later]
        elif kind == "gap":
            del evs[at]
        else:
            tail += windows(evs, every=rng.choice([50, 100]))
        streams.append(evs)
    events: list[dict[str, Any]] = [
        started(pid=pid),
        *interleave(*streams),
        *tail,
        {**stopped(pid=pid), **rng.choice(_STALLS)},
    ]
    return [_who(e, host) for e in events]


_STALLS: list[dict[str, int]] = [{}, {"loop_stalls": 3}, {"loop_stalls": 5, "host_stalls": 4}]
"""What a ``scheduler_stopped`` says of its stalls: nothing (old logs), no split, a split."""


def mixed_log(path: Path, seed: int, *, bad: str | bytes | None = None) -> Path:
    """A log of two to three processes (some on other hosts, one started twice),
    interleaved in bursts, with other lines strewn in; ``bad`` inserted somewhere."""
    rng = random.Random(seed)
    procs = [
        _process(
            rng, 100 + p, rng.choice([None, "a", "b"]), rng.randint(1, 3), rng.randint(60, 200)
        )
        for p in range(rng.randint(2, 3))
    ]
    if rng.random() < 0.3:  # a scheduler started again under its name: a second run
        procs.append(_process(rng, 100, None, 1, 30))
    lines: list[str] = []
    queues = [list(p) for p in procs]
    while any(queues):
        q = rng.choice([q for q in queues if q])
        for _ in range(rng.randint(1, 40)):  # one process writes a burst of lines
            if not q:
                break
            e = q.pop(0)
            lines.append(e if isinstance(e, str) else json.dumps(e))
            if rng.random() < 0.03:
                lines.append(rng.choice(_FOREIGN))
            elif rng.random() < 0.01:
                lines.append("  " + lines[-1] + " \r")  # whitespace around an event...
                lines[-2] = rng.choice(_FOREIGN)  # ...in its place
    data = "\n".join(lines).encode() + b"\n"
    if bad is not None:
        where = rng.randint(len(lines) // 3, len(lines) - 1)
        parts = data.split(b"\n")
        parts.insert(where, bad if isinstance(bad, bytes) else bad.encode())
        data = b"\n".join(parts)
    path.write_bytes(data)
    return path


def _run(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    argv: list[object],
    *,
    block: int,
    reference: bool,
) -> tuple[int, str, str]:
    with monkeypatch.context() as m:
        m.setattr(_logscan, "_BLOCK", block)
        if reference:
            m.setattr(_logscan, "scan_block", lambda *args: None)
        code = run_audit(*argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def _same(
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    argv: list[object],
    block: int,
) -> tuple[int, str, str]:
    ref = _run(monkeypatch, capsys, argv, block=block, reference=True)
    fast = _run(monkeypatch, capsys, argv, block=block, reference=False)
    assert fast == ref
    return fast


def _spy(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the blocks the fast path decoded line by line."""
    calls: list[int] = []
    each = _logfast._each

    def counted(block: bytes) -> list[Any]:
        calls.append(len(block))
        return each(block)

    monkeypatch.setattr(_logfast, "_each", counted)
    return calls


_ARGVS = [
    [],
    ["--phase"],
    ["--max-p99", "60us", "--max-faults", "0", "--max-skipped", "5"],
    ["--task", "t0", "--max-drift", "10"],
]


@pytest.mark.parametrize("block", [97, 1000, 1 << 15])
@pytest.mark.parametrize("seed", range(6))
def test_mixed_logs_match_the_reference(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    seed: int,
    block: int,
) -> None:
    """Report (JSON and table), exit code and messages are those of the reference."""
    log = mixed_log(tmp_path / "mixed.log", seed)
    calls = _spy(monkeypatch)
    codes = set()
    for extra in _ARGVS:
        code, out, _ = _same(monkeypatch, capsys, [log, *extra, "--json", "-"], block)
        doc = json.loads(out)
        assert doc["tasks"]
        codes.add(code)
        _same(monkeypatch, capsys, [log, *extra], block)  # the table
    assert calls  # the per-line decode was exercised, not only the whole-block one
    assert codes <= {0, 1}


def test_two_files_and_a_gzip_match_the_reference(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Logs given together (line numbers per file) read the same by both paths."""
    import gzip

    a = mixed_log(tmp_path / "a.log", 11)
    b = tmp_path / "b.log.gz"
    b.write_bytes(gzip.compress(mixed_log(tmp_path / "b.log", 12).read_bytes()))
    for block in (211, 1 << 15):
        _same(monkeypatch, capsys, [a, b, "--json", "-"], block)


@pytest.mark.parametrize(
    "bad",
    [
        *_BAD,
        b"\xff\xfe not UTF-8",
        '{"event": "cycle", "scheduler": "main", "pid": 100, "task": "t0", "index": "3"}',
        json.dumps({**cycles("t0", 1)[0], "lateness_ns": 1 << 63}),
        json.dumps({**cycles("t0", 1)[0], "skipped": -1}),
        json.dumps({k: v for k, v in cycles("t0", 1)[0].items() if k != "exec_ns"}),
    ],
)
@pytest.mark.parametrize("block", [97, 1 << 15])
def test_bad_lines_get_the_reference_message(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    bad: str | bytes,
    block: int,
) -> None:
    """A bad line in a mixed log: exit 2, one message naming it, the reference's."""
    log = mixed_log(tmp_path / "bad.log", 5, bad=bad)
    code, out, err = _same(monkeypatch, capsys, [log, "--json", "-"], block)
    assert code == 2
    assert out == ""
    assert f"{log}:" in err


def test_a_log_without_other_lines_takes_the_block_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The clean per-cycle log never falls back to the per-line decode."""
    a, b = cycles("control", 500), cycles("io", 500)
    log = write(tmp_path / "clean.log", [started(), *interleave(a, b), *windows(a), stopped()])
    calls = _spy(monkeypatch)
    code, _, _ = _same(monkeypatch, capsys, [log, "--json", "-"], 1 << 15)
    assert code == 0
    assert calls == []
