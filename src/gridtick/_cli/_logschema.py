"""The events ``gridtick audit`` reads: their fields, types, and how a line is refused.

Line rules: blank lines are skipped; every other line must be one JSON value
(NaN/Infinity are not JSON); values that are not objects, objects without a
string ``"event"`` and events gridtick does not emit are ignored. An event
gridtick does emit must carry its fields with the right JSON types (ints are
ints, never bools or floats, and fit int64), else the whole audit stops with
``LogInputError`` naming the file, the line and the field.

Fields added to an event in a later release are *optional* here: a log written
before them still reads, with the documented default (``cycle_window``'s
``paused`` and ``segment`` are 0 in a 0.1 log). When present they are checked
like the others. ``cycle_window``'s ``drift_ci_ns_per_cycle`` (a number >= 0 or
null) is read by the scan itself: absent is not 0 but "not logged", which the
report tells apart from null ("too few cycles"); its ``lateness_hist`` (0.2) is checked
against the window itself (``_logwin.window_hist``). Every event's ``host`` (0.2: the
machine, bound with ``pid``) is optional too: absent is ``""``, present it must be a
string. ``scheduler_started``'s ``timebase`` (0.2) is ``"monotonic"`` when absent.
The replica fields (0.3: ``scheduler_started``'s ``replica``/``replica_set``, a
``cycle``'s ``fence``, a ``cycle_window``'s ``slots``/``fence``/``standby``) are
absent in logs of schedulers without replicas, and checked where present
(``_logreplicas``).
"""

from __future__ import annotations

import json
from operator import itemgetter
from typing import Any, Final

from .._exceptions import GridtickError

__all__ = [
    "BOOL",
    "COUNT",
    "CYCLE_FIELDS",
    "DECODER",
    "FLOAT",
    "INT",
    "INT_OR_NULL",
    "JSON_WS",
    "LIMIT",
    "OPTIONAL",
    "SPECS",
    "STR",
    "LogInputError",
    "TaskKey",
    "Where",
    "checked",
    "fence_of",
    "field_error",
    "host_of",
    "not_json",
    "optional",
    "timebase_of",
]

TaskKey = tuple[str, int, str, int, str, int]
"""``(host, pid, scheduler, run, task, instance)``: one task instance of one run of one
scheduler of one process of one machine (``host`` is ``""`` in logs written before 0.2,
which lack it). ``run`` counts the ``scheduler_started`` events of that ``(host, pid,
scheduler)`` seen so far (1 for the first run; 0 for events before any in the log; a
scheduler run again in the same process is 2, ...). ``instance`` counts the
``task_removed`` events of that name in that run seen before (0 for the first task of
that name; a name added again after its removal is 1, ...)."""

Where = tuple[str, int]
"""``(path, line)`` of the line that showed something."""

JSON_WS: Final = " \t\r\n"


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
DECODER: Final = json.JSONDecoder(parse_constant=_reject_constant)


def not_json(line: str, path: str, lineno: int) -> LogInputError:
    """Why ``line`` is not one JSON value, as an error."""
    try:
        DECODER.decode(line)
    except json.JSONDecodeError as exc:
        return LogInputError(path, lineno, f"not valid JSON: {exc.msg} (column {exc.colno})")
    except RecursionError:
        return LogInputError(path, lineno, "not valid JSON: nested too deeply")
    except ValueError as exc:  # NaN/Infinity, or an int past Python's digit limit
        return LogInputError(path, lineno, f"not valid JSON: {exc}")
    raise AssertionError("the line parsed the second time")  # pragma: no cover


# --- field specs ----------------------------------------------------------------------------

INT, COUNT, STR, BOOL, FLOAT, INT_OR_NULL = range(6)
_KIND_TEXT: Final = {
    INT: "an integer",
    COUNT: "an integer >= 0",
    STR: "a string",
    BOOL: "true or false",
    FLOAT: "a number",
    INT_OR_NULL: "an integer or null",
}
_Spec = tuple[tuple[str, int], ...]

