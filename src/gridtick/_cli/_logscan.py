"""Streaming reader of gridtick's structlog JSON-lines logs, for ``gridtick audit``.

Theory of operation
-------------------
A log is read one line at a time, never whole, and every task instance keeps
bounded state (``_logacc``): counters, exact integer least-squares sums, a
``Histogram`` of lateness and (for ``--plot``) a decimated series. Nothing grows
with the number of cycles. Which lines count and how a bad one is refused:
``_logschema``.

A task instance is ``(pid, scheduler, task, instance)``: a name added again
after its ``task_removed`` is a new instance (fresh counts, index from 0), never
merged with the old one. Its ``cycle`` events and ``cycle_window`` summaries must
account for every slot of each lattice segment (``_logacc`` states the rules);
``task_resumed`` and ``task_rescheduled`` in the stream tell the ``cycle``
events where slots were paused and where a new segment starts.

A file, or a byte range of a large one, is scanned into a ``Partial``.
Partials are merged in order, checking the same continuity across each seam,
so scanning a big file in two processes gives exactly the result of one pass;
in the rare case a seam cannot be merged exactly (a reschedule or resume pending
across it while a straggling run continued the old lattice), the files are
scanned again in one pass.
"""

from __future__ import annotations

import gzip
import io
import json
import math
import os
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any, Final

from ._logacc import (
    PAUSED,
    SEGMENT,
    AnomalyAcc,
    CycleAcc,
    Decimator,
    LiveAcc,
    NeedSequential,
    window_split,
)
from ._logschema import (
    CYCLE_FIELDS,
    DECODER,
    JSON_WS,
    LIMIT,
    LogInputError,
    TaskKey,
    Where,
    checked,
    field_error,
    not_json,
    optional,
)
from ._logwin import WindowAcc

__all__ = [
    "PARALLEL_MIN_BYTES",
    "AnomalyAcc",
    "CycleAcc",
    "Decimator",
    "LiveAcc",
    "LogInputError",
    "Partial",
    "TaskKey",
    "WindowAcc",
    "default_jobs",
    "merge",
    "scan",
    "scan_chunk",
]

PARALLEL_MIN_BYTES: Final = 64 << 20
"""A plain file at least this big is split across worker processes (below it,
process start-up costs more than the second core saves)."""

_GZIP_MAGIC: Final = b"\x1f\x8b"

_Name = tuple[int, str, str]
"""``(pid, scheduler, task)``: a task name, whichever instance."""


