"""Streaming reader of gridtick's structlog JSON-lines logs, for ``gridtick audit``.

Theory of operation
-------------------
A log is read one line at a time, never whole, and every task instance keeps
bounded state (``_logacc``): counters, exact integer least-squares sums, a
``Histogram`` of lateness and (for ``--plot``) a decimated series. Nothing grows
with the number of cycles. Which lines count and how a bad one is refused:
``_logschema``.

A task instance is ``(host, pid, scheduler, task, instance)``: a name added again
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

Keys never mix two runs: each ``scheduler_started`` of one ``(host, pid,
scheduler)`` opens a new run of it (a test suite or a script running a scheduler
twice in one process), whose tasks are new instances with fresh accounts
(``TaskKey``'s ``run``). A chunk counts its own starts; merged, its run 0 is the
run going on at its seam. A ``scheduler_started`` seen again field for field in
another file is the same log given twice (under another name, or a copy):
recorded in ``Partial.repeats`` and refused by the audit.

Speed: the file is read in blocks, and a block is decoded at once by
``_logfast`` (msgspec, typed: only the fields the audit reads are built); a
block it cannot take as a whole (a line that is not a gridtick event, bad
JSON, a type error) is decoded line by line there, and each line it cannot
take is read here, in its place, with the stdlib decoder and the exact
messages. A task's first record, and any record that breaks its continuity,
also goes through the checks here.
"""

from __future__ import annotations

import contextlib
import gzip
import io
import os
import zlib
from collections.abc import Sequence
from typing import Any, Final

