"""Live task changes sent to a ``gridtick.Worker``'s child: the parent's end of a call.

The child's scheduler was built there from an import path, and its task
bodies live there: a closure cannot cross the process boundary. So a change
travels as a *call* by name (``pause``, ``resume``, ``reschedule``,
``remove``), and a new task as an import path that the child resolves
(``add_cyclic("package.module:body")``, or a factory
``make(image, **kwargs)`` that returns the body, with ``factory=True``).

Wire (pickled tuples, on the pipes of ``_worker._child``):

* control, parent -> child: ``("call", call_id, op, args)``;
* status, child -> parent: ``("reply", call_id, True, value)`` once the change
  is applied in the child's loop (``remove``: once its run in flight is done,
  ``value`` its final statistics in the wire form), or
  ``("reply", call_id, False, (error_class_name, message))`` when the child's
  scheduler refused it (nothing changed there). The child's end is
  ``_worker._answer``.

``LiveCalls`` owns the calls in flight: their ids, the futures their callers
wait on, and how many the child owes. It sends through the supervisor's
``sending`` (the control pipe of the running child, under the supervisor's
lock, or a refusal naming the worker's state), and the supervisor thread hands
it the replies (``answer``) and the end of each child (``fail_all``).

The parent raises a refusal as the same gridtick exception class with the
child's message. A call waits for its reply at most ``timeout`` seconds
(default: the worker's ``control_timeout``); a call still unanswered when the
child ends fails with ``SchedulerStateError``. Changes apply to the running
child only: a child started again by ``restart="on-failure"`` runs its build as
it is, without the changes made to the one before.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import itertools
import pickle
import re
import threading
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from multiprocessing.connection import Connection
from typing import Any, TypeVar

from ..._exceptions import ConfigurationError, GridtickError, SchedulerStateError
from ..._units import to_ns
from ._answer import CALL_ERRORS
from ._stream import StreamMirror

__all__ = ["TARGET", "LiveCalls", "add_args", "check_name", "lattice_args"]

TARGET = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
"""An import path ``package.module:attribute``: a worker's target, or a task's."""

_V = TypeVar("_V")
MAX_UNANSWERED = 64
"""Calls a child may owe at once: their messages (a few hundred bytes each) then fit in
the control pipe's buffer, so sending never blocks on a child whose loop is held."""
_ADD_OPTIONS = frozenset(
    {"period", "period_ns", "offset", "offset_ns", "name", "group", "on_fault", "max_faults"}
    | {"budget", "budget_ns", "on_overrun"}
)


