"""The replica part of ``gridtick audit``: per ``"one"`` task, who started which slots.

Reads what the scan kept (``_logreplicas``): a replica's starts from its windows'
``slots`` (the slots it admitted, on the shared grid), else from its ``cycle`` events
(their slots turned into the shared grid's). A process killed mid-window has not
logged its last window: its starts since the previous one are not seen. Prints
one table per replica set (task, replica, slots started, runs, fences, standby
slots) and a line per handover; double starts and fences that do not increase are
violations (``FAIL`` lines, exit 1), attached to the task report of the replica
that started the later of the overlapping ranges.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ._auditreport import TaskReport, Violation
from ._logpart import Partial
from ._logreplicas import (
    Owner,
    ReplicaInput,
    ReplicaTask,
    analyse,
    overlap_message,
    ranges_text,
    to_json,
)

__all__ = ["render", "replica_tasks", "to_json", "violations"]


def replica_tasks(scanned: Partial, tasks: frozenset[str] | None = None) -> list[ReplicaTask]:
    """The replica picture of every ``"one"`` task the logs show (``tasks``: only those)."""
    inputs: list[ReplicaInput] = []
    keys = {k for k, c in scanned.cycles.items() if c.starts is not None}
    keys |= set(scanned.win_starts)
    for key in sorted(keys):
        if tasks is not None and key[4] not in tasks:
            continue
        c = scanned.cycles.get(key)
        ws = scanned.win_starts.get(key)
        w = scanned.windows.get(key)
        fences = [] if ws is None else ws.fences
        standby = None if ws is None else ws.standby
        if ws is not None:  # the replica's own account, on the shared grid's slots
            ranges = ws.ranges
            runs = sum(b - a + 1 for a, b in ranges)
        elif c is not None and c.starts is not None:
            shift = c.starts.shift(None if w is None else w.period_ns)
            ranges = [(a + shift, b + shift) for a, b in c.starts.ranges(c.last_slot)]
            runs = c.total + len(c.buf)
            standby = c.standby
        else:  # pragma: no cover - keys come from one or the other
            continue
        inputs.append(ReplicaInput(key, ranges, runs, fences, standby))
    return analyse(inputs, scanned.replicas, scanned.replica_events)


def violations(rtasks: Sequence[ReplicaTask], reports: Sequence[TaskReport]) -> list[Violation]:
    """A violation per double start and per fence that does not increase."""
    by_key = {r.key: r for r in reports}
    out = []
    for t in rtasks:
        for o in t.double_starts:
            # the owner whose overlapping range starts last: the one that should not have
            later = max(
                o.owners,
                key=lambda x: max((a for a, b in x.slots if a <= o.last and b >= o.first)),
            )
            r = by_key.get(
                (later.host, later.pid, later.scheduler, later.run, t.task, later.instance)
            )
            if r is not None:
                out.append(Violation(r, "double_start", o.slots, 0, overlap_message(t, o)))
        if t.fence_problem is not None and t.owners:
            first = t.owners[-1]
            r = by_key.get(
                (first.host, first.pid, first.scheduler, first.run, t.task, first.instance)
            )
            if r is not None:
                text = f"fence not increasing across owners of task {t.task!r}: {t.fence_problem}"
                out.append(Violation(r, "fence", 0, 0, text))
    return out


def _base(t: ReplicaTask) -> int:
    """The task's first started slot (0 without one): the table counts slots from it."""
    firsts = [o.slots[0][0] for o in t.owners if o.slots]
    return min(firsts) if firsts else 0


def _who(o: Owner) -> str:
    """The replica id, with its pid unless the id names it (``Local``'s ``host:pid:...``)."""
    return o.replica if f":{o.pid}:" in o.replica else f"{o.replica} (pid {o.pid})"


def _relative(ranges: Sequence[tuple[int, int]], base: int) -> list[tuple[int, int]]:
    return [(a - base, b - base) for a, b in ranges]


def render(console: Any, rtasks: Sequence[ReplicaTask]) -> None:
    """The replica tables and handover lines (nothing without a ``"one"`` task).

    Slots in the table count from the task's first start (shown under its name):
    on the realtime timebase a slot number counts periods since 1970."""
    from rich.table import Table
    from rich.text import Text

    sets = sorted({t.replica_set for t in rtasks})
    for group in sets:
        tasks = [t for t in rtasks if t.replica_set == group]
        table = Table(
            title=f"replicas: set {group!r} (slots each replica started)", title_justify="left"
        )
        for name, justify in (
            ("task (first slot)", "left"),
            ("replica", "left"),
            ("slots started, from the first", "left"),
            ("runs", "right"),
            ("fences", "left"),
            ("standby", "right"),
            ("handovers", "right"),
            ("double starts", "right"),
        ):
            fold = {"overflow": "fold"}
            table.add_column(name, justify=justify, **fold)  # type: ignore[arg-type]
        for t in tasks:
            bad = bool(t.double_starts)
            base = _base(t)
            for i, o in enumerate(t.owners):
                name = t.task if i == 0 else f"({base})" if i == 1 else ""
                table.add_row(
                    Text(name, style="bold red" if bad and i == 0 else ""),
                    Text(o.replica),
                    Text(ranges_text(_relative(o.slots, base))),
                    f"{o.runs:,}",
                    Text(", ".join(map(str, o.fences)) or "—"),
                    "—" if o.standby is None else f"{o.standby:,}",
                    str(len(t.handovers)) if i == 0 else "",
                    Text(
                        (str(sum(x.slots for x in t.double_starts)) if i == 0 else ""),
                        style="bold red" if bad else "",
                    ),
                )
        console.print(table)
        for t in tasks:
            for h in t.handovers:
                how = f"released: {h.reason}" if h.reason else "no release logged"
                extra = ""
                if h.fence is not None:
                    extra = f", fence {h.fence}"
                if h.counted is not None:
                    extra += f", counted handover_slots {h.counted}"
                console.print(
                    Text(
                        f"handover: {t.task} {_who(h.source)} -> {_who(h.target)} after slot "
                        f"{h.last_slot}, first start slot {h.first_slot}: {h.slots} slot(s) "
                        f"not started ({how}{extra})"
                    ),
                    soft_wrap=True,
                )
        total = sum(sum(x.slots for x in t.double_starts) for t in tasks)
        summary = (
            f'replica set {group!r}: {len(tasks)} "one" task(s), '
            f"{sum(len(t.handovers) for t in tasks)} handover(s), "
            f"{total} double-started slot(s)"
        )
        console.print(Text(summary, style="bold red" if total else ""), soft_wrap=True)
