"""Live task changes in a ``gridtick.Worker``'s child: the child's end of a call.

A call (``("call", call_id, op, args)`` on the control pipe, sent by the
parent's ``_worker._calls.LiveCalls``) is applied by the child's scheduler in
its loop thread, and answered on the status pipe with
``("reply", call_id, True, value)``, or ``("reply", call_id, False,
(error_class_name, message))`` when the scheduler refused it. A new task
arrives as an import path, resolved here (``_resolve``): a closure cannot cross
the process boundary.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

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
from ..._wake._realtime import RealtimeError

__all__ = ["CALL_ERRORS", "answer_call"]

CALL_ERRORS: dict[str, type[GridtickError]] = {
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
"""The refusals a reply names by class, raised again as that class in the parent."""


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
        kind = type(exc).__name__ if type(exc).__name__ in CALL_ERRORS else "GridtickError"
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