class LiveCalls:
    """The calls in flight to one worker's child: send, wait, answer, fail."""

    def __init__(
        self,
        name: str,
        control_timeout: float,
        stream: StreamMirror,
        sending: Callable[[str], AbstractContextManager[Connection]],
    ) -> None:
        self._name = name
        self._timeout = control_timeout
        self._stream = stream  # a removed task leaves it at once
        self._sending = sending
        self._lock = threading.Lock()
        self._calls: dict[int, tuple[str, concurrent.futures.Future[Any]]] = {}
        self._ids = itertools.count(1)
        self.unanswered = 0
        """Calls sent to this child and not answered (timed out ones too)."""

    async def ask(self, op: str, args: tuple[Any, ...], timeout: object) -> Any:
        """Send a call and await its reply (``timeout``: seconds, ``None``: the default)."""
        call, future, wait = self._send(op, args, timeout)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), wait)
        except TimeoutError:
            raise self._timed_out(call, op, args, wait) from None

    def ask_sync(self, op: str, args: tuple[Any, ...], timeout: object) -> Any:
        """``ask()`` for a plain thread."""
        call, future, wait = self._send(op, args, timeout)
        try:
            return future.result(wait)
        except concurrent.futures.TimeoutError:
            raise self._timed_out(call, op, args, wait) from None

    def _send(
        self, op: str, args: tuple[Any, ...], timeout: object
    ) -> tuple[int, concurrent.futures.Future[Any], float]:
        wait = self._timeout if timeout is None else to_ns(timeout, "timeout") / 1e9
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        with self._sending(op) as control:  # the supervisor's lock, then ours
            with self._lock:
                if self.unanswered >= MAX_UNANSWERED:  # a full pipe would block the sender
                    raise SchedulerStateError(
                        f"{op}() refused: worker {self._name!r} has {self.unanswered} calls "
                        "unanswered (its loop is not reading them)"
                    )
                call = next(self._ids)
                self._calls[call] = (op, future)
                self.unanswered += 1
            data = pickle.dumps(("call", call, op, args), protocol=pickle.HIGHEST_PROTOCOL)
            try:
                control.send_bytes(data)
            except OSError:
                with self._lock:
                    del self._calls[call]
                    self.unanswered = max(0, self.unanswered - 1)
                raise SchedulerStateError(
                    f"{op}() needs a running worker (worker {self._name!r} is ending)"
                ) from None
        return call, future, wait

    def _timed_out(self, call: int, op: str, args: tuple[Any, ...], wait: float) -> TimeoutError:
        with self._lock:
            self._calls.pop(call, None)
        return TimeoutError(
            f"worker {self._name!r} did not answer {op}({args[0]!r}) within {wait:g} s "
            "(`timeout`); the child may still apply it"
        )

    def answer(self, call: int, ok: bool, value: Any) -> None:
        """A reply from the child (the supervisor thread)."""
        from ._child import decode_stats

        with self._lock:
            entry = self._calls.pop(call, None)
            self.unanswered = max(0, self.unanswered - 1)
        if entry is None:  # timed out meanwhile
            return
        op, future = entry
        result: Any = value
        error: BaseException | None = None
        if not ok:
            kind, message = value
            error = CALL_ERRORS.get(kind, GridtickError)(message)
        elif op == "remove":
            (result,) = decode_stats(value).values()
            self._stream.forget(result.name)  # gone from stats() at once, not at the next row
        with contextlib.suppress(concurrent.futures.InvalidStateError):  # cancelled: nobody waits
            if error is None:
                future.set_result(result)
            else:
                future.set_exception(error)

    def fail_all(self, pid: int | None) -> None:
        """The child ended: its unanswered calls never will be."""
        with self._lock:
            calls, self._calls = self._calls, {}
            self.unanswered = 0
        for op, future in calls.values():
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                future.set_exception(
                    SchedulerStateError(
                        f"worker {self._name!r} (pid {pid}) ended before it answered {op}()"
                    )
                )


def check_name(name: object) -> str:
    if not isinstance(name, str) or not name:
        raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
    return name


def lattice_args(
    period: object, period_ns: int | None, offset: object, offset_ns: int | None
) -> dict[str, Any]:
    given = {"period": period, "period_ns": period_ns, "offset": offset, "offset_ns": offset_ns}
    lattice: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    return _picklable(lattice, "period or offset")


def _picklable(value: _V, argument: str) -> _V:
    try:
        pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as exc:
        raise ConfigurationError(
            f"`{argument}` must be picklable to be sent to the worker process "
            f"({type(exc).__name__}: {exc}) (got {value!r})"
        ) from None
    return value


def add_args(
    target: object, factory: object, kwargs: object, options: dict[str, Any]
) -> tuple[Any, ...]:
    if not isinstance(target, str) or not TARGET.match(target):
        raise ConfigurationError(
            f"`target` must be an import path 'package.module:callable' (got {target!r})"
        )
    if kwargs is not None and not isinstance(kwargs, Mapping):
        raise ConfigurationError(f"`kwargs` must be a mapping or None (got {kwargs!r})")
    if kwargs and not factory:
        raise ConfigurationError(
            f"`kwargs` are for a factory: give factory=True (got kwargs={dict(kwargs)!r} "
            "with factory=False)"
        )
    if "on_fault" in options and not isinstance(options["on_fault"], str):
        raise ConfigurationError(
            "`on_fault` of a worker's task must be a policy name; a handler function cannot "
            f"be sent to the child (got {options['on_fault']!r})"
        )
    unknown = sorted(set(options) - _ADD_OPTIONS)
    if unknown:
        raise ConfigurationError(
            f"`{unknown[0]}` is not an option of add_cyclic (got {unknown[0]}="
            f"{options[unknown[0]]!r}); the options are {', '.join(sorted(_ADD_OPTIONS))}"
        )
    return (
        target,
        bool(factory),
        _picklable(dict(kwargs or {}), "kwargs"),
        _picklable(dict(options), "options"),
    )
