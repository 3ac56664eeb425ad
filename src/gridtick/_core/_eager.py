"""Eager start: run a task's coroutine up to its first suspension inside the dispatch pass.

A no-op or purely computational coroutine then finishes without a Task, a
``call_soon`` or an extra event-loop iteration, which is most of what
``create_task`` costs per tick. A coroutine that does suspend continues in an
ordinary Task from where it stopped.

Each coroutine task keeps a *driver*: a generator-based coroutine that calls
the task function and ``yield from``s its coroutine, then yields ``RUN_DONE``
and waits for the next run. One ``send`` on the driver is one run up to its
end or its first suspension. A coroutine that returns inside a ``yield from``
hands its result back in C, with no ``StopIteration`` raised and caught per
run: that halves the cost of the step (measured on the reference VM: 650 ns
against 1 075 ns for ``coro.send`` and a caught ``StopIteration``, both under
the stand-in). A run that raises ends its driver; the next run makes a new one.

A dispatch pass runs under a stand-in registered as the loop's current task
(``asyncio.tasks._enter_task``, the hook custom task classes use), named after
the task whose run is in progress, so ``asyncio.current_task()``,
``asyncio.timeout()`` and ``TaskGroup`` work in the synchronous part of a run.
When a run suspends, its stand-in is bound to the real Task that finishes the
run and forwards ``cancel``/``uncancel``/``cancelling`` to it; the pass goes on
under a new one. So the stand-in is entered once per pass, not once per run
(that saves about 300 ns per run on the reference VM).

The scheduler's submit takes the step itself: ``context.run(drive, arg)``,
``drive`` being the driver's ``send``, bound once per driver (binding it per
run costs a third of the step). A no-op run then costs about 330 ns on the
reference VM, against 1 660 ns for ``Task(..., eager_start=True)`` on 3.12.
This module holds the pieces around the step.
"""

from __future__ import annotations

import asyncio
import collections.abc
import contextvars
import types
from asyncio.tasks import _enter_task, _leave_task
from collections.abc import Callable, Coroutine, Generator
from typing import Any

__all__ = [
    "RUN_DONE",
    "CurrentTaskStandIn",
    "continue_in_task",
    "enter_task",
    "leave_task",
    "new_driver",
    "one_run",
]

_Coro = Coroutine[Any, Any, Any]


class CurrentTaskStandIn:
    """The current task during a dispatch pass, for the synchronous part of each run.

    Before each run the dispatcher sets ``name`` to the task's and clears
    ``cancel_requested``. When a run suspends, its stand-in is bound to the Task
    that finishes the run (``task``) and forwards to it from then on.
    """

    __slots__ = ("__weakref__", "cancel_msg", "cancel_requested", "name", "task")

    def __init__(self, name: str = "") -> None:
        self.name = name
        self.task: asyncio.Task[Any] | None = None
        self.cancel_requested = False
        self.cancel_msg: Any = None

    def cancel(self, msg: Any = None) -> bool:
        if self.task is not None:
            return self.task.cancel(msg)
        self.cancel_requested, self.cancel_msg = True, msg
        return True

    def cancelling(self) -> int:
        if self.task is not None:
            return self.task.cancelling()
        return int(self.cancel_requested)

    def uncancel(self) -> int:
        if self.task is not None:
            return self.task.uncancel()
        self.cancel_requested = False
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


class _RunDone:
    __slots__ = ()

    def __repr__(self) -> str:
        return "RUN_DONE"


RUN_DONE: Any = _RunDone()
"""What a driver yields when a run has finished (never a value asyncio yields)."""

Driver = Generator[Any, Any, Any]


@types.coroutine
def _drive(fn: Callable[..., Any], takes_cycle: bool) -> Driver:
    arg = yield None  # primed by new_driver
    while True:
        # `yield from` a coroutine: its return comes back in C, no StopIteration.
        if takes_cycle:
            yield from fn(arg)
        else:
            yield from fn()
        arg = yield RUN_DONE


def new_driver(fn: Callable[..., Any], takes_cycle: bool) -> Driver:
    """A driver of ``fn``: each ``send(cycle or None)`` is one run, ``RUN_DONE`` at its end."""
    driver = _drive(fn, takes_cycle)
    driver.send(None)
    return driver


@types.coroutine
def one_run(coro: _Coro) -> Driver:
    """A driver of one coroutine (a plain function returned it): ``send(None)`` runs it."""
    yield from coro
    yield RUN_DONE


_NOTHING: Any = object()


class _RestOfRun:
    """The rest of a run that suspended in its eager step: the coroutine of its Task.

    Its first ``send`` hands the Task what the eager step yielded. An exception
    thrown in goes into the run where it stopped, even before that first send:
    a cancel asked for in the synchronous part of the run reaches the body at
    its first ``await``, as in a Task. The driver is closed when the run is over.
    Registered as a ``Coroutine`` (it is only ever driven by its Task).
    """

    __slots__ = ("_driver", "_pending")

    def __init__(self, driver: Driver, yielded: Any) -> None:
        self._driver, self._pending = driver, yielded

    def _step(self, yielded: Any) -> Any:
        if yielded is RUN_DONE:
            self._driver.close()
            raise StopIteration
        return yielded

    def send(self, value: Any) -> Any:
        pending = self._pending
        if pending is not _NOTHING:
            self._pending = _NOTHING
            return pending
        return self._step(self._driver.send(value))

    def throw(self, *exc: Any) -> Any:
        self._pending = _NOTHING
        return self._step(self._driver.throw(*exc))

    def close(self) -> None:
        self._driver.close()


collections.abc.Coroutine.register(_RestOfRun)


enter_task: Callable[[asyncio.AbstractEventLoop, Any], None] = _enter_task
"""Make the stand-in the loop's current task (raises if another task is current)."""
leave_task: Callable[[asyncio.AbstractEventLoop, Any], None] = _leave_task


def continue_in_task(
    loop: asyncio.AbstractEventLoop,
    driver: Driver,
    yielded: Any,
    context: contextvars.Context,
    stand_in: CurrentTaskStandIn,
) -> asyncio.Task[Any]:
    """The rest of a run that suspended in its eager step, as a Task.

    The Task owns ``driver`` from now on and closes it when the run is over;
    ``stand_in`` forwards to the Task and must not be reused.
    """
    coro: Any = _RestOfRun(driver, yielded)
    task = loop.create_task(coro, name=stand_in.name, context=context)
    stand_in.task = task
    if stand_in.cancel_requested:
        task.cancel(stand_in.cancel_msg)
    return task