_WHO: Final[_Spec] = (("scheduler", STR), ("pid", INT))
SPECS: Final[dict[str, _Spec]] = {
    "scheduler_started": (
        *_WHO,
        ("mode", STR),
        ("epoch_ns", INT),
        ("base_period_ns", INT),
        ("tasks", COUNT),
    ),
    "scheduler_stopped": (*_WHO, ("reason", STR), ("cycles", COUNT)),
    "cycle_window": (
        *_WHO,
        ("task", STR),
        ("period_ns", COUNT),  # 0 for event-triggered tasks
        ("cycles", COUNT),
        ("first_index", INT),
        ("last_index", INT),
        ("first_slot", INT),
        ("last_slot", INT),
        ("skipped", COUNT),
        ("overruns", COUNT),
        ("faults", COUNT),
        ("lateness_min_ns", INT),
        ("lateness_mean_ns", INT),
        ("lateness_max_ns", INT),
        ("lateness_p99_ns", INT),
        ("drift_ns_per_cycle", FLOAT),
        ("window_start_ns", INT),
        ("window_end_ns", INT),
    ),
    "cycle": (
        *_WHO,
        ("task", STR),
        ("index", INT),
        ("slot", INT),
        ("nominal_ns", INT),
        ("start_ns", INT),
        ("end_ns", INT),
        ("lateness_ns", INT),
        ("jitter_ns", INT_OR_NULL),
        ("exec_ns", INT),
        ("skipped", COUNT),
        ("faulted", BOOL),
        ("overrun", BOOL),
    ),
    "slot_skipped": (*_WHO, ("task", STR), ("index", INT), ("skipped", COUNT), ("slot", INT)),
    "task_overrun": (
        *_WHO,
        ("task", STR),
        ("index", INT),
        ("exec_ns", INT),
        ("period_ns", INT),
    ),
    # ``exception`` is optional and free-form: structlog's format_exc_info makes it a
    # string, dict_tracebacks a list, and without either processor it is absent.
    "task_failed": (*_WHO, ("task", STR), ("index", INT)),
    # The live task set (0.2): the fields the audit reads, and the instants. The rest
    # (task_added's group, period and offset; the first slots, which event tasks lack)
    # are not read, so a log is never refused over them.
    "task_added": (*_WHO, ("task", STR), ("kind", STR)),
    "task_removed": (
        *_WHO,
        ("task", STR),
        ("at_ns", INT),
        ("cycles", COUNT),
        ("skipped_slots", COUNT),
        ("paused_slots", COUNT),
    ),
    "task_paused": (*_WHO, ("task", STR), ("at_ns", INT)),
    "task_resumed": (*_WHO, ("task", STR), ("at_ns", INT), ("paused_slots", COUNT)),
    "task_rescheduled": (
        *_WHO,
        ("task", STR),
        ("period_ns", COUNT),
        ("offset_ns", INT),
        ("first_slot_ns", INT),
        ("segment", COUNT),
    ),
    # Replicas (0.3, SPEC §14): ownership of a "one" task moving (``_logreplicas``).
    "task_acquired": (
        *_WHO,
        ("task", STR),
        ("replica", STR),
        ("fence", INT),
        ("first_slot", INT),
        ("handover_slots", COUNT),
    ),
    "task_released": (
        *_WHO,
        ("task", STR),
        ("replica", STR),
        ("fence", INT),
        ("last_slot", INT_OR_NULL),  # null: nothing started under the grant
        ("reason", STR),
    ),
    "replica_lease_lost": (*_WHO, ("replica", STR)),
}
_GET: Final = {name: itemgetter(*(k for k, _ in spec)) for name, spec in SPECS.items()}
CYCLE_FIELDS: Final = _GET["cycle"]
"""The fields of a ``cycle`` event in spec order, unchecked (the scan's hot path)."""

OPTIONAL: Final[dict[str, _Spec]] = {
    "cycle_window": (("paused", COUNT), ("segment", COUNT)),  # 0.2; absent = 0
}
"""Fields an event may lack (older logs); absent, they read as 0."""

