"""Task registration: argument validation and the per-task runtime record."""

from __future__ import annotations

import contextvars
import functools
import inspect
import types
import weakref
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .._exceptions import ConfigurationError, SignatureError
from .._record._telemetry import TaskTelemetry
from .._units import exact_ns, to_ns

if TYPE_CHECKING:
    from .._wake._trigger import Trigger
    from ._dispatch import Group

__all__ = [
    "Body",
    "Task",
    "inspect_callable",
    "resolve_fault_options",
    "resolve_period",
]


def resolve_period(
    period: object, period_ns: object, offset: object, offset_ns: object
) -> tuple[int, int]:
    """Validate the two period forms and the two offset forms into exact ns."""
    if (period is None) == (period_ns is None):
        both = "both were given" if period is not None else "neither was given"
        raise ConfigurationError(
            f"exactly one of `period` (seconds) or `period_ns` (int ns) is required ({both})"
        )
    if period is not None:
        p = to_ns(period, "period")
    else:
        p = exact_ns(period_ns, "period_ns", allow_zero=False)
    if offset is not None and offset_ns is not None:
        raise ConfigurationError("give at most one of `offset` and `offset_ns` (both were given)")
    if offset is not None:
        name, o = "offset", to_ns(offset, "offset", allow_zero=True)
    elif offset_ns is not None:
        name, o = "offset_ns", exact_ns(offset_ns, "offset_ns", allow_zero=True)
    else:
        return p, 0
    if o >= p:
        shown = offset if offset is not None else offset_ns
        raise ConfigurationError(f"`{name}` must be in [0, period) = [0, {p} ns) (got {shown!r})")
    return p, o


FAULT_POLICIES = ("continue", "disable", "stop")
OVERRUN_POLICIES = ("continue", "cancel")


class Body:
    """A callable to run as a task's body: the task function or its fault handler."""

    __slots__ = ("fn", "is_coro", "takes_cycle")

    def __init__(self, fn: Callable[..., Any], is_coro: bool, takes_cycle: bool) -> None:
        self.fn, self.is_coro, self.takes_cycle = fn, is_coro, takes_cycle


def resolve_fault_options(
    on_fault: object, max_faults: object, budget: object, budget_ns: object, on_overrun: object
) -> tuple[str, Body | None, int, int, bool]:
    """Validate the fault and overrun options: (policy, handler, max_faults, budget_ns, cancel)."""
    handler: Body | None = None
    if isinstance(on_fault, str):
        if on_fault not in FAULT_POLICIES:
            raise ConfigurationError(
                f"`on_fault` must be one of {', '.join(map(repr, FAULT_POLICIES))} or a "
                f"fault handler function (got {on_fault!r})"
            )
        policy = on_fault
    elif callable(on_fault):
        try:
            is_coro, takes_cycle, _ = inspect_callable(on_fault)
        except SignatureError as exc:
            raise SignatureError(str(exc).replace("`fn`", "`on_fault`", 1)) from None
        policy, handler = "handler", Body(on_fault, is_coro, takes_cycle)
    else:
        raise ConfigurationError(
            f"`on_fault` must be one of {', '.join(map(repr, FAULT_POLICIES))} or a "
            f"fault handler function (got {on_fault!r})"
        )
    if type(max_faults) is not int or max_faults < 1:
        raise ConfigurationError(f"`max_faults` must be an int >= 1 (got {max_faults!r})")
    if budget is not None and budget_ns is not None:
        raise ConfigurationError("give at most one of `budget` and `budget_ns` (both were given)")
    limit = 0
    if budget is not None:
        limit = to_ns(budget, "budget")
    elif budget_ns is not None:
        limit = exact_ns(budget_ns, "budget_ns", allow_zero=False)
    if on_overrun not in OVERRUN_POLICIES:
        raise ConfigurationError(
            f"`on_overrun` must be one of {', '.join(map(repr, OVERRUN_POLICIES))} "
            f"(got {on_overrun!r})"
        )
    return policy, handler, max_faults, limit, on_overrun == "cancel"


_inspected: weakref.WeakKeyDictionary[Any, tuple[bool, bool, str]] = weakref.WeakKeyDictionary()


def inspect_callable(fn: object) -> tuple[bool, bool, str]:
    """(is_coroutine_function, takes_cycle, default_name) of a task body, or a clear error.

    Remembered per plain function (a service adding many tasks of one body pays
    for ``inspect.signature`` once).
    """
    if type(fn) is types.FunctionType:
        known = _inspected.get(fn)
        if known is None:
            known = _inspected[fn] = _inspect_callable(fn)
        return known
    return _inspect_callable(fn)


