"""Live task changes sent to a ``gridtick.Worker``'s child: both ends of the call.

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
  scheduler refused it (nothing changed there).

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
import importlib
import itertools
import pickle
import threading
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from typing import Any, TypeVar

from ..._core._task import inspect_callable
from ..._exceptions import (
    ConfigurationError,
    GridtickError,
    ImageError,
    ImageFieldError,
    SchedulerStateError,
    SignatureError,
    TimerError,
)
from ..._modes import SchedulerState
from ..._record._stats import TaskStats
from ..._units import to_ns
from ..._wake._realtime import RealtimeError
from ._stream import StreamMirror

__all__ = ["LiveControl", "answer_call"]

_ERRORS: dict[str, type[GridtickError]] = {
    cls.__name__: cls
    for cls in (
        ConfigurationError,
        SignatureError,
        ImageFieldError,
        ImageError,
        SchedulerStateError,
        TimerError,
        RealtimeError,
    )
}

_V = TypeVar("_V")
_MAX_UNANSWERED = 64
"""Calls a child may owe at once: their messages (a few hundred bytes each) then fit in
the control pipe's buffer, so sending never blocks on a child whose loop is held."""
_ADD_OPTIONS = frozenset(
    {"period", "period_ns", "offset", "offset_ns", "name", "group", "on_fault", "max_faults"}
    | {"budget", "budget_ns", "on_overrun"}
)

# ---------------------------------------------------------------------- the parent's end


