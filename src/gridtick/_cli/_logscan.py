"""Streaming reader of gridtick's structlog JSON-lines logs, for ``gridtick audit``.

Theory of operation
-------------------
A log is read one line at a time, never whole, and every task keeps bounded
state: counters, exact integer least-squares sums, a ``Histogram`` of lateness
and (for ``--plot``) a decimated series. Nothing grows with the number of cycles.

Line rules: blank lines are skipped; every other line must be one JSON value
(NaN/Infinity are not JSON); values that are not objects, objects without a
string ``"event"`` and events gridtick does not emit are ignored. An event
gridtick does emit must carry its fields with the right JSON types (ints are
ints, never bools or floats), else the whole audit stops with
``LogInputError`` naming the file, the line and the field.

A task is ``(pid, scheduler, task)``. Its ``cycle`` events (when logged) must
be gap-free: ``index == prev.index + 1`` and ``slot == prev.slot + 1 +
skipped``. Its ``cycle_window`` summaries must tile the run: each window is
``cycles == last_index - first_index + 1``, starts at the index after the
previous one, and ``last_slot - prev.last_slot == cycles + skipped``. A task's
very first record (index 0) never skips; a log that starts mid-run is audited
over the span it shows. Any break is recorded as an accounting problem, with
where it was seen (the report decides the verdict).

A file, or a byte range of a large one, is scanned into a ``Partial``.
Partials are merged in order, checking the same continuity across each seam,
so scanning a big file in two processes gives exactly the result of one pass.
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
from operator import itemgetter
from typing import Any, Final

from .._exceptions import GridtickError
from .._stats import Histogram

__all__ = [
    "PARALLEL_MIN_BYTES",
    "CycleAcc",
    "Decimator",
    "LogInputError",
    "Partial",
    "TaskKey",
    "WindowAcc",
    "default_jobs",
    "scan",
    "scan_chunk",
]

TaskKey = tuple[int, str, str]
"""``(pid, scheduler, task)``: one task of one scheduler of one process."""

Where = tuple[str, int]
"""``(path, line)`` of the line that showed something."""

PARALLEL_MIN_BYTES: Final = 64 << 20
"""A plain file at least this big is split across worker processes (below it,
process start-up costs more than the second core saves)."""

_PLOT_POINTS: Final = 2000
"""Buckets kept per plotted series (each bucket: min and max of its points)."""

_GZIP_MAGIC: Final = b"\x1f\x8b"
_JSON_WS: Final = " \t\r\n"


class LogInputError(GridtickError, ValueError):
    """A log cannot be read as gridtick telemetry (exit 2).

    CLI-internal, never raised out of ``gridtick audit``'s ``run()``, hence
    defined here rather than in the public hierarchy.
    """

    def __init__(self, path: str, line: int | None, reason: str) -> None:
        self.path = path
        self.line = line
        self.reason = reason
        where = path if line is None else f"{path}:{line}"
        super().__init__(f"{where}: {reason}")


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


# One decoder for the whole scan. ``raw_decode`` is what ``json.loads`` runs,
# minus two whitespace regex passes and a few calls: ~25 % less time per line.
_DECODER: Final = json.JSONDecoder(parse_constant=_reject_constant)


# --- field specs ----------------------------------------------------------------------------

_INT, _COUNT, _STR, _BOOL, _FLOAT, _INT_OR_NULL = range(6)
_KIND_TEXT: Final = {
    _INT: "an integer",
    _COUNT: "an integer >= 0",
    _STR: "a string",
    _BOOL: "true or false",
    _FLOAT: "a number",
    _INT_OR_NULL: "an integer or null",
}
_Spec = tuple[tuple[str, int], ...]

_WHO: Final[_Spec] = (("scheduler", _STR), ("pid", _INT))
_SPECS: Final[dict[str, _Spec]] = {
    "scheduler_started": (
        *_WHO,
        ("mode", _STR),
        ("epoch_ns", _INT),
        ("base_period_ns", _INT),
        ("tasks", _COUNT),
    ),
    "scheduler_stopped": (*_WHO, ("reason", _STR), ("cycles", _COUNT)),
    "cycle_window": (
        *_WHO,
        ("task", _STR),
        ("period_ns", _COUNT),  # 0 for event-triggered tasks
        ("cycles", _COUNT),
        ("first_index", _INT),
        ("last_index", _INT),
        ("first_slot", _INT),
        ("last_slot", _INT),
        ("skipped", _COUNT),
        ("overruns", _COUNT),
        ("faults", _COUNT),
        ("lateness_min_ns", _INT),
        ("lateness_mean_ns", _INT),
        ("lateness_max_ns", _INT),
        ("lateness_p99_ns", _INT),
        ("drift_ns_per_cycle", _FLOAT),
        ("window_start_ns", _INT),
        ("window_end_ns", _INT),
    ),
    "cycle": (
        *_WHO,
        ("task", _STR),
        ("index", _INT),
        ("slot", _INT),
        ("nominal_ns", _INT),
        ("start_ns", _INT),
        ("end_ns", _INT),
        ("lateness_ns", _INT),
        ("jitter_ns", _INT_OR_NULL),
        ("exec_ns", _INT),
        ("skipped", _COUNT),
        ("faulted", _BOOL),
        ("overrun", _BOOL),
    ),
    "slot_skipped": (*_WHO, ("task", _STR), ("index", _INT), ("skipped", _COUNT), ("slot", _INT)),
    "task_overrun": (
        *_WHO,
        ("task", _STR),
        ("index", _INT),
        ("exec_ns", _INT),
        ("period_ns", _INT),
    ),
    # ``exception`` is optional and free-form: structlog's format_exc_info makes it a
    # string, dict_tracebacks a list, and without either processor it is absent.
    "task_failed": (*_WHO, ("task", _STR), ("index", _INT)),
}
_GET: Final = {name: itemgetter(*(k for k, _ in spec)) for name, spec in _SPECS.items()}


_LIMIT: Final = 1 << 63
"""Integers must fit int64, like every ``*_ns`` the library writes; bigger ones are
corruption, and would overflow the float arithmetic of the report."""


def _fits(value: object, kind: int) -> bool:
    if kind == _STR:
        return type(value) is str
    if kind == _BOOL:
        return type(value) is bool
    if kind == _INT_OR_NULL and value is None:
        return True
    if type(value) is int:
        return (0 if kind == _COUNT else -_LIMIT) <= value < _LIMIT
    # JSON has one number type: 0 is as good as 0.0 for a float field.
    return kind == _FLOAT and type(value) is float


def _shown(value: object) -> str:
    text = json.dumps(value, ensure_ascii=True, default=repr)
    return text if len(text) <= 40 else text[:37] + "..."


def _field_error(event: str, obj: dict[str, Any], path: str, line: int) -> LogInputError:
    """The first missing or ill-typed field of a gridtick event, as an error."""
    for name, kind in _SPECS[event]:
        if name not in obj:
            return LogInputError(path, line, f'{event} event has no "{name}" field')
        value = obj[name]
        if _fits(value, kind):
            continue
        rule = _KIND_TEXT[kind]
        if type(value) is int and kind != _STR and kind != _BOOL and abs(value) >= _LIMIT:
            rule = "within the int64 range"
        return LogInputError(
            path, line, f'{event} event: "{name}" must be {rule} (got {_shown(value)})'
        )
    raise AssertionError(f"{event} event at {path}:{line} has no bad field")  # pragma: no cover


def _checked(event: str, obj: dict[str, Any], path: str, line: int) -> tuple[Any, ...]:
    """The fields of ``event`` in spec order, validated; ``LogInputError`` if not."""
    try:
        values: tuple[Any, ...] = _GET[event](obj)
    except KeyError:
        raise _field_error(event, obj, path, line) from None
    for value, (_, kind) in zip(values, _SPECS[event], strict=True):
        if not _fits(value, kind):
            raise _field_error(event, obj, path, line)
    return values


# --- accumulators ---------------------------------------------------------------------------


class Decimator:
    """A bounded series for plotting: buckets of consecutive points, each kept as min/max."""

    __slots__ = ("_count", "_hi", "_lo", "_x", "his", "los", "stride", "xs")

    def __init__(self) -> None:
        self.xs: list[int] = []
        self.los: list[int] = []
        self.his: list[int] = []
        self.stride = 1
        self._count = 0
        self._x = self._lo = self._hi = 0

    def add(self, x: int, y: int) -> None:
        """Append one point (``x`` ascending)."""
        if self._count:
            if y < self._lo:
                self._lo = y
            elif y > self._hi:
                self._hi = y
        else:
            self._x, self._lo, self._hi = x, y, y
        self._count += 1
        if self._count >= self.stride:
            self._close()

    def _close(self) -> None:
        if self._count:
            self.xs.append(self._x)
            self.los.append(self._lo)
            self.his.append(self._hi)
            self._count = 0
        while len(self.xs) > _PLOT_POINTS:
            self._halve()

    def _halve(self) -> None:
        xs, los, his = self.xs, self.los, self.his
        self.xs = xs[::2]
        self.los = [min(los[i : i + 2]) for i in range(0, len(los), 2)]
        self.his = [max(his[i : i + 2]) for i in range(0, len(his), 2)]
        self.stride *= 2

    def extend(self, later: Decimator) -> None:
        """Append ``later``'s points (a later part of the same series)."""
        self._close()
        later._close()
        self.xs += later.xs
        self.los += later.los
        self.his += later.his
        self.stride = max(self.stride, later.stride)
        self._close()

    def series(self) -> tuple[list[int], list[int], list[int]]:
        """``(x, min, max)`` per bucket, the last partial bucket included."""
        self._close()
        return self.xs, self.los, self.his


