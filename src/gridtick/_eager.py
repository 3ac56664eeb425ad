"""Eager start: run a task's coroutine up to its first suspension inside the dispatch pass.

A no-op or purely computational coroutine then finishes without a Task, a
``call_soon`` or an extra event-loop iteration, which is most of what
``create_task`` costs per tick. A coroutine that does suspend continues in an
ordinary Task from where it stopped.

The first step is taken by hand under a stand-in registered as the loop's
current task (``asyncio.tasks._enter_task``, the hook custom task classes
use), so ``asyncio.current_task()``, ``asyncio.timeout()`` and ``TaskGroup``
work in the synchronous prefix; once the coroutine suspends, the stand-in
forwards ``cancel``/``uncancel``/``cancelling`` to the real Task. This is what
``Task(..., eager_start=True)`` does on 3.12+, on every supported version and
at about two thirds of its cost (measured: 1.4 µs against 1.9 µs per no-op
coroutine on the reference VM).

The scheduler's submit takes the first step itself (``enter_task``,
``context.run(coro.send, None)``, ``leave_task``: a few lines on its hot path);
this module holds the pieces around it.
"""

from __future__ import annotations

import asyncio
import contextvars
from asyncio.tasks import _enter_task, _leave_task
from collections.abc import Callable, Coroutine, Generator
from typing import Any

__all__ = ["StandIn", "continue_in_task", "enter_task", "leave_task"]

_Coro = Coroutine[Any, Any, Any]


class StandIn:
    """The current task during the synchronous prefix of an eager start."""

    __slots__ = ("_cancel_msg", "_cancel_requested", "name", "task")

    def __init__(self, name: str) -> None:
        self.name = name
        self.task: asyncio.Task[Any] | None = None
        self._cancel_requested = False
        self._cancel_msg: Any = None

    def cancel(self, msg: Any = None) -> bool:
        if self.task is not None:
            return self.task.cancel(msg)
        self._cancel_requested, self._cancel_msg = True, msg
        return True

    def cancelling(self) -> int:
        if self.task is not None:
            return self.task.cancelling()
        return int(self._cancel_requested)

    def uncancel(self) -> int:
        if self.task is not None:
            return self.task.uncancel()
        self._cancel_requested = False
        return 0

    def done(self) -> bool:
        return False if self.task is None else self.task.done()

    def cancelled(self) -> bool:
        return False if self.task is None else self.task.cancelled()

    def get_name(self) -> str:
        return self.name

    def __getattr__(self, attr: str) -> Any:
        task = object.__getattribute__(self, "task")
        if task is None:
            raise AttributeError(attr)
        return getattr(task, attr)

    def __repr__(self) -> str:
        return f"<gridtick eager run {self.name!r}>"


def _resume(coro: _Coro, yielded: Any) -> Generator[Any, Any, Any]:
    # ``yield from`` over a coroutine whose first step was already taken.
    while True:
        try:
            value = yield yielded
        except GeneratorExit:
            coro.close()
            raise
        except BaseException as exc:  # CancelledError and anything else thrown in
            try:
                yielded = coro.throw(exc)
            except StopIteration as stop:
                return stop.value
        else:
            try:
                yielded = coro.send(value)
            except StopIteration as stop:
                return stop.value


class _Suspended:
    __slots__ = ("coro", "yielded")

    def __init__(self, coro: _Coro, yielded: Any) -> None:
        self.coro, self.yielded = coro, yielded

    def __await__(self) -> Generator[Any, Any, Any]:
        return _resume(self.coro, self.yielded)


async def _continue(coro: _Coro, yielded: Any) -> Any:
    return await _Suspended(coro, yielded)


enter_task: Callable[[asyncio.AbstractEventLoop, Any], None] = _enter_task
"""Make the stand-in the loop's current task (raises if another task is current)."""
leave_task: Callable[[asyncio.AbstractEventLoop, Any], None] = _leave_task


def continue_in_task(
    loop: asyncio.AbstractEventLoop,
    coro: _Coro,
    yielded: Any,
    context: contextvars.Context,
    stand_in: StandIn,
) -> asyncio.Task[Any]:
    """The rest of a coroutine that suspended in its eager first step, as a Task.

    ``stand_in`` forwards to the Task from now on and must not be reused.
    """
    task = loop.create_task(_continue(coro, yielded), name=stand_in.name, context=context)
    stand_in.task = task
    if stand_in._cancel_requested:
        task.cancel(stand_in._cancel_msg)
    return task
