"""``gridtick audit --phase``: how far apart processes start the same slot.

For every task instance with ``cycle`` events the scan keeps the ``nominal_ns``
and ``start_ns`` of each run (16 bytes a run, only with ``--phase``: this is the
one part of the audit that grows with the log). Two instances are compared when
they have the same task name and the same period and their instants are on one
clock:

- both schedulers on ``timebase="realtime"`` (``scheduler_started``'s
  ``timebase``; absent is ``"monotonic"``): any two hosts, their clocks
  disciplined by PTP or chrony;
- both on ``"monotonic"`` and the same ``host`` (``CLOCK_MONOTONIC`` is one
  clock for the processes of one machine, and nothing across machines); a log
  without ``host`` (before 0.2) cannot show that, so its monotonic tasks are
  not paired;
- never a realtime task with a monotonic one.

The runs of the two that share a nominal instant (the same slot of the grid)
give the differences ``start_b - start_a``; the report has their count, the
median signed difference (``offset``: which one starts first, systematically)
and p50/p99/max of the absolute difference, nearest-rank, exact.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass
from itertools import combinations
from operator import sub
from typing import Any

from . import _fit
from ._fit import Column

__all__ = ["PhaseAcc", "PhasePair", "Process", "columns", "pairs", "print_table", "to_json"]

Process = tuple[str, int, str]
"""``(host, pid, scheduler)``."""


class PhaseAcc:
    """The ``(nominal_ns, start_ns)`` of one task instance's runs, in log order."""

    __slots__ = ("nominal", "start")

    def __init__(self) -> None:
        self.nominal = array("q")
        self.start = array("q")

    def add(self, nominal: int, start: int) -> None:
        """One run (both instants int64: the scan has checked them)."""
        self.nominal.append(nominal)
        self.start.append(start)

    def extend(self, later: PhaseAcc) -> None:
        """Append the same instance's later runs."""
        self.nominal.extend(later.nominal)
        self.start.extend(later.start)

    def period(self) -> int | None:
        """The grid period: the gcd of the steps between runs (``None`` below 2 runs)."""
        steps = [d for d in map(sub, self.nominal[1:], self.nominal[:-1]) if d > 0]
        return math.gcd(*steps) if steps else None


@dataclass(frozen=True, slots=True)
class PhasePair:
    """The start-time differences of one task in two processes, same slots."""

    task: str
    period_ns: int
    timebase: str
    a: Process
    b: Process
    count: int
    """Slots both ran (count)."""
    offset_ns: int | None
    """Median of ``start_b - start_a`` (signed; ``None`` if no slot in common)."""
    p50_ns: int | None
    p99_ns: int | None
    max_ns: int | None
    """Of ``|start_b - start_a|``."""


def _rank(ordered: list[int], q: float) -> int:
    return ordered[max(0, math.ceil(q * len(ordered)) - 1)]


def _differences(a: PhaseAcc, b: PhaseAcc) -> list[int]:
    """``start_b - start_a`` for every nominal instant both ran (a merge of two sorted runs)."""
    if not a.nominal or not b.nominal:
        return []
    if sorted(a.nominal) != list(a.nominal) or sorted(b.nominal) != list(b.nominal):
        ia = dict(zip(a.nominal, a.start, strict=True))
        return [s - ia[n] for n, s in zip(b.nominal, b.start, strict=True) if n in ia]
    out: list[int] = []
    na, sa, nb, sb = a.nominal, a.start, b.nominal, b.start
    i = j = 0
    la, lb = len(na), len(nb)
    while i < la and j < lb:
        x, y = na[i], nb[j]
        if x == y:
            out.append(sb[j] - sa[i])
            i += 1
            j += 1
        elif x < y:
            i += 1
        else:
            j += 1
    return out