from ._logacc import (
    AnomalyAcc,
    CycleAcc,
    Decimator,
    LiveAcc,
    NeedSequential,
)
from ._logfast import CycleEvent, cycle_dict, scan_block
from ._logpart import HANDLERS, Name, Partial, new_cycles
from ._logschema import (
    CYCLE_FIELDS,
    DECODER,
    JSON_WS,
    LIMIT,
    LogInputError,
    TaskKey,
    Where,
    checked,
    fence_of,
    field_error,
    host_of,
    not_json,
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

_BLOCK: Final = 1 << 15
"""Bytes read at once (then cut at the last newline)."""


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


def scan_chunk(
    path: str,
    start: int = 0,
    stop: int | None = None,
    plot: bool = False,
    phase: bool = False,
    strict: bool = False,
) -> Partial:
    """Scan the lines of ``path`` that start in ``[start, stop)`` (all lines by default).

    Never raises for bad input: the first problem is returned in ``Partial.error``
    with a chunk-local line number.
    """
    part = Partial(path, phase=phase)
    try:
        _scan_into(part, path, start, stop, plot, strict)
    except LogInputError as exc:
        part.error = (exc.line, exc.reason)
    part.current.clear()  # scan-time only: no need to ship it back
    return part


def _scan_into(
    part: Partial, path: str, start: int, stop: int | None, plot: bool, strict: bool = False
) -> None:
    """Scan into ``part``; the file's last line, cut short (no newline, not JSON), is
    left out and noted in ``part.cut`` unless ``strict`` (then it is an error)."""
    f = _open(path)
    lineno = 0
    with f:
        if start:
            f.seek(start - 1)
            pos = start - 1 + len(f.readline())  # the rest of the line straddling `start`
        else:
            pos = 0
        left = None if stop is None else stop - pos  # bytes of lines starting before `stop`
        carry = b""
        try:
            while True:
                size = _BLOCK if left is None else min(_BLOCK, left)
                block = f.read(size) if size > 0 else b""
                if left is not None:
                    left -= len(block)
                if not block:
                    if carry and left is not None and left <= 0:
                        carry += f.readline()  # the last line starts before `stop`: finish it
                    if carry.endswith(b"\n"):
                        carry = carry[:-1]
                    elif carry and not strict:
                        # the file's last line has no newline: a writer killed mid-line?
                        *whole, last = carry.split(b"\n")
                        if whole:
                            lineno = _lines(part, whole, path, lineno, plot)
                        reason = _cut_short(last)
                        if reason is not None:
                            lineno += 1
                            part.cut.append((path, lineno, reason))
                            break
                        carry = last
                    if carry:
                        lineno = _lines(part, carry.split(b"\n"), path, lineno, plot)
                    break
                if carry:
                    block = carry + block
                cut = block.rfind(b"\n") + 1
                if not cut:
                    carry = block
                    continue
                carry = block[cut:]
                lineno = _block(part, block[:cut] if carry else block, path, lineno, plot)
        except (OSError, EOFError, zlib.error) as exc:  # I/O error or corrupt gzip mid-file
            line = _bad_line(path, start, lineno)
            raise LogInputError(path, line, f"cannot read: {exc}") from None
        finally:
            part.lines += lineno
            for t in part.cycles.values():
                t.flush()


def _cut_short(raw: bytes) -> str | None:
    """Why a last line without its newline is not one JSON value (``None``: it is, or
    it is blank): the line a killed writer leaves."""
    try:
        line = raw.decode()
    except UnicodeDecodeError:
        return "not valid UTF-8"
    if not line.strip(JSON_WS):
        return None
    try:
        DECODER.decode(line)
    except (ValueError, RecursionError):
        return not_json(line, "", 0).reason
    return None


def _bad_line(path: str, start: int, done: int) -> int:
    """The line a read failed at: a block read loses the lines it had decompressed, so
    read line by line again (only on this error path) up to the failure."""
    lineno = 0
    try:
        with _open(path) as f:
            if start:
                f.seek(start - 1)
                f.readline()
            for _ in f:
                lineno += 1
    except (OSError, EOFError, zlib.error, LogInputError):
        pass
    return max(lineno, done) + 1


def _block(part: Partial, block: bytes, path: str, lineno: int, plot: bool) -> int:
    """Scan whole lines (``block`` ends with a newline) that follow line ``lineno``;
    return the last one's number."""
    done = scan_block(part, block, path, lineno, plot, _rare, _first, _lines)
    if done is not None:
        return done
    return _lines(part, block[:-1].split(b"\n"), path, lineno, plot)


def _rare(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    HANDLERS[obj["event"]](part, obj, at, plot)


def _first(part: Partial, name: Name, c: CycleEvent, at: Where, plot: bool) -> CycleAcc:
    """A record of the fast path that is a task's first or breaks its continuity."""
    obj = cycle_dict(c)
    checked("cycle", obj, *at)
    t = part.current.get(name)
    if t is None:
        anchor = None if c.fence is None else c.nominal_ns
        return new_cycles(part, name, c.index, c.slot, c.skipped, at, plot, anchor)
    t.step_break(at, c.index, c.slot, c.skipped)
    return t


def _lines(part: Partial, lines: list[bytes], path: str, lineno: int, plot: bool) -> int:
    """Scan ``lines`` one by one with the exact checks (the reference path)."""
    events = 0
    cycles = part.current
    raw_decode = DECODER.raw_decode
    get_cycle = CYCLE_FIELDS
    handlers = HANDLERS
    phase = part.phase
    low, high = -LIMIT, LIMIT  # lateness feeds float arithmetic: keep it in int64
    try:
        for raw in lines:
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
            if rest and line[end:].strip(JSON_WS):
                raise not_json(line, path, lineno)
            if type(obj) is not dict:
                continue
            event = obj.get("event")
            if event == "cycle":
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
                key = (host_of("cycle", obj, path, lineno), pid, scheduler, task)
                t = cycles.get(key)
                if t is None:
                    # A task's first event, and any that breaks continuity, get the
                    # full check (every int within int64). In between, index and slot
                    # only step by 1 + skipped, so they cannot run away unchecked.
                    checked("cycle", obj, path, lineno)
                    anchor = None if fence_of(obj, path, lineno) is None else nominal
                    t = new_cycles(part, key, index, slot, skipped, (path, lineno), plot, anchor)
                elif index != t.last_index + 1 or slot != t.last_slot + 1 + skipped:
                    checked("cycle", obj, path, lineno)
                    t.step_break((path, lineno), index, slot, skipped)
                elif phase and not (low <= nominal < high and low <= started < high):
                    checked("cycle", obj, path, lineno)  # --phase stores them as int64
                t.last_index = index
                t.last_slot = slot
                if skipped:
                    t.skipped += skipped
                    if t.starts is not None:
                        t.starts.skip(slot, skipped)
                if faulted:
                    t.faults += 1
                if overrun:
                    t.overruns += 1
                buf = t.buf
                buf.append(lateness)
                if len(buf) >= 4096:
                    t.flush()
                if plot and t.plot is not None:
                    t.plot.add(index, lateness)
                if t.phase is not None:
                    t.phase.add(nominal, started)
            elif type(event) is str:
                handler = handlers.get(event)
                if handler is not None:
                    events += 1
                    handler(part, obj, (path, lineno), plot)
    finally:
        part.events += events
    return lineno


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


def _scan_parallel(
    plan: list[_Chunk], jobs: int, plot: bool, phase: bool = False, strict: bool = False
) -> list[Partial]:
    from concurrent.futures import ProcessPoolExecutor  # only for big files: keep start-up light
    from multiprocessing import get_context

    # This process scans the biggest chunk itself, saving one worker's start-up.
    mine = max(range(len(plan)), key=lambda i: plan[i][3])
    # spawn, not fork: the caller may have threads, and fork would copy them half-held.
    with ProcessPoolExecutor(max_workers=jobs - 1, mp_context=get_context("spawn")) as pool:
        futures = {
            i: pool.submit(scan_chunk, p, start, stop, plot, phase, strict)
            for i, (p, start, stop, _) in enumerate(plan)
            if i != mine
        }
        p, start, stop, _ = plan[mine]
        own = scan_chunk(p, start, stop, plot, phase, strict)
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


def scan(
    paths: Sequence[str],
    *,
    jobs: int = 1,
    plot: bool = False,
    phase: bool = False,
    strict: bool = False,
) -> Partial:
    """Scan ``paths`` in order into one ``Partial``, as one stream; ``LogInputError`` on
    bad input.

    ``jobs > 1`` splits big plain files into byte ranges, scanned by this
    process and ``jobs - 1`` workers; the merged result is the same as one
    sequential pass (which is what is done when a seam cannot be merged exactly).
    ``phase`` keeps every run's instants for ``--phase`` (``_logphase``). A file's last
    line cut short (no newline, not JSON: a writer killed mid-line) is left out and
    noted in ``Partial.cut``; with ``strict`` it is refused like any bad line.
    """
    plan = [chunk for p in paths for chunk in _chunks(p, jobs)]
    part: Partial | None = None
    if len(plan) > len(paths):
        from concurrent.futures.process import BrokenProcessPool

        # no semaphores, a worker killed, an inexact seam: one pass
        with contextlib.suppress(OSError, BrokenProcessPool, NeedSequential):
            extra = (phase, strict) if strict else (phase,) if phase else ()
            part = merge(plan, _scan_parallel(plan, jobs, plot, *extra))
    if part is None:
        part = Partial(paths[0] if paths else "", phase=phase)
        for p in paths:
            _scan_into(part, p, 0, None, plot, strict)
        part.current.clear()
    order = {p: i for i, p in enumerate(paths)}
    part.repeats.sort(key=lambda c: (order.get(c[1][0], 0), c[1][1]))
    return part