@dataclass(slots=True)
class Partial:
    """Everything one scan of one chunk found (picklable: it crosses process boundaries)."""

    path: str
    lines: int = 0
    """Lines read (count)."""
    events: int = 0
    """gridtick events seen (count)."""
    error: tuple[int | None, str] | None = None
    """``(chunk-local line or None, reason)`` of the first unreadable input."""
    cycles: dict[TaskKey, CycleAcc] = field(default_factory=dict)
    windows: dict[TaskKey, WindowAcc] = field(default_factory=dict)
    anomalies: dict[TaskKey, AnomalyAcc] = field(default_factory=dict)
    live: dict[TaskKey, LiveAcc] = field(default_factory=dict)
    modes: dict[tuple[int, str], str] = field(default_factory=dict)
    """``(pid, scheduler)`` -> ``mode`` of its ``scheduler_started``."""
    removed: dict[_Name, int] = field(default_factory=dict)
    """``task_removed`` events per name (count): the instance its next events belong to."""
    current: dict[_Name, CycleAcc] = field(default_factory=dict)
    """While scanning: the accumulator each name's ``cycle`` events go to."""

    def key(self, pid: int, scheduler: str, task: str) -> TaskKey:
        """The instance a name's event belongs to at this point of the stream."""
        return (pid, scheduler, task, self.removed.get((pid, scheduler, task), 0))

    def relocate(self, offset: int) -> None:
        """Make every stored line number file-absolute (this chunk starts after ``offset``)."""
        if not offset:
            return
        for c in self.cycles.values():
            c.relocate(self.path, offset)
        for w in self.windows.values():
            w.relocate(self.path, offset)
        for v in self.live.values():
            v.relocate(self.path, offset)

    def extend(self, later: Partial) -> None:
        """Fold in ``later`` (the next chunk or file, in order); ``NeedSequential`` if
        that cannot be done exactly."""
        self.lines += later.lines
        self.events += later.events

        def mine(key: TaskKey) -> TaskKey:  # later's instance numbers continue ours
            pid, scheduler, task, instance = key
            return (pid, scheduler, task, self.removed.get((pid, scheduler, task), 0) + instance)

        # The live-set events first: those before later's first record of an instance
        # apply to our records of it.
        for key, v in later.live.items():
            k = mine(key)
            c = self.cycles.get(k)
            if c is not None:
                v.replay(c)
            ours = self.live.get(k)
            if ours is None:
                if c is not None:
                    v.lead = []
                self.live[k] = v
            else:
                ours.extend(v, keep_lead=c is None)
        for key, c in later.cycles.items():
            k = mine(key)
            mc = self.cycles.get(k)
            if mc is None:
                lead = self.live.get(k)
                if lead is not None:
                    c.adopt_lead(lead.lead_segment())
                self.cycles[k] = c
            else:
                mc.extend(c)
        for key, w in later.windows.items():
            k = mine(key)
            mw = self.windows.get(k)
            if mw is None:
                self.windows[k] = w
            else:
                mw.extend(w)
        for key, a in later.anomalies.items():
            self.anomalies.setdefault(mine(key), AnomalyAcc()).extend(a)
        self.modes.update(later.modes)
        for name, count in later.removed.items():
            self.removed[name] = self.removed.get(name, 0) + count


# --- the rare events ------------------------------------------------------------------------


