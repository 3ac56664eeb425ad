"""The audit's fast path: a block of log lines decoded at once, typed, by msgspec.

A block of whole lines becomes one JSON array (each newline followed by a
comma, so a line holding two values, a value over two lines or a blank line
cannot decode), decoded in C into ``CycleEvent`` structs (only the fields the audit
reads, each with the type ``_logschema`` requires) or, for the other gridtick
events, structs of the fields their handlers read. A block that does not
decode as a whole (a line of another library, a blank line, bad JSON, a wrong
type, a value out of range) is decoded line by line with the same types, and
each line that does not decode goes, in its place in the log, to the reference
path of ``_logscan`` (the stdlib decoder, the exact checks and messages). A
block that is not valid UTF-8 returns ``None`` and is read line by line there
whole. This path only ever accepts what that one accepts, with the same values.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, Final, Union

import msgspec

from ._logacc import CycleAcc
from ._logschema import OPTIONAL, SPECS, Where

__all__ = ["CycleEvent", "scan_block"]

_I64 = Annotated[int, msgspec.Meta(ge=-(1 << 63), le=(1 << 63) - 1)]
_COUNT = Annotated[int, msgspec.Meta(ge=0, le=(1 << 63) - 1)]


class CycleEvent(msgspec.Struct, tag_field="event", tag="cycle", gc=False):
    """A ``cycle`` event's fields (``_logschema.SPECS["cycle"]``, plus ``host``)."""

    scheduler: str
    pid: int
    task: str
    index: int
    slot: int
    nominal_ns: _I64
    start_ns: _I64
    end_ns: int
    lateness_ns: _I64
    jitter_ns: int | None
    exec_ns: int
    skipped: _COUNT
    faulted: bool
    overrun: bool
    host: str = ""
    fence: _I64 | None = None


_EXTRA: Final[dict[str, tuple[str, ...]]] = {
    "scheduler_started": ("timebase", "replica", "replica_set", "timestamp"),
    "scheduler_stopped": ("loop_stalls", "host_stalls"),
    "cycle_window": (
        "drift_ci_ns_per_cycle",
        "split_cycles",
        "lateness_host_mean_ns",
        "lateness_loop_mean_ns",
        "lateness_dispatch_mean_ns",
        "lateness_hist",
        "slots",
        "fence",
        "standby",
    ),
    "task_failed": ("exception", "error"),
}


def _rare(event: str) -> type[msgspec.Struct]:
    names = [name for name, _ in SPECS[event]]
    names += [name for name, _ in OPTIONAL.get(event, ())]
    names += ["host", *_EXTRA.get(event, ())]
    return msgspec.defstruct(
        "Event_" + event,
        [(name, Any, msgspec.UNSET) for name in names],
        tag_field="event",
        tag=event,
    )


_RARE: Final = tuple(_rare(event) for event in SPECS if event != "cycle")
_ITEM: Any = Union[(CycleEvent, *_RARE, None)]
_DECODER: Final = msgspec.json.Decoder(list[_ITEM])
_UNSET: Final = msgspec.UNSET
_CYCLE_NAMES: Final = [name for name, _ in SPECS["cycle"]]


def as_dict(obj: msgspec.Struct) -> dict[str, Any]:
    """The event as the stdlib decoder gives it (the fields a handler reads)."""
    out: dict[str, Any] = {"event": type(obj).__struct_config__.tag}
    for name in obj.__struct_fields__:
        value = getattr(obj, name)
        if value is not _UNSET:
            out[name] = value
    return out


def cycle_dict(c: CycleEvent) -> dict[str, Any]:
    """A ``CycleEvent`` as the stdlib decoder gives it (for the full checks)."""
    out = {name: getattr(c, name) for name in _CYCLE_NAMES}
    out["event"] = "cycle"
    if c.fence is not None:
        out["fence"] = c.fence
    return out


Rare = Callable[[Any, dict[str, Any], Where, bool], None]
Break = Callable[[Any, tuple[str, int, str, str], CycleEvent, Where, bool], CycleAcc]
Lines = Callable[[Any, list[bytes], str, int, bool], int]

_LINE_DECODER: Final = msgspec.json.Decoder(_ITEM)