class CycleAcc:
    """What one task's ``cycle`` events add up to (one chunk, or merged chunks)."""

    __slots__ = (
        "buf",
        "faults",
        "first_at",
        "first_index",
        "first_skipped",
        "first_slot",
        "gaps",
        "hist",
        "last_index",
        "last_slot",
        "n",
        "overruns",
        "plot",
        "problem",
        "problem_at",
        "skipped",
        "sx",
        "sxx",
        "sxy",
        "sy",
    )

    def __init__(self, index: int, slot: int, skipped: int, at: Where, plot: bool) -> None:
        self.first_index, self.first_slot, self.first_skipped, self.first_at = (
            index,
            slot,
            skipped,
            at,
        )
        # The scanner checks continuity against last_*: seed them so the first record passes.
        self.last_index, self.last_slot = index - 1, slot - 1 - skipped
        self.n = self.skipped = self.overruns = self.faults = 0
        # Least squares of lateness over index as exact ints (``_stats.LinearFit``'s
        # method, inlined on the hot path and mergeable across chunks).
        self.sx = self.sy = self.sxy = self.sxx = 0
        self.hist = Histogram()
        # Lateness waits here and is recorded in batches: the histogram's dict stays
        # in cache for a whole batch instead of competing with every parsed line.
        self.buf: list[int] = []
        self.gaps = 0
        self.problem: str | None = None
        self.problem_at: Where | None = None
        self.plot = Decimator() if plot else None

    def flush(self) -> None:
        """Record the buffered lateness values into ``hist``."""
        record = self.hist.record
        for value in self.buf:
            record(value)
        self.buf.clear()

    def gap(self, at: Where, index: int, slot: int, skipped: int) -> None:
        """Record a break in continuity seen at ``at`` (keeps the first one's text)."""
        self.gaps += 1
        if self.problem is not None:
            return
        if index != self.last_index + 1:
            self.problem = f"cycle index {index} follows {self.last_index}"
        else:
            self.problem = (
                f"cycle slot {slot} follows slot {self.last_slot} with skipped {skipped} "
                f"(expected slot {self.last_slot + 1 + skipped})"
            )
        self.problem_at = at

    def extend(self, later: CycleAcc) -> None:
        """Fold in ``later``, the same task's next events, checking the seam."""
        if (
            later.first_index != self.last_index + 1
            or later.first_slot != self.last_slot + 1 + later.first_skipped
        ):
            self.gap(later.first_at, later.first_index, later.first_slot, later.first_skipped)
        if self.problem is None and later.problem is not None:
            self.problem, self.problem_at = later.problem, later.problem_at
        self.gaps += later.gaps
        self.last_index, self.last_slot = later.last_index, later.last_slot
        self.n += later.n
        self.skipped += later.skipped
        self.overruns += later.overruns
        self.faults += later.faults
        self.sx += later.sx
        self.sy += later.sy
        self.sxy += later.sxy
        self.sxx += later.sxx
        self.flush()
        later.flush()
        self.hist.merge(later.hist)
        if self.plot is not None and later.plot is not None:
            self.plot.extend(later.plot)

    def relocate(self, path: str, offset: int) -> None:
        """Shift every stored line number by ``offset`` (chunk-local to file-absolute)."""
        self.first_at = (path, self.first_at[1] + offset)
        if self.problem_at is not None:
            self.problem_at = (path, self.problem_at[1] + offset)

    def slope(self) -> float | None:
        """Least-squares drift, ns per cycle; ``None`` with fewer than 2 cycles."""
        den = self.n * self.sxx - self.sx * self.sx
        if den == 0:
            return None
        return (self.n * self.sxy - self.sx * self.sy) / den