def _on_window(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    values = checked("cycle_window", obj, *at)
    paused, segment = optional("cycle_window", obj, *at)
    scheduler, pid, task = values[:3]
    drift = obj["drift_ns_per_cycle"]
    if type(drift) is float and not math.isfinite(drift):  # 1e999 parses as inf
        raise LogInputError(*at, f'cycle_window event: "drift_ns_per_cycle" is {drift}')
    key = part.key(pid, scheduler, task)
    w = part.windows.get(key)
    if w is None:
        w = part.windows[key] = WindowAcc(plot)
    w.add(at, values, paused, segment, _drift_ci(obj, at), window_split(obj, at))


def _drift_ci(obj: dict[str, Any], at: Where) -> tuple[bool, float | None]:
    """A window's ``drift_ci_ns_per_cycle`` (0.2): ``(present, value)``; null is allowed."""
    if "drift_ci_ns_per_cycle" not in obj:
        return False, None
    ci = obj["drift_ci_ns_per_cycle"]
    if ci is None:
        return True, None
    if type(ci) is int:  # JSON has one number type
        ci = float(ci)
    if type(ci) is not float or not (math.isfinite(ci) and ci >= 0):
        raise LogInputError(
            *at,
            'cycle_window event: "drift_ci_ns_per_cycle" must be a finite number >= 0 '
            f"or null (got {json.dumps(ci, default=repr)[:40]})",
        )
    return True, ci


def _on_started(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, mode, *_ = checked("scheduler_started", obj, *at)
    part.modes[pid, scheduler] = mode


def _on_checked(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    # scheduler_stopped: its totals span all tasks; task_added: a new instance shows
    # itself by its own events (a re-added name may be logged before the old one's
    # task_removed, so the add itself does not split instances).
    checked(obj["event"], obj, *at)


def _on_slot_skipped(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _index, skipped, _slot = checked("slot_skipped", obj, *at)
    a = part.anomalies.setdefault(part.key(pid, scheduler, task), AnomalyAcc())
    a.slot_skipped += 1
    a.slots_reported_skipped += skipped


def _on_overrun(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, *_ = checked("task_overrun", obj, *at)
    part.anomalies.setdefault(part.key(pid, scheduler, task), AnomalyAcc()).task_overrun += 1


def _on_failed(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _index = checked("task_failed", obj, *at)
    a = part.anomalies.setdefault(part.key(pid, scheduler, task), AnomalyAcc())
    a.task_failed += 1
    text = obj.get("exception")
    if not isinstance(text, str) or not text.strip():
        text = obj.get("error")  # the scheduler also logs repr(exc) under "error"
    if isinstance(text, str) and text.strip():
        a.last_error = text.strip().splitlines()[-1][:200]


def _live(part: Partial, pid: int, scheduler: str, task: str) -> LiveAcc:
    key = part.key(pid, scheduler, task)
    v = part.live.get(key)
    if v is None:
        v = part.live[key] = LiveAcc()
    return v


def _on_paused(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _at_ns = checked("task_paused", obj, *at)
    v = _live(part, pid, scheduler, task)
    v.pauses += 1
    v.paused_now = True


def _on_resumed(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _at_ns, paused = checked("task_resumed", obj, *at)
    v = _live(part, pid, scheduler, task)
    v.paused_now = False
    v.resumed_paused += paused
    c = part.current.get((pid, scheduler, task))
    if c is not None:
        c.resumed(paused)
    elif paused:
        v.lead_op(PAUSED, paused)


def _on_rescheduled(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _period, _offset, _first, segment = checked("task_rescheduled", obj, *at)
    v = _live(part, pid, scheduler, task)
    v.rescheduled += 1
    c = part.current.get((pid, scheduler, task))
    if c is not None:
        c.rescheduled(segment)
    else:
        v.lead_op(SEGMENT, segment)


def _on_removed(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _at_ns, cycles, skipped, paused = checked("task_removed", obj, *at)
    v = _live(part, pid, scheduler, task)
    v.removed, v.removed_at = (cycles, skipped, paused), at
    name = (pid, scheduler, task)
    part.removed[name] = part.removed.get(name, 0) + 1  # later events: the next instance
    part.current.pop(name, None)


def _new_cycles(
    part: Partial, name: _Name, index: int, slot: int, skipped: int, at: Where, plot: bool
) -> CycleAcc:
    """The accumulator of a name's first ``cycle`` event in this chunk (for its instance)."""
    key = part.key(*name)
    v = part.live.get(key)
    segment = None if v is None else v.lead_segment()
    if segment is None:
        c = CycleAcc(index, slot, skipped, at, plot, 0 if index == 0 else None)
    else:
        c = CycleAcc(index, slot, skipped, at, plot, segment, opens=True)
    part.cycles[key] = part.current[name] = c
    return c


_Handler = Callable[[Partial, dict[str, Any], Where, bool], None]
_HANDLERS: Final[dict[str, _Handler]] = {
    "cycle_window": _on_window,
    "scheduler_started": _on_started,
    "scheduler_stopped": _on_checked,
    "slot_skipped": _on_slot_skipped,
    "task_overrun": _on_overrun,
    "task_failed": _on_failed,
    "task_added": _on_checked,
    "task_removed": _on_removed,
    "task_paused": _on_paused,
    "task_resumed": _on_resumed,
    "task_rescheduled": _on_rescheduled,
}


# --- the scan -------------------------------------------------------------------------------


def _open(path: str) -> io.BufferedIOBase:
    """A binary stream of the (maybe gzipped) log; ``LogInputError`` if it cannot be opened."""
    try:
        f = open(path, "rb")  # noqa: SIM115 - returned to the caller, which closes it
    except OSError as exc:
        raise LogInputError(path, None, f"cannot open: {exc.strerror or exc}") from None
    try:
        magic = f.peek(2)[:2]
    except OSError as exc:
        f.close()
        raise LogInputError(path, None, f"cannot read: {exc.strerror or exc}") from None
    if magic != _GZIP_MAGIC:
        return f
    f.close()  # reopen through gzip.open, so closing the stream closes the file too
    try:
        return gzip.open(path, "rb")
    except OSError as exc:
        raise LogInputError(path, None, f"cannot open: {exc.strerror or exc}") from None


def scan_chunk(path: str, start: int = 0, stop: int | None = None, plot: bool = False) -> Partial:
    """Scan the lines of ``path`` that start in ``[start, stop)`` (all lines by default).

    Never raises for bad input: the first problem is returned in ``Partial.error``
    with a chunk-local line number.
    """
    part = Partial(path)
    try:
        _scan_into(part, path, start, stop, plot)
    except LogInputError as exc:
        part.error = (exc.line, exc.reason)
    part.current.clear()  # scan-time only: no need to ship it back
    return part


def _scan_into(part: Partial, path: str, start: int, stop: int | None, plot: bool) -> None:
    f = _open(path)
    with f:
        if start:
            f.seek(start - 1)
            pos = start - 1 + len(f.readline())  # the rest of the line straddling `start`
        else:
            pos = 0
        limit = -1 if stop is None else stop
        lineno = 0
        events = 0
        cycles = part.current
        raw_decode = DECODER.raw_decode
        get_cycle = CYCLE_FIELDS
        handlers = _HANDLERS
        low, high = -LIMIT, LIMIT  # lateness feeds float arithmetic: keep it in int64
        try:
            for raw in f:
                if limit >= 0:
                    if pos >= limit:
                        break
                    pos += len(raw)
                lineno += 1
                try:
                    line = raw.decode()
                except UnicodeDecodeError as exc:
                    raise LogInputError(
                        path, lineno, f"not valid UTF-8 (byte {exc.start + 1} of the line)"
                    ) from None
                try:
                    obj, end = raw_decode(line)
                except (ValueError, RecursionError):
                    if not line.strip(JSON_WS):
                        continue  # blank
                    if line[0] not in JSON_WS:
                        raise not_json(line, path, lineno) from None
                    try:  # leading whitespace: raw_decode does not skip it
                        obj, end = raw_decode(line, len(line) - len(line.lstrip(JSON_WS)))
                    except (ValueError, RecursionError):
                        raise not_json(line, path, lineno) from None
                rest = len(line) - end
                if rest and (rest > 1 or line[-1] != "\n") and line[end:].strip(JSON_WS):
                    raise not_json(line, path, lineno)
                if type(obj) is not dict:
                    continue
                event = obj.get("event")
                if event == "cycle":
                    # The hot path: one line per task per cycle. Inlined, no calls but
                    # the histogram's, because this loop is the audit's whole cost.
                    events += 1
                    try:
                        (
                            scheduler,
                            pid,
                            task,
                            index,
                            slot,
                            nominal,
                            started,
                            ended,
                            lateness,
                            jitter,
                            exec_ns,
                            skipped,
                            faulted,
                            overrun,
                        ) = get_cycle(obj)
                    except KeyError:
                        raise field_error("cycle", obj, path, lineno) from None
                    if not (
                        type(scheduler) is str
                        and type(pid) is int
                        and type(task) is str
                        and type(index) is int
                        and type(slot) is int
                        and type(nominal) is int
                        and type(started) is int
                        and type(ended) is int
                        and type(lateness) is int
                        and low <= lateness < high
                        and (jitter is None or type(jitter) is int)
                        and type(exec_ns) is int
                        and type(skipped) is int
                        and 0 <= skipped < high
                        and type(faulted) is bool
                        and type(overrun) is bool
                    ):
                        raise field_error("cycle", obj, path, lineno)
                    key = (pid, scheduler, task)
                    t = cycles.get(key)
                    if t is None:
                        # A task's first event, and any that breaks continuity, get the
                        # full check (every int within int64). In between, index and slot
                        # only step by 1 + skipped, so they cannot run away unchecked.
                        checked("cycle", obj, path, lineno)
                        t = _new_cycles(part, key, index, slot, skipped, (path, lineno), plot)
                    elif index != t.last_index + 1 or slot != t.last_slot + 1 + skipped:
                        checked("cycle", obj, path, lineno)
                        t.step_break((path, lineno), index, slot, skipped)
                    t.last_index = index
                    t.last_slot = slot
                    t.n += 1
                    if skipped:
                        t.skipped += skipped
                    if faulted:
                        t.faults += 1
                    if overrun:
                        t.overruns += 1
                    t.sx += index
                    t.sy += lateness
                    t.sxy += index * lateness
                    t.sxx += index * index
                    buf = t.buf
                    buf.append(lateness)
                    if len(buf) >= 4096:
                        t.flush()
                    if plot and t.plot is not None:
                        t.plot.add(index, lateness)
                elif type(event) is str:
                    handler = handlers.get(event)
                    if handler is not None:
                        events += 1
                        handler(part, obj, (path, lineno), plot)
        except (OSError, EOFError, zlib.error) as exc:  # I/O error or corrupt gzip mid-file
            raise LogInputError(path, lineno + 1, f"cannot read: {exc}") from None
        finally:
            part.lines += lineno
            part.events += events
            for t in part.cycles.values():
                t.flush()


def default_jobs() -> int:
    """Worker processes worth using: the CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


_Chunk = tuple[str, int, int | None, int]
"""``(path, start, stop, size)``: lines starting in ``[start, stop)``; ``stop=None`` is EOF."""


def _chunks(path: str, jobs: int) -> list[_Chunk]:
    """Byte ranges of ``path`` to scan: one, unless the file is big, plain and jobs > 1."""
    try:
        size = os.stat(path).st_size
        with open(path, "rb") as f:
            plain = f.read(2) != _GZIP_MAGIC
    except OSError:
        return [(path, 0, None, 0)]  # the scan itself reports the error, with its reason
    if jobs > 1 and plain and size >= PARALLEL_MIN_BYTES:
        step = -(-size // jobs)
        return [(path, i, min(i + step, size), min(step, size - i)) for i in range(0, size, step)]
    return [(path, 0, None, size)]


def _scan_parallel(plan: list[_Chunk], jobs: int, plot: bool) -> list[Partial]:
    # This process scans the biggest chunk itself, saving one worker's start-up.
    mine = max(range(len(plan)), key=lambda i: plan[i][3])
    # spawn, not fork: the caller may have threads, and fork would copy them half-held.
    with ProcessPoolExecutor(max_workers=jobs - 1, mp_context=get_context("spawn")) as pool:
        futures = {
            i: pool.submit(scan_chunk, p, start, stop, plot)
            for i, (p, start, stop, _) in enumerate(plan)
            if i != mine
        }
        p, start, stop, _ = plan[mine]
        own = scan_chunk(p, start, stop, plot)
        return [own if i == mine else futures[i].result() for i in range(len(plan))]


def merge(plan: Sequence[_Chunk], parts: Sequence[Partial]) -> Partial:
    """Fold chunk partials (``plan``'s order) into one; ``LogInputError`` at the first
    unreadable line, ``NeedSequential`` when a seam cannot be merged exactly."""
    merged = Partial(plan[0][0] if plan else "")
    offset = 0
    for (_, start, _, _), part in zip(plan, parts, strict=False):
        if start == 0:
            offset = 0  # a new file
        if part.error is not None:
            line, reason = part.error
            raise LogInputError(part.path, None if line is None else line + offset, reason)
        part.relocate(offset)
        offset += part.lines
        merged.extend(part)
    return merged


def scan(paths: Sequence[str], *, jobs: int = 1, plot: bool = False) -> Partial:
    """Scan ``paths`` in order into one ``Partial``, as one stream; ``LogInputError`` on
    bad input.

    ``jobs > 1`` splits big plain files into byte ranges, scanned by this
    process and ``jobs - 1`` workers; the merged result is the same as one
    sequential pass (which is what is done when a seam cannot be merged exactly).
    """
    plan = [chunk for p in paths for chunk in _chunks(p, jobs)]
    if len(plan) > len(paths):
        try:
            return merge(plan, _scan_parallel(plan, jobs, plot))
        except (OSError, BrokenProcessPool, NeedSequential):
            pass  # no semaphores, a worker killed, an inexact seam: one pass
    part = Partial(paths[0] if paths else "")
    for p in paths:
        _scan_into(part, p, 0, None, plot)
    part.current.clear()
    return part