def scan_block(
    part: Any,
    block: bytes,
    path: str,
    lineno: int,
    plot: bool,
    rare: Rare,
    first: Break,
    lines: Lines,
) -> int | None:
    """Scan ``block`` (whole lines, the first is line ``lineno + 1``) into ``part``;
    the last line's number, or ``None`` (nothing done) if it must be read line by line.

    ``rare(part, event, where, plot)`` handles an event other than ``cycle``;
    ``first(part, name, cycle, where, plot)`` a task's first record or one that
    breaks continuity (full checks), returning its accumulator; ``lines(part, raws,
    path, lineno, plot)`` reads lines that the typed decode does not take with the
    reference path's checks and messages (it counts their events itself).
    """
    if not block.isascii():
        try:
            block.decode()
        except UnicodeDecodeError:
            return None  # the reference path says at which line
    body = block.replace(b"\n", b"\n,")
    count = len(body) - len(block)  # newlines: far cheaper than bytes.count here
    try:
        objs = _DECODER.decode(b"".join((b"[", body, b"null]")))
    except msgspec.DecodeError:  # ValidationError included
        objs = None
    if objs is not None and len(objs) == count + 1:  # else a line held two values
        part.events += count - objs.count(None) + 1  # the last null closes the array
    else:
        objs = _each(block)
        raws = sum(1 for obj in objs if obj.__class__ is bytes)
        part.events += count - objs.count(None) - raws
    _rows(part, objs, path, lineno, plot, rare, first, lines)
    return lineno + count


def _each(block: bytes) -> list[Any]:
    """The lines of ``block`` decoded one at a time with the same types; a line that
    does not decode (another library's, blank, bad JSON, a wrong type) stays ``bytes``."""
    out: list[Any] = []
    append = out.append
    decode = _LINE_DECODER.decode
    for raw in block[:-1].split(b"\n"):
        try:
            append(decode(raw))
        except msgspec.DecodeError:  # ValidationError included
            append(raw)
    return out


def _rows(
    part: Any,
    objs: list[Any],
    path: str,
    lineno: int,
    plot: bool,
    rare: Rare,
    first: Break,
    lines: Lines,
) -> None:
    """The decoded block, a record at a time (columns through ``attrgetter`` and
    ``map`` measured slower: a specialized attribute load beats them)."""
    cycles = part.current
    phase = part.phase
    # The accumulator of the last record of each task name, checked against the other
    # three parts of its key: cheaper than hashing a 4-tuple of new strings per line.
    # Forgotten at any event that may change ``part.current``.
    seen: dict[str, tuple[CycleAcc, int, str, str]] = {}
    for i, c in enumerate(objs, lineno + 1):
        if c.__class__ is CycleEvent:
            e = seen.get(c.task)
            if e is not None and e[1] == c.pid and e[2] == c.scheduler and e[3] == c.host:
                t = e[0]
            else:
                t = cycles.get((c.host, c.pid, c.scheduler, c.task))
                if t is not None:
                    seen[c.task] = (t, c.pid, c.scheduler, c.host)
            index = c.index
            slot = c.slot
            skipped = c.skipped
            if t is None or index != t.last_index + 1 or slot != t.last_slot + 1 + skipped:
                t = first(part, (c.host, c.pid, c.scheduler, c.task), c, (path, i), plot)
                seen.clear()
            t.last_index = index
            t.last_slot = slot
            if skipped:
                t.skipped += skipped
                if t.starts is not None:
                    t.starts.skip(slot, skipped)
            if c.faulted:
                t.faults += 1
            if c.overrun:
                t.overruns += 1
            buf = t.buf
            buf.append(c.lateness_ns)
            if len(buf) >= 4096:
                t.flush()
            if plot and t.plot is not None:
                t.plot.add(index, c.lateness_ns)
            if phase and t.phase is not None:
                t.phase.add(c.nominal_ns, c.start_ns)
        elif c is None:
            continue
        elif c.__class__ is bytes:
            lines(part, [c], path, i - 1, plot)
            seen.clear()
        else:
            rare(part, as_dict(c), (path, i), plot)
            seen.clear()