class WindowAcc:
    """What one task's ``cycle_window`` summaries add up to."""

    __slots__ = (
        "cycles",
        "drift",
        "faults",
        "first_at",
        "first_index",
        "first_prev_slot",
        "first_slot",
        "last_index",
        "last_slot",
        "lmax",
        "lmin",
        "mean_sum",
        "n",
        "overruns",
        "p99max",
        "period_ns",
        "plot_max",
        "plot_p99",
        "problem",
        "problem_at",
        "problems",
        "skipped",
    )

    def __init__(self, first_index: int, first_slot: int, prev_slot: int, at: Where) -> None:
        self.first_index, self.first_slot, self.first_at = first_index, first_slot, at
        # The slot before the first window's first record, implied by its identity:
        # first_slot - 1 when that record skipped nothing (a task's first record never does).
        self.first_prev_slot = prev_slot
        self.last_index, self.last_slot = first_index - 1, prev_slot
        self.n = self.cycles = self.skipped = self.overruns = self.faults = 0
        self.lmin: int | None = None
        self.lmax: int | None = None
        self.p99max: int | None = None
        self.mean_sum = 0
        self.drift = 0.0
        self.period_ns = 0
        self.problems = 0
        self.problem: str | None = None
        self.problem_at: Where | None = None
        self.plot_max: Decimator | None = None
        self.plot_p99: Decimator | None = None

    def problem_seen(self, at: Where, text: str) -> None:
        """Record an accounting problem (keeps the first one's text)."""
        self.problems += 1
        if self.problem is None:
            self.problem, self.problem_at = text, at

    def seam_problem(self, first_index: int, prev_slot: int) -> str | None:
        """What is wrong with a window starting at ``first_index`` after ``prev_slot``."""
        if first_index != self.last_index + 1:
            return (
                f"cycle_window starts at index {first_index}, expected {self.last_index + 1} "
                f"(the previous window ended at index {self.last_index})"
            )
        if prev_slot != self.last_slot:
            return (
                f"cycle_window slots do not follow on: the previous window ended at slot "
                f"{self.last_slot}, this one accounts from slot {prev_slot + 1}"
            )
        return None

    def extend(self, later: WindowAcc) -> None:
        """Fold in ``later``, the same task's next windows, checking the seam."""
        text = self.seam_problem(later.first_index, later.first_prev_slot)
        if text is not None:
            self.problem_seen(later.first_at, text)
        if later.problem is not None and later.problem_at is not None:
            self.problem_seen(later.problem_at, later.problem)
            self.problems += later.problems - 1
        self.last_index, self.last_slot = later.last_index, later.last_slot
        self.n += later.n
        self.cycles += later.cycles
        self.skipped += later.skipped
        self.overruns += later.overruns
        self.faults += later.faults
        self.mean_sum += later.mean_sum
        self.lmin = _opt_min(self.lmin, later.lmin)
        self.lmax = _opt_max(self.lmax, later.lmax)
        self.p99max = _opt_max(self.p99max, later.p99max)
        self.drift, self.period_ns = later.drift, later.period_ns  # the latest is cumulative
        if self.plot_max is not None and later.plot_max is not None:
            self.plot_max.extend(later.plot_max)
        if self.plot_p99 is not None and later.plot_p99 is not None:
            self.plot_p99.extend(later.plot_p99)

    def relocate(self, path: str, offset: int) -> None:
        """Shift every stored line number by ``offset``."""
        self.first_at = (path, self.first_at[1] + offset)
        if self.problem_at is not None:
            self.problem_at = (path, self.problem_at[1] + offset)