class LiveControl:
    """The live-change methods of ``Worker`` (a mixin: the state is the worker's)."""

    name: str
    _lock: threading.Lock
    _state: SchedulerState
    _control: Connection | None
    _stream: StreamMirror
    _control_timeout: float

    def _init_calls(self) -> None:
        self._calls: dict[int, tuple[str, concurrent.futures.Future[Any]]] = {}
        self._call_ids = itertools.count(1)
        self._unanswered = 0  # calls sent to this child and not answered (timed out too)

    # -- the calls, async and sync

    async def pause(self, name: str, *, timeout: object = None) -> None:
        """Pause the child's task ``name`` (a no-op if paused); see ``Scheduler.pause``."""
        await self._ask("pause", (_name(name),), timeout)

    def pause_sync(self, name: str, *, timeout: object = None) -> None:
        """``pause()`` for a plain thread."""
        self._ask_sync("pause", (_name(name),), timeout)

    async def resume(self, name: str, *, timeout: object = None) -> None:
        """Resume the child's task ``name`` at its next slot; see ``Scheduler.resume``."""
        await self._ask("resume", (_name(name),), timeout)

    def resume_sync(self, name: str, *, timeout: object = None) -> None:
        """``resume()`` for a plain thread."""
        self._ask_sync("resume", (_name(name),), timeout)

    async def reschedule(
        self,
        name: str,
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
        timeout: object = None,
    ) -> None:
        """Move the child's task to a new lattice; see ``Scheduler.reschedule``."""
        args = (_name(name), _lattice(period, period_ns, offset, offset_ns))
        await self._ask("reschedule", args, timeout)

    def reschedule_sync(
        self,
        name: str,
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
        timeout: object = None,
    ) -> None:
        """``reschedule()`` for a plain thread."""
        args = (_name(name), _lattice(period, period_ns, offset, offset_ns))
        self._ask_sync("reschedule", args, timeout)

    async def remove(
        self, name: str, *, cancel: bool = False, timeout: object = None
    ) -> TaskStats:
        """Remove the child's task; return its final ``TaskStats`` (see ``Scheduler.remove``).

        Returns once its run in flight (if any) is done, or cancelled with ``cancel=True``.
        """
        stats: TaskStats = await self._ask("remove", (_name(name), bool(cancel)), timeout)
        return stats

    def remove_sync(self, name: str, *, cancel: bool = False, timeout: object = None) -> TaskStats:
        """``remove()`` for a plain thread."""
        stats: TaskStats = self._ask_sync("remove", (_name(name), bool(cancel)), timeout)
        return stats

    async def add_cyclic(
        self,
        target: str,
        *,
        factory: bool = False,
        kwargs: Mapping[str, Any] | None = None,
        timeout: object = None,
        **options: Any,
    ) -> str:
        """Add a cyclic task to the child's running scheduler; return its name.

        ``target`` is an import path ``"package.module:body"`` resolved in the
        child: the task's body itself, or with ``factory=True`` a callable
        ``make(image, **kwargs)`` that returns the body (so it can hold the
        image and its parameters). ``options`` are ``Scheduler.add_cyclic``'s
        (``period``, ``offset``, ``name``, ``group``, ``budget``, ...; an
        ``on_fault`` policy by name). The child validates them as its scheduler
        does; a refusal is raised here, and nothing was added. A module not yet
        imported in the child is imported in its loop (import it in the build
        to keep that off the grid).
        """
        name: str = await self._ask(
            "add_cyclic", _add_args(target, factory, kwargs, options), timeout
        )
        return name

    def add_cyclic_sync(
        self,
        target: str,
        *,
        factory: bool = False,
        kwargs: Mapping[str, Any] | None = None,
        timeout: object = None,
        **options: Any,
    ) -> str:
        """``add_cyclic()`` for a plain thread."""
        name: str = self._ask_sync(
            "add_cyclic", _add_args(target, factory, kwargs, options), timeout
        )
        return name

    # -- the machinery

    def _send_call(
        self, op: str, args: tuple[Any, ...], timeout: object
    ) -> tuple[int, concurrent.futures.Future[Any], float]:
        wait = self._control_timeout if timeout is None else to_ns(timeout, "timeout") / 1e9
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        with self._lock:
            control = self._control
            if self._state is not SchedulerState.RUNNING or control is None:
                state = (
                    "restarting" if self._state is SchedulerState.RUNNING else self._state.value
                )
                raise SchedulerStateError(
                    f"{op}() needs a running worker (worker {self.name!r} is {state})"
                )
            if self._unanswered >= _MAX_UNANSWERED:  # a full pipe would block the sender
                raise SchedulerStateError(
                    f"{op}() refused: worker {self.name!r} has {self._unanswered} calls "
                    "unanswered (its loop is not reading them)"
                )
            call = next(self._call_ids)
            data = pickle.dumps(("call", call, op, args), protocol=pickle.HIGHEST_PROTOCOL)
            self._calls[call] = (op, future)
            try:
                control.send_bytes(data)
            except OSError:
                del self._calls[call]
                raise SchedulerStateError(
                    f"{op}() needs a running worker (worker {self.name!r} is ending)"
                ) from None
            self._unanswered += 1
        return call, future, wait

    async def _ask(self, op: str, args: tuple[Any, ...], timeout: object) -> Any:
        call, future, wait = self._send_call(op, args, timeout)
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), wait)
        except TimeoutError:
            raise self._timed_out(call, op, args, wait) from None

    def _ask_sync(self, op: str, args: tuple[Any, ...], timeout: object) -> Any:
        call, future, wait = self._send_call(op, args, timeout)
        try:
            return future.result(wait)
        except concurrent.futures.TimeoutError:
            raise self._timed_out(call, op, args, wait) from None

    def _timed_out(self, call: int, op: str, args: tuple[Any, ...], wait: float) -> TimeoutError:
        with self._lock:
            self._calls.pop(call, None)
        return TimeoutError(
            f"worker {self.name!r} did not answer {op}({args[0]!r}) within {wait:g} s "
            "(`timeout`); the child may still apply it"
        )

    def _on_reply(self, call: int, ok: bool, value: Any) -> None:
        """A reply from the child (the supervisor thread)."""
        from ._child import decode_stats

        with self._lock:
            entry = self._calls.pop(call, None)
            self._unanswered = max(0, self._unanswered - 1)
        if entry is None:  # timed out meanwhile
            return
        op, future = entry
        result: Any = value
        error: BaseException | None = None
        if not ok:
            kind, message = value
            error = _ERRORS.get(kind, GridtickError)(message)
        elif op == "remove":
            (result,) = decode_stats(value).values()
            self._stream.forget(result.name)  # gone from stats() at once, not at the next row
        with contextlib.suppress(concurrent.futures.InvalidStateError):  # cancelled: nobody waits
            if error is None:
                future.set_result(result)
            else:
                future.set_exception(error)

    def _fail_calls(self, pid: int | None) -> None:
        """The child ended: its unanswered calls never will be."""
        with self._lock:
            calls, self._calls = self._calls, {}
            self._unanswered = 0
        for op, future in calls.values():
            with contextlib.suppress(concurrent.futures.InvalidStateError):
                future.set_exception(
                    SchedulerStateError(
                        f"worker {self.name!r} (pid {pid}) ended before it answered {op}()"
                    )
                )