def _inspect_callable(fn: object) -> tuple[bool, bool, str]:
    if inspect.iscoroutine(fn):
        raise SignatureError(
            f"`fn` must be a function or coroutine function, not a coroutine object (got {fn!r}); "
            "pass the function itself, without calling it"
        )
    if not callable(fn):
        raise SignatureError(f"`fn` must be a function or coroutine function (got {fn!r})")
    if inspect.isasyncgenfunction(fn) or inspect.isgeneratorfunction(fn):
        raise SignatureError(
            f"`fn` must be a function or coroutine function, not a generator function (got {fn!r})"
        )
    call = getattr(fn, "__call__", None)  # noqa: B004 - instances with async __call__
    is_coro = inspect.iscoroutinefunction(fn) or (
        not inspect.isfunction(fn)
        and not isinstance(fn, functools.partial)
        and inspect.iscoroutinefunction(call)
    )
    try:
        signature = inspect.signature(fn)
    except Exception:  # some builtins have none, some objects break it: call without arguments
        return is_coro, False, _name_of(fn)
    required = [
        p
        for p in signature.parameters.values()
        if p.default is p.empty
        and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    ]
    if len(required) > 1 or any(p.kind is p.KEYWORD_ONLY for p in required):
        names = ", ".join(p.name for p in required)
        raise SignatureError(
            f"`fn` must take no argument or one gridtick.Cycle (got {_name_of(fn)}({names}), "
            f"which requires {len(required)})"
        )
    return is_coro, bool(required), _name_of(fn)


def _name_of(fn: object) -> str:
    # __name__, not __qualname__: a task defined inside main() is "tick", not
    # "main.<locals>.tick". Two same-named functions need name= (a clear error says so).
    if isinstance(fn, functools.partial):
        return _name_of(fn.func)
    try:
        name = getattr(fn, "__name__", None)
    except Exception:  # a property that raises: fall back to the type
        name = None
    if not isinstance(name, str) or not name:  # a callable instance: its class
        name = type(fn).__name__
    return name


class Task:
    """One registered task and the state of its (at most one) run in flight."""

    __slots__ = (
        "body",
        "budget_ns",
        "cancel_handle",
        "cancel_overrun",
        "cancelling",
        "consecutive_faults",
        "context",
        "disabled",
        "drive",
        "fault_handler",
        "fault_policy",
        "fault_state",
        "fd",
        "fire_ns",
        "fn",
        "grid_index",
        "group",
        "held",
        "is_coro",
        "late_by",
        "max_faults",
        "name",
        "nominal",
        "offset_ns",
        "overran",
        "parked",
        "paused",
        "pending",
        "pending_paused",
        "pending_skips",
        "period_ns",
        "removal",
        "removed",
        "replica",
        "run_end",
        "run_exc",
        "run_start",
        "run_task",
        "skipped",
        "takes_cycle",
        "telemetry",
        "triggers",
        "waiting_change",
        "want",
    )

    def __init__(
        self,
        fn: Callable[..., Any],
        name: str,
        is_coro: bool,
        takes_cycle: bool,
        period_ns: int,
        offset_ns: int,
        group: Group,
    ) -> None:
        self.fn = fn
        self.name = name
        self.is_coro = is_coro
        self.takes_cycle = takes_cycle
        self.period_ns = period_ns  # 0 = event task
        self.offset_ns = offset_ns
        self.group = group
        self.grid_index = -1
        self.telemetry = TaskTelemetry(name, period_ns)
        self.triggers: list[Trigger] = []
        # fault and overrun policy (set by the scheduler after validation)
        self.body = Body(fn, is_coro, takes_cycle)  # what runs when not faulted
        self.fault_policy = "continue"
        self.fault_handler: Body | None = None
        self.max_faults = 3
        self.consecutive_faults = 0
        self.fault_state: str | None = None  # None, "faulted" (handler runs) or "disabled"
        self.disabled = False
        self.budget_ns = 0  # 0: the overrun limit is the period
        self.cancel_overrun = False
        self.cancelling = False  # the scheduler cancelled this run for its overrun
        self.cancel_handle: Any = None  # the timer that will cancel it
        self.overran = False  # ... and it was: account it as an overrun
        self.pending_skips = 0  # slots skipped while disabled, reported with the next run
        # The live task set (see _live): the lattice the registry holds, whether the task
        # is out of service (paused or removed: never submitted), its paused slots to
        # hand to its next run, and what waits for its run in flight to finish.
        self.want = (period_ns, offset_ns)
        self.held = False
        self.paused = False
        self.removed = False
        self.pending_paused = 0
        self.removal: Any = None  # the future remove() returned, until it resolves
        self.waiting_change: tuple[int, int] | None = None  # a reschedule after the run
        self.fd: int | None = None
        # placement="one" (see _replica.placement): its replica state, and whether this
        # replica may not start it now (parked: out of service, like disabled)
        self.replica: Any = None
        self.parked = False
        # The run in flight: at most one per task (the barrier's rule), so it lives here.
        self.context = contextvars.Context()  # replaced by a copy of run()'s context at start
        # A coroutine task's driver's bound send (see _eager), made at its first run:
        # one call is one run. Bound once, as binding costs a third of the step.
        self.drive: Any = None
        self.pending = False  # event fired and not yet submitted
        self.fire_ns = 0
        self.skipped = 0
        self.late_by: int | None = None
        self.nominal = 0
        self.run_start = self.run_end = 0
        self.run_exc: BaseException | None = None
        self.run_task: Any = None

    def __repr__(self) -> str:
        kind = f"period_ns={self.period_ns}" if self.period_ns else "event"
        return f"<Task {self.name!r} {kind} group={self.group.name!r}>"