def _opt_min(a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else min(a, b)


def _opt_max(a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else max(a, b)


@dataclass(slots=True)
class AnomalyAcc:
    """Counts of the (throttled, informative) anomaly events of one task."""

    slot_skipped: int = 0
    """``slot_skipped`` events (count)."""
    slots_reported_skipped: int = 0
    """Sum of their ``skipped`` fields (slots)."""
    task_overrun: int = 0
    """``task_overrun`` events (count)."""
    task_failed: int = 0
    """``task_failed`` events (count)."""
    last_error: str | None = None
    """Last line of the latest failure's exception text, if it had one."""

    def extend(self, later: AnomalyAcc) -> None:
        """Add ``later``'s counts."""
        self.slot_skipped += later.slot_skipped
        self.slots_reported_skipped += later.slots_reported_skipped
        self.task_overrun += later.task_overrun
        self.task_failed += later.task_failed
        if later.last_error is not None:
            self.last_error = later.last_error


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
    modes: dict[tuple[int, str], str] = field(default_factory=dict)
    """``(pid, scheduler)`` -> ``mode`` of its ``scheduler_started``."""

    def relocate(self, offset: int) -> None:
        """Make every stored line number file-absolute (this chunk starts after ``offset``)."""
        if not offset:
            return
        for c in self.cycles.values():
            c.relocate(self.path, offset)
        for w in self.windows.values():
            w.relocate(self.path, offset)

    def extend(self, later: Partial) -> None:
        """Fold in ``later`` (the next chunk or file, in order)."""
        self.lines += later.lines
        self.events += later.events
        for key, c in later.cycles.items():
            mine = self.cycles.get(key)
            if mine is None:
                self.cycles[key] = c
            else:
                mine.extend(c)
        for key, w in later.windows.items():
            mw = self.windows.get(key)
            if mw is None:
                self.windows[key] = w
            else:
                mw.extend(w)
        for key, a in later.anomalies.items():
            self.anomalies.setdefault(key, AnomalyAcc()).extend(a)
        self.modes.update(later.modes)


# --- the rare events ------------------------------------------------------------------------


def _on_window(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    (
        scheduler,
        pid,
        task,
        period_ns,
        cycles,
        first_index,
        last_index,
        first_slot,
        last_slot,
        skipped,
        overruns,
        faults,
        lmin,
        lmean,
        lmax,
        p99,
        drift,
        _ws,
        _we,
    ) = _checked("cycle_window", obj, *at)
    if type(drift) is float and not math.isfinite(drift):  # 1e999 parses as inf
        raise LogInputError(*at, f'cycle_window event: "drift_ns_per_cycle" is {drift}')
    key = (pid, scheduler, task)
    prev_slot = last_slot - cycles - skipped
    w = part.windows.get(key)
    if w is None:
        w = part.windows[key] = WindowAcc(first_index, first_slot, prev_slot, at)
        if plot:
            w.plot_max, w.plot_p99 = Decimator(), Decimator()
    else:
        text = w.seam_problem(first_index, prev_slot)
        if text is not None:
            w.problem_seen(at, text)
    if cycles != last_index - first_index + 1:
        w.problem_seen(
            at,
            f"cycle_window covers index {first_index}..{last_index} but counts {cycles} cycles",
        )
    elif prev_slot >= first_slot:
        w.problem_seen(
            at,
            f"cycle_window spans slots {first_slot}..{last_slot} "
            f"but accounts for {cycles} cycles + {skipped} skipped",
        )
    if cycles:  # a window of no cycle (the final account of skipped slots) has 0 lateness
        if w.plot_max is not None and w.plot_p99 is not None:
            w.plot_max.add(w.n, lmax)
            w.plot_p99.add(w.n, p99)
        w.mean_sum += lmean * cycles
        w.lmin = _opt_min(w.lmin, lmin)
        w.lmax = _opt_max(w.lmax, lmax)
        w.p99max = _opt_max(w.p99max, p99)
    w.n += 1
    w.last_index, w.last_slot = last_index, last_slot
    w.cycles += cycles
    w.skipped += skipped
    w.overruns += overruns
    w.faults += faults
    w.drift = float(drift)
    w.period_ns = period_ns


def _on_started(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, mode, *_ = _checked("scheduler_started", obj, *at)
    part.modes[pid, scheduler] = mode


def _on_stopped(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    _checked("scheduler_stopped", obj, *at)  # validated; its totals span all tasks


def _on_slot_skipped(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _index, skipped, _slot = _checked("slot_skipped", obj, *at)
    a = part.anomalies.setdefault((pid, scheduler, task), AnomalyAcc())
    a.slot_skipped += 1
    a.slots_reported_skipped += skipped


def _on_overrun(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, *_ = _checked("task_overrun", obj, *at)
    part.anomalies.setdefault((pid, scheduler, task), AnomalyAcc()).task_overrun += 1


def _on_failed(part: Partial, obj: dict[str, Any], at: Where, plot: bool) -> None:
    scheduler, pid, task, _index = _checked("task_failed", obj, *at)
    a = part.anomalies.setdefault((pid, scheduler, task), AnomalyAcc())
    a.task_failed += 1
    text = obj.get("exception")
    if not isinstance(text, str) or not text.strip():
        text = obj.get("error")  # the scheduler also logs repr(exc) under "error"
    if isinstance(text, str) and text.strip():
        a.last_error = text.strip().splitlines()[-1][:200]


_Handler = Callable[[Partial, dict[str, Any], Where, bool], None]
_HANDLERS: Final[dict[str, _Handler]] = {
    "cycle_window": _on_window,
    "scheduler_started": _on_started,
    "scheduler_stopped": _on_stopped,
    "slot_skipped": _on_slot_skipped,
    "task_overrun": _on_overrun,
    "task_failed": _on_failed,
}


def _not_json(line: str, path: str, lineno: int) -> LogInputError:
    try:
        _DECODER.decode(line)
    except json.JSONDecodeError as exc:
        return LogInputError(path, lineno, f"not valid JSON: {exc.msg} (column {exc.colno})")
    except RecursionError:
        return LogInputError(path, lineno, "not valid JSON: nested too deeply")
    except ValueError as exc:  # NaN/Infinity, or an int past Python's digit limit
        return LogInputError(path, lineno, f"not valid JSON: {exc}")
    raise AssertionError("the line parsed the second time")  # pragma: no cover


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
        cycles = part.cycles
        raw_decode = _DECODER.raw_decode
        get_cycle = _GET["cycle"]
        handlers = _HANDLERS
        low, high = -_LIMIT, _LIMIT  # lateness feeds float arithmetic: keep it in int64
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
                    if not line.strip(_JSON_WS):
                        continue  # blank
                    if line[0] not in _JSON_WS:
                        raise _not_json(line, path, lineno) from None
                    try:  # leading whitespace: raw_decode does not skip it
                        obj, end = raw_decode(line, len(line) - len(line.lstrip(_JSON_WS)))
                    except (ValueError, RecursionError):
                        raise _not_json(line, path, lineno) from None
                rest = len(line) - end
                if rest and (rest > 1 or line[-1] != "\n") and line[end:].strip(_JSON_WS):
                    raise _not_json(line, path, lineno)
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
                        raise _field_error("cycle", obj, path, lineno) from None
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
                        raise _field_error("cycle", obj, path, lineno)
                    key = (pid, scheduler, task)
                    t = cycles.get(key)
                    if t is None:
                        # A task's first event, and any that breaks continuity, get the
                        # full check (every int within int64). In between, index and slot
                        # only step by 1 + skipped, so they cannot run away unchecked.
                        _checked("cycle", obj, path, lineno)
                        t = cycles[key] = CycleAcc(index, slot, skipped, (path, lineno), plot)
                    elif index != t.last_index + 1 or slot != t.last_slot + 1 + skipped:
                        _checked("cycle", obj, path, lineno)
                        t.gap((path, lineno), index, slot, skipped)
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
            part.lines = lineno
            part.events = events
            for t in cycles.values():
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


def scan(paths: Sequence[str], *, jobs: int = 1, plot: bool = False) -> Partial:
    """Scan ``paths`` in order into one merged ``Partial``; ``LogInputError`` on bad input.

    ``jobs > 1`` splits big plain files into byte ranges, scanned by this
    process and ``jobs - 1`` workers; the merged result is the same as one
    sequential pass.
    """
    plan = [chunk for p in paths for chunk in _chunks(p, jobs)]
    parts: list[Partial] = []
    if len(plan) > len(paths):
        try:
            parts = _scan_parallel(plan, jobs, plot)
        except (OSError, BrokenProcessPool):  # no semaphores, a worker killed: one process
            parts = []
    if not parts:
        for p, start, stop, _ in plan:
            parts.append(scan_chunk(p, start, stop, plot))
            if parts[-1].error is not None:
                break  # nothing after the first unreadable line matters
    merged = Partial(paths[0] if paths else "")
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