def pairs(
    tasks: dict[tuple[str, int, str, int, str, int], PhaseAcc],
    timebases: dict[tuple[str, int, str, int], str],
) -> list[PhasePair]:
    """Every comparable pair of task instances (module doc), in key order."""
    groups: dict[tuple[str, int, str, str], list[tuple[Process, PhaseAcc]]] = {}
    for key in sorted(tasks):
        host, pid, scheduler, run, task, _instance = key
        acc = tasks[key]
        period = acc.period()
        if period is None:
            continue
        timebase = timebases.get((host, pid, scheduler, run), "monotonic")
        if timebase == "realtime":
            domain = ""
        elif host:
            domain = host
        else:
            continue  # monotonic, host unknown: nothing says two such tasks share a clock
        groups.setdefault((task, period, timebase, domain), []).append(
            ((host, pid, scheduler), acc)
        )
    out = []
    for (task, period, timebase, _domain), members in groups.items():
        for (pa, a), (pb, b) in combinations(members, 2):
            if pa == pb:
                continue  # one process: instances of a task added again, or its runs
            diffs = _differences(a, b)
            ordered = sorted(abs(d) for d in diffs)
            out.append(
                PhasePair(
                    task=task,
                    period_ns=period,
                    timebase=timebase,
                    a=pa,
                    b=pb,
                    count=len(diffs),
                    offset_ns=_rank(sorted(diffs), 0.5) if diffs else None,
                    p50_ns=_rank(ordered, 0.5) if diffs else None,
                    p99_ns=_rank(ordered, 0.99) if diffs else None,
                    max_ns=ordered[-1] if diffs else None,
                )
            )
    return out


def _us(ns: int | None) -> str:
    return "—" if ns is None else f"{ns / 1000:,.1f}"


def _who(p: Process) -> str:
    host, pid, scheduler = p
    return (f"{host}/" if host else "") + f"{pid}/{scheduler}"


def columns(found: list[PhasePair]) -> list[Column]:
    """The ``--phase`` table's columns (``_fit``): the task and the two processes name a
    row; the p99 of the difference is needed first."""
    from rich.text import Text

    def each(get: Any) -> list[Any]:
        return [get(p) for p in found]

    return [
        Column("task", each(lambda p: Text(p.task)), "left", key=True),  # never markup
        Column("period", each(lambda p: _us(p.period_ns)), rank=6),
        Column("timebase", each(lambda p: p.timebase), "left", 7),
        Column("a (host/\npid/scheduler)", each(lambda p: Text(_who(p.a))), "left", key=True),
        Column("b", each(lambda p: Text(_who(p.b))), "left", key=True),
        Column("slots", each(lambda p: f"{p.count:,}"), rank=4),
        Column("offset\np50", each(lambda p: _us(p.offset_ns)), rank=2),
        Column("|Δ| p50", each(lambda p: _us(p.p50_ns)), rank=5),
        Column("|Δ| p99", each(lambda p: _us(p.p99_ns)), rank=1),
        Column("|Δ| max", each(lambda p: _us(p.max_ns)), rank=3),
    ]


def print_table(out: Any, found: list[PhasePair], *, wide: bool = False) -> None:
    """The ``--phase`` table on the console ``out``, fitted to its width."""
    title = "gridtick audit --phase (start of the same slot, b - a, in µs)"
    _fit.print_table(out, columns(found), wide=wide, title=title)


def to_json(found: list[PhasePair]) -> list[dict[str, Any]]:
    """The ``--phase`` part of ``--json`` (``phase``)."""

    def who(p: Process) -> dict[str, Any]:
        return {"host": p[0] or None, "pid": p[1], "scheduler": p[2]}

    return [
        {
            "task": p.task,
            "period_ns": p.period_ns,
            "timebase": p.timebase,
            "a": who(p.a),
            "b": who(p.b),
            "slots": p.count,
            "offset_ns": p.offset_ns,
            "abs_ns": {"p50": p.p50_ns, "p99": p.p99_ns, "max": p.max_ns},
        }
        for p in found
    ]
