"""Builders of synthetic gridtick logs and runners of ``gridtick audit``, for its tests."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import pytest

from gridtick._cli import audit
from gridtick._record._drift import MedianBlocks, drift_ci

PERIOD = 1_000_000
EPOCH = 10_000_000_000


def cycles(
    task: str,
    n: int,
    *,
    pid: int = 100,
    scheduler: str = "main",
    lateness: Callable[[int], int] = lambda i: 50_000 + (i * 7919) % 20_000,
    skips: dict[int, int] | None = None,
    faults: Iterable[int] = (),
    overruns: Iterable[int] = (),
    first: int = 0,
    first_slot: int | None = None,
    pauses: dict[int, int] | None = None,
) -> list[dict[str, Any]]:
    """``cycle`` events of one task, as the scheduler logs them (event first).

    ``skips``/``pauses``: index -> slots skipped / paused just before that run.
    """
    skips = skips or {}
    pauses = pauses or {}
    fault_set, overrun_set = set(faults), set(overruns)
    out: list[dict[str, Any]] = []
    slot = first if first_slot is None else first_slot
    for index in range(first, first + n):
        skipped = skips.get(index, 0)
        if index != first:
            slot += 1 + skipped + pauses.get(index, 0)
        nominal = EPOCH + slot * PERIOD
        late = lateness(index)
        exec_ns = PERIOD + 5 if index in overrun_set else 20_000
        out.append(
            {
                "event": "cycle",
                "scheduler": scheduler,
                "pid": pid,
                "task": task,
                "index": index,
                "slot": slot,
                "nominal_ns": nominal,
                "start_ns": nominal + late,
                "end_ns": nominal + late + exec_ns,
                "lateness_ns": late,
                "actual_period_ns": None if index == first else PERIOD,
                "jitter_ns": None if index == first else 1_000,
                "exec_ns": exec_ns,
                "skipped": skipped,
                "faulted": index in fault_set,
                "overrun": index in overrun_set,
                "level": "debug",
            }
        )
    return out


def windows(
    cycle_events: Sequence[dict[str, Any]],
    every: int = 100,
    *,
    segment: int | None = None,
    lead_paused: int = 0,
    with_ci: bool = False,
) -> list[dict[str, Any]]:
    """The ``cycle_window`` summaries the scheduler would log for these cycles.

    With ``segment`` (0.2 logs) each carries ``segment`` and ``paused``: the slots
    between two runs that ``skipped`` does not explain, plus ``lead_paused`` (slots
    paused before the first run) in the first window. Without, the 0.1 format.
    The drift is cumulative over ``cycle_events`` (one segment's, for 0.2 logs);
    ``with_ci`` adds its interval, ``drift_ci_ns_per_cycle``, as the scheduler does.
    """
    out: list[dict[str, Any]] = []
    prev_slot: int | None = None
    sx = sy = sxy = sxx = n = 0
    blocks = MedianBlocks()
    for start in range(0, len(cycle_events), every):
        chunk = cycle_events[start : start + every]
        lat = sorted(c["lateness_ns"] for c in chunk)
        for c in chunk:
            n += 1
            sx += c["index"]
            sy += c["lateness_ns"]
            sxy += c["index"] * c["lateness_ns"]
            sxx += c["index"] ** 2
        blocks.add_run(chunk[0]["index"], [c["lateness_ns"] for c in chunk])
        den = n * sxx - sx * sx
        slope = (n * sxy - sx * sy) / den if den else 0.0
        extra_ci = {"drift_ci_ns_per_cycle": drift_ci(slope, blocks)} if with_ci else {}
        first, last = chunk[0], chunk[-1]
        paused = lead_paused if prev_slot is None else 0
        for c in chunk:
            if prev_slot is not None:
                paused += c["slot"] - prev_slot - 1 - c["skipped"]
            prev_slot = c["slot"]
        extra = {} if segment is None else {"paused": paused, "segment": segment}
        out.append(
            {
                "event": "cycle_window",
                "scheduler": first["scheduler"],
                "pid": first["pid"],
                "task": first["task"],
                "period_ns": PERIOD,
                "cycles": len(chunk),
                "first_index": first["index"],
                "last_index": last["index"],
                "first_slot": first["slot"],
                "last_slot": last["slot"],
                "skipped": sum(c["skipped"] for c in chunk),
                "overruns": sum(c["overrun"] for c in chunk),
                "faults": sum(c["faulted"] for c in chunk),
                "lateness_min_ns": lat[0],
                "lateness_mean_ns": sum(lat) // len(lat),
                "lateness_max_ns": lat[-1],
                "lateness_p99_ns": lat[max(0, -(-99 * len(lat) // 100) - 1)],
                "drift_ns_per_cycle": slope,
                **extra_ci,
                "window_start_ns": 0,
                "window_end_ns": 1,
                **extra,
                "level": "info",
            }
        )
    return out


def final_window(last: dict[str, Any], *, skipped: int = 0, paused: int = 0) -> dict[str, Any]:
    """A window of no run after ``last``: slots skipped or paused after the last run."""
    return {
        **last,
        "cycles": 0,
        "first_index": last["last_index"] + 1,
        "first_slot": last["last_slot"] + 1,
        "last_slot": last["last_slot"] + skipped + paused,
        "skipped": skipped,
        "overruns": 0,
        "faults": 0,
        "lateness_min_ns": 0,
        "lateness_mean_ns": 0,
        "lateness_max_ns": 0,
        "lateness_p99_ns": 0,
        **({"paused": paused} if "segment" in last else {}),
    }


def started(mode: str = "grid", *, pid: int = 100, scheduler: str = "main") -> dict[str, Any]:
    """A ``scheduler_started`` event."""
    return {
        "event": "scheduler_started",
        "scheduler": scheduler,
        "pid": pid,
        "mode": mode,
        "epoch_ns": EPOCH,
        "base_period_ns": PERIOD,
        "tasks": 1,
        "loop": "asyncio",
    }


def stopped(*, pid: int = 100, scheduler: str = "main") -> dict[str, Any]:
    """A ``scheduler_stopped`` event."""
    return {
        "event": "scheduler_stopped",
        "scheduler": scheduler,
        "pid": pid,
        "reason": "stop",
        "cycles": 0,
    }


def _who(name: str, task: str, pid: int, scheduler: str, **fields: Any) -> dict[str, Any]:
    return {"event": name, "scheduler": scheduler, "pid": pid, "task": task, **fields}


def added(task: str, *, pid: int = 100, scheduler: str = "main") -> dict[str, Any]:
    """A ``task_added`` event (a cyclic task joining a running scheduler)."""
    return _who(
        "task_added",
        task,
        pid,
        scheduler,
        group=None,
        kind="cyclic",
        period_ns=PERIOD,
        offset_ns=0,
        first_slot_ns=EPOCH,
    )


def paused(task: str, *, pid: int = 100, scheduler: str = "main") -> dict[str, Any]:
    """A ``task_paused`` event."""
    return _who("task_paused", task, pid, scheduler, at_ns=EPOCH, first_slot_ns=EPOCH)


def resumed(task: str, slots: int, *, pid: int = 100, scheduler: str = "main") -> dict[str, Any]:
    """A ``task_resumed`` event after ``slots`` paused slots."""
    return _who(
        "task_resumed", task, pid, scheduler, at_ns=EPOCH, first_slot_ns=EPOCH, paused_slots=slots
    )


def rescheduled(
    task: str,
    segment: int,
    *,
    period_ns: int = 2 * PERIOD,
    pid: int = 100,
    scheduler: str = "main",
) -> dict[str, Any]:
    """A ``task_rescheduled`` event starting ``segment``."""
    return _who(
        "task_rescheduled",
        task,
        pid,
        scheduler,
        period_ns=period_ns,
        offset_ns=0,
        first_slot_ns=EPOCH,
        segment=segment,
        old_period_ns=PERIOD,
        old_offset_ns=0,
    )


def removed(
    task: str,
    ran: int,
    *,
    skipped: int = 0,
    paused_slots: int = 0,
    pid: int = 100,
    scheduler: str = "main",
) -> dict[str, Any]:
    """A ``task_removed`` event with the instance's final totals."""
    return _who(
        "task_removed",
        task,
        pid,
        scheduler,
        at_ns=EPOCH,
        cycles=ran,
        skipped_slots=skipped,
        paused_slots=paused_slots,
    )


def interleave(*streams: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Round-robin merge, like several tasks logging into one file."""
    out: list[dict[str, Any]] = []
    for i in range(max(map(len, streams))):
        out.extend(s[i] for s in streams if i < len(s))
    return out


def write(path: Path, events: Iterable[dict[str, Any] | str]) -> Path:
    """One JSON line per event (strings are written verbatim)."""
    with open(path, "w", encoding="utf-8") as f:
        for e in events:
            f.write((e if isinstance(e, str) else json.dumps(e)) + "\n")
    return path


def write_captured(path: Path, logs: Iterable[dict[str, Any]]) -> Path:
    """Events captured with ``structlog.testing.capture_logs`` as this process's log lines
    (the ``pid`` a real logger binds, without capture's ``log_level``)."""
    pid = os.getpid()
    return write(
        path, ({"pid": pid, **{k: v for k, v in e.items() if k != "log_level"}} for e in logs)
    )


def grid_log(path: Path, n: int = 300, **kw: Any) -> Path:
    """A clean GRID run of two tasks: lifecycle, cycle events and windows."""
    a, b = cycles("control", n, **kw), cycles("io", n, lateness=lambda i: 70_000 + i % 9)
    return write(path, [started(), *interleave(a, b), *windows(a), *windows(b), stopped()])


def run_audit(*argv: object) -> int:
    """Build the subcommand's parser, parse ``argv`` and run it, like the CLI would."""
    parser = argparse.ArgumentParser(prog="gridtick audit")
    audit.add_arguments(parser)
    return audit.run(parser.parse_args([str(a) for a in argv]))


def report(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, dict[str, Any]]:
    """Run with ``--json -`` and return (exit code, parsed document)."""
    code = run_audit(*argv, "--json", "-")
    return code, json.loads(capsys.readouterr().out)


def one_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The single stderr line of an exit-2 run (and no traceback)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def task_of(doc: dict[str, Any], name: str, pid: int = 100) -> dict[str, Any]:
    """The JSON entry of one task."""
    tasks: list[dict[str, Any]] = doc["tasks"]
    (entry,) = [t for t in tasks if t["task"] == name and t["pid"] == pid]
    return entry