LIMIT: Final = 1 << 63
"""Integers must fit int64, like every ``*_ns`` the library writes; bigger ones are
corruption, and would overflow the float arithmetic of the report."""


def _fits(value: object, kind: int) -> bool:
    if kind == STR:
        return type(value) is str
    if kind == BOOL:
        return type(value) is bool
    if kind == INT_OR_NULL and value is None:
        return True
    if type(value) is int:
        return (0 if kind == COUNT else -LIMIT) <= value < LIMIT
    # JSON has one number type: 0 is as good as 0.0 for a float field.
    return kind == FLOAT and type(value) is float


def _shown(value: object) -> str:
    text = json.dumps(value, ensure_ascii=True, default=repr)
    return text if len(text) <= 40 else text[:37] + "..."


def _bad(event: str, name: str, kind: int, value: object, path: str, line: int) -> LogInputError:
    rule = _KIND_TEXT[kind]
    if type(value) is int and kind != STR and kind != BOOL and abs(value) >= LIMIT:
        rule = "within the int64 range"
    text = f'{event} event: "{name}" must be {rule} (got {_shown(value)})'
    return LogInputError(path, line, text)


def field_error(event: str, obj: dict[str, Any], path: str, line: int) -> LogInputError:
    """The first missing or ill-typed field of a gridtick event, as an error."""
    for name, kind in SPECS[event]:
        if name not in obj:
            return LogInputError(path, line, f'{event} event has no "{name}" field')
        value = obj[name]
        if not _fits(value, kind):
            return _bad(event, name, kind, value, path, line)
    raise AssertionError(f"{event} event at {path}:{line} has no bad field")  # pragma: no cover


def checked(event: str, obj: dict[str, Any], path: str, line: int) -> tuple[Any, ...]:
    """The fields of ``event`` in spec order, validated; ``LogInputError`` if not."""
    try:
        values: tuple[Any, ...] = _GET[event](obj)
    except KeyError:
        raise field_error(event, obj, path, line) from None
    for value, (_, kind) in zip(values, SPECS[event], strict=True):
        if not _fits(value, kind):
            raise field_error(event, obj, path, line)
    return values


def optional(event: str, obj: dict[str, Any], path: str, line: int) -> list[Any]:
    """The optional fields of ``event`` in spec order (0 when absent), validated."""
    out = []
    for name, kind in OPTIONAL[event]:
        value = obj.get(name, 0)
        if not _fits(value, kind):
            raise _bad(event, name, kind, value, path, line)
        out.append(value)
    return out


def count_of(event: str, name: str, obj: dict[str, Any], path: str, line: int) -> int | None:
    """An optional count field (``None`` when absent: older logs, or not measured), validated."""
    value = obj.get(name)
    if value is not None and not _fits(value, COUNT):
        raise _bad(event, name, COUNT, value, path, line)
    return value


def fence_of(obj: dict[str, Any], path: str, line: int) -> int | None:
    """A ``cycle`` event's ``fence`` (0.3: a ``"one"`` task's run; ``None`` when absent or
    null, any other task's), validated."""
    fence = obj.get("fence")
    if fence is not None and not _fits(fence, INT):
        raise _bad("cycle", "fence", INT, fence, path, line)
    return fence


def host_of(event: str, obj: dict[str, Any], path: str, line: int) -> str:
    """An event's ``host`` (``""`` when absent: a log written before 0.2), validated."""
    host = obj.get("host", "")
    if type(host) is not str:
        raise _bad(event, "host", STR, host, path, line)
    return host


def timebase_of(obj: dict[str, Any], path: str, line: int) -> str:
    """``scheduler_started``'s ``timebase`` (``"monotonic"`` when absent), validated."""
    timebase = obj.get("timebase", "monotonic")
    if timebase not in ("monotonic", "realtime"):
        text = json.dumps(timebase, default=repr)[:40]
        raise LogInputError(
            path,
            line,
            f'scheduler_started event: "timebase" must be "monotonic" or "realtime" (got {text})',
        )
    return str(timebase)