def _name(name: object) -> str:
    if not isinstance(name, str) or not name:
        raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
    return name


def _lattice(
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


def _add_args(
    target: object, factory: object, kwargs: object, options: dict[str, Any]
) -> tuple[Any, ...]:
    from ._parent import _TARGET

    if not isinstance(target, str) or not _TARGET.match(target):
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


# ---------------------------------------------------------------------- the child's end


def answer_call(
    sched: Any,
    image: object,
    message: tuple[Any, ...],
    reply: Callable[[tuple[Any, ...]], None],
) -> None:
    """Apply one call in the child's loop thread, and send its reply (now, or when done)."""
    from ._child import encode_stats

    _, call, op, args = message
    value: Any = None
    try:
        if op == "pause":
            sched.pause(args[0])
        elif op == "resume":
            sched.resume(args[0])
        elif op == "reschedule":
            sched.reschedule(args[0], **args[1])
        elif op == "add_cyclic":
            target, factory, kwargs, options = args
            fn = _resolve(target, factory, kwargs, image)
            sched.add_cyclic(fn, **options)
            value = options["name"] if options.get("name") is not None else inspect_callable(fn)[2]
        elif op == "remove":
            future = sched.remove(args[0], cancel=args[1])

            def removed(done: Any) -> None:
                try:
                    stats = done.result()
                except BaseException as exc:  # the loop went away with the run in flight
                    reply(("reply", call, False, ("SchedulerStateError", repr(exc))))
                    return
                reply(("reply", call, True, encode_stats({stats.name: stats})))

            future.add_done_callback(removed)
            return
        else:
            raise SchedulerStateError(f"the worker process knows no call {op!r}")
    except Exception as exc:
        kind = type(exc).__name__ if type(exc).__name__ in _ERRORS else "GridtickError"
        text = str(exc) if kind != "GridtickError" else f"{type(exc).__name__}: {exc}"
        reply(("reply", call, False, (kind, text)))
        return
    reply(("reply", call, True, value))


def _resolve(target: str, factory: bool, kwargs: dict[str, Any], image: object) -> Any:
    """The task body an import path names (or its factory makes), in the child."""
    module_name, _, attr = target.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except Exception as exc:
        raise ConfigurationError(
            f"`target` {target!r} could not be imported in the worker process: "
            f"{type(exc).__name__}: {exc}; nothing was added"
        ) from exc
    if not factory:
        inspect_callable(obj)  # a SignatureError of its own names the rule
        return obj
    if not callable(obj):
        raise SignatureError(f"`target` {target!r} must be callable (got {type(obj).__name__})")
    try:
        return obj(image, **kwargs)
    except GridtickError:
        raise
    except Exception as exc:
        raise ConfigurationError(
            f"`target` {target!r} raised {exc!r} while making the task; nothing was added"
        ) from exc
