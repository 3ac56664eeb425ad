"""The task set: registration and validation, and (from 0.2) its changes while running."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, TypeVar

from ._dispatch import Dispatcher, Group, use_body
from ._exceptions import ConfigurationError, SchedulerStateError, SignatureError
from ._modes import SchedulerState
from ._task import Body, Task, inspect_callable, resolve_fault_options, resolve_period
from ._trigger import Trigger

__all__ = ["TaskSet", "in_loop_thread"]

F = TypeVar("F", bound=Callable[..., Any])


def _apply_fault_options(task: Task, options: tuple[str, Body | None, int, int, bool]) -> None:
    task.fault_policy, task.fault_handler, task.max_faults, task.budget_ns, cancel = options
    task.cancel_overrun = cancel
    task.telemetry.overrun_ns = task.budget_ns or task.period_ns


def in_loop_thread(loop: asyncio.AbstractEventLoop) -> bool:
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False


class TaskSet(Dispatcher):
    """Registration of cyclic and event tasks, with every check before any change."""

    def add_cyclic(
        self,
        fn: Callable[..., Any],
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
        name: str | None = None,
        group: str | None = None,
        on_fault: str | Callable[..., Any] = "continue",
        max_faults: int = 3,
        budget: object = None,
        budget_ns: int | None = None,
        on_overrun: str = "continue",
    ) -> Callable[..., Any]:
        """Register ``fn`` to run every period on the grid; returns ``fn``.

        ``period``/``offset`` are seconds (int, float) or ``timedelta``;
        ``period_ns``/``offset_ns`` exact ints. Exactly one period form, at most
        one offset form (default 0, ``0 <= offset < period``). ``fn`` is an
        ``async def`` or a plain function (run inline in the dispatch pass),
        taking no argument or one ``gridtick.Cycle``.

        Faults (the body raised): ``on_fault="continue"`` records and logs them
        and keeps the task on its grid; ``"disable"`` takes it out of service
        after ``max_faults`` consecutive faults (its slots count as skipped until
        ``clear_fault``); ``"stop"`` stops the scheduler, whose ``run()`` then
        raises ``TaskFailedError``; a function runs as the fault handler in the
        task's place, on its grid, from the first fault until ``clear_fault``.

        Overruns: a run longer than ``budget`` (default: the period) is counted
        and logged as an overrun. ``on_overrun="cancel"`` cancels a suspended
        run once it has outlived its budget (or, without one, its next slot);
        CPU-bound code cannot be preempted: see ``loop_stalled``.
        """
        self._check_can_register()
        p, o = resolve_period(period, period_ns, offset, offset_ns)
        faults = resolve_fault_options(on_fault, max_faults, budget, budget_ns, on_overrun)
        is_coro, takes_cycle, task_name, group_obj = self._check_task(fn, name, group, "cyclic")
        task = Task(fn, task_name, is_coro, takes_cycle, p, o, group_obj)
        _apply_fault_options(task, faults)
        self._register(task, "cyclic")
        group_obj.cyclic.append(task)
        return fn

    def cyclic(self, **options: Any) -> Callable[[F], F]:
        """Decorator form of ``add_cyclic``; takes the same keyword arguments."""

        def register(fn: F) -> F:
            self.add_cyclic(fn, **options)
            return fn

        return register

    def add_event(
        self,
        fn: Callable[..., Any],
        trigger: object,
        *,
        name: str | None = None,
        group: str | None = None,
        on_fault: str | Callable[..., Any] = "continue",
        max_faults: int = 3,
        budget: object = None,
        budget_ns: int | None = None,
        on_overrun: str = "continue",
    ) -> Callable[..., Any]:
        """Register ``fn`` to run when ``trigger`` fires; returns ``fn``.

        ``trigger`` is a ``gridtick.Trigger``, an int file descriptor or an
        object with ``fileno()`` (readable = fire; the fd is not watched again
        until the task has run, so the task should read it). The fault and
        overrun options are those of ``add_cyclic`` (an event task has no
        period: without a ``budget`` it never overruns).
        """
        self._check_can_register()
        faults = resolve_fault_options(on_fault, max_faults, budget, budget_ns, on_overrun)
        fd: int | None = None
        if isinstance(trigger, Trigger):
            pass
        elif isinstance(trigger, int) and not isinstance(trigger, bool):
            fd = trigger
        elif callable(getattr(trigger, "fileno", None)):
            try:
                fd = int(trigger.fileno())  # type: ignore[attr-defined]
            except Exception as exc:
                raise SignatureError(
                    f"`trigger` has a fileno() that failed ({exc!r}) (got {trigger!r})"
                ) from exc
        else:
            raise SignatureError(
                "`trigger` must be a gridtick.Trigger, an int file descriptor or an "
                f"object with fileno() (got {trigger!r})"
            )
        if fd is not None and not 0 <= fd < 2**31:
            raise ConfigurationError(f"`trigger` file descriptor must be in [0, 2**31) (got {fd})")
        is_coro, takes_cycle, task_name, group_obj = self._check_task(fn, name, group, "event")
        task = Task(fn, task_name, is_coro, takes_cycle, 0, 0, group_obj)
        _apply_fault_options(task, faults)
        self._register(task, "event")
        if isinstance(trigger, Trigger):
            task.triggers.append(trigger)
            trigger._attach(self, task)
        else:
            task.fd = fd
        return fn

    def event(self, trigger: object, **options: Any) -> Callable[[F], F]:
        """Decorator form of ``add_event``; takes the same keyword arguments."""

        def register(fn: F) -> F:
            self.add_event(fn, trigger, **options)
            return fn

        return register

    def clear_fault(self, name: str) -> None:
        """Return a faulted or disabled task to service (its own body, from its next slot)."""
        task = self._by_name.get(name) if isinstance(name, str) else None
        if task is None:
            raise ConfigurationError(f"`name` must be a registered task (got {name!r})")
        loop = self._loop
        if loop is not None and not in_loop_thread(loop):
            loop.call_soon_threadsafe(self.clear_fault, name)
            return
        if task.fault_state is None:
            return
        task.fault_state, task.consecutive_faults = None, 0
        task.disabled = task.pending_skips > 0  # the next run still reports them
        use_body(task, task.body)
        self._events.defer("info", "fault_cleared", {"task": task.name})

    def _check_can_register(self) -> None:
        if self._state is not SchedulerState.CREATED:
            raise SchedulerStateError(
                f"tasks can only be added before the scheduler runs (state is {self._state.value})"
            )

    def _check_task(
        self, fn: object, name: str | None, group: str | None, kind: str
    ) -> tuple[bool, bool, str, Group]:
        is_coro, takes_cycle, default_name = inspect_callable(fn)
        task_name = default_name if name is None else name
        if not isinstance(task_name, str) or not task_name:
            raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
        if task_name in self._by_name:
            raise ConfigurationError(
                f"`name` must be unique in the scheduler ({task_name!r} is already registered)"
            )
        other = self._kind_of.get(id(fn))
        if other is not None and other != kind:
            raise ConfigurationError(
                f"`fn` {default_name} is already registered as a {other} task; a task is "
                "either cyclic or event-triggered, not both"
            )
        group_name = "default" if group is None else group
        if not isinstance(group_name, str) or not group_name:
            raise ConfigurationError(f"`group` must be a non-empty str or None (got {group!r})")
        group_obj = self._groups.get(group_name) or Group(group_name)
        return is_coro, takes_cycle, task_name, group_obj

    def _register(self, task: Task, kind: str) -> None:
        # Only reached after every check passed: registration is all or nothing.
        self._groups.setdefault(task.group.name, task.group)
        self._tasks.append(task)
        self._by_name[task.name] = task
        self._kind_of[id(task.fn)] = kind
