"""The task set: registration, validation and changes, from any thread.

Every call here checks its arguments in the caller's thread, under one lock,
so a mistake raises where it was made and changes nothing (same tasks, same
base period, the timer untouched). What passes is recorded in the registry
(names, kinds, the base period of the set) at once, and applied to the
running dispatcher on its loop by ``_live.LiveSet``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextvars
from collections.abc import Callable
from typing import Any, TypeVar

from ._dispatch import Group, use_body
from ._exceptions import ConfigurationError, SchedulerStateError, SignatureError
from ._live import Future, LiveSet, in_loop_thread
from ._modes import SchedulerState
from ._replica.placement import check_one_task
from ._task import Body, Task, inspect_callable, resolve_fault_options, resolve_period
from ._trigger import Trigger

__all__ = ["TaskSet", "in_loop_thread"]

F = TypeVar("F", bound=Callable[..., Any])


def _apply_fault_options(task: Task, options: tuple[str, Body | None, int, int, bool]) -> None:
    task.fault_policy, task.fault_handler, task.max_faults, task.budget_ns, cancel = options
    task.cancel_overrun = cancel
    task.telemetry.overrun_ns = task.budget_ns or task.period_ns


class TaskSet(LiveSet):
    """Registration of cyclic and event tasks, and its changes, with every check first."""

    _min_base_ns: int
    _registered: int  # registrations so far (the order of tasks before start)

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
        placement: str = "each",
    ) -> Callable[..., Any]:
        """Register ``fn`` to run every period on the grid; returns ``fn``.

        ``period``/``offset`` are seconds (int, float), ``timedelta`` or text
        with a unit (``"20ms"``, ``"250us"``, exact);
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

        Replicas (``Scheduler(replicas=...)``): ``placement="each"`` (default) runs
        the task on every replica; ``placement="one"`` runs each of its slots on one
        replica of the set only (see ``gridtick.replicas``); its runs carry
        ``Cycle.fence``.

        On a running scheduler the task starts at the first slot of its lattice
        strictly after now (the scheduler's epoch is kept), and runs in a copy of
        the caller's context. From another thread it joins at the loop's next
        iteration.
        """
        p, o = resolve_period(period, period_ns, offset, offset_ns)
        faults = resolve_fault_options(on_fault, max_faults, budget, budget_ns, on_overrun)
        one = check_one_task(placement, self._replica, p)
        with self._lock:
            running = self._check_open()
            is_coro, takes_cycle, task_name, group_obj = self._check_task(
                fn, name, group, "cyclic"
            )
            self._check_base([p, o] if o else [p], "period_ns" if period is None else "period")
            task = Task(fn, task_name, is_coro, takes_cycle, p, o, group_obj)
            _apply_fault_options(task, faults)
            self._register(task, "cyclic", running)
            self._register_lattice(p, o)
            if one:
                assert self._replica is not None
                self._replica.add(task)
        if running:
            self._on_loop(self._join_live, task)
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
        period: without a ``budget`` it never overruns). On a running
        scheduler it is watched from the loop's next iteration on.
        """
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
        with self._lock:
            running = self._check_open()
            is_coro, takes_cycle, task_name, group_obj = self._check_task(fn, name, group, "event")
            task = Task(fn, task_name, is_coro, takes_cycle, 0, 0, group_obj)
            _apply_fault_options(task, faults)
            if isinstance(trigger, Trigger):
                task.triggers.append(trigger)
                trigger._attach(self, task)
            else:
                task.fd = fd
            self._register(task, "event", running)
        if running:
            self._on_loop(self._join_live, task)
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
        task.disabled = task.pending_skips > 0 or task.parked  # the next run reports them
        use_body(task, task.body)
        self._events.defer("info", "fault_cleared", {"task": task.name})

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
        other, _ = self._kind_of.get(id(fn), (None, 0))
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

    def _register(self, task: Task, kind: str, running: bool) -> None:
        # Only reached after every check passed: registration is all or nothing.
        self._by_name[task.name] = task
        known, count = self._kind_of.get(id(task.fn), (kind, 0))
        self._kind_of[id(task.fn)] = (known, count + 1)
        if running:
            task.context = contextvars.copy_context()  # the caller's, as run()'s at start
        else:
            self._groups.setdefault(task.group.name, task.group)
            if task.period_ns:  # in registration order until the grid is built at start
                task.grid_index = self._registered
                task.group.cyclic[task.grid_index] = task
        self._registered += 1

    def _unregister(self, task: Task) -> None:
        del self._by_name[task.name]
        kind, count = self._kind_of[id(task.fn)]
        if count > 1:
            self._kind_of[id(task.fn)] = (kind, count - 1)
        else:
            del self._kind_of[id(task.fn)]
        if task.period_ns:
            self._unregister_lattice(*task.want)

    def _check_open(self) -> bool:
        """Whether the scheduler runs (changes go to the loop); raises if it is over."""
        state = self._state
        if state is SchedulerState.RUNNING:
            return True
        if state is SchedulerState.CREATED:
            return False
        raise SchedulerStateError(
            "tasks can only be changed while the scheduler is created or running "
            f"(state is {state.value})"
        )

    def _check_base(self, values: list[int], argument: str) -> None:
        base = self._gcd.gcd_with(*values)
        if base < self._min_base_ns:
            got = f"period_ns={values[0]}" + (f", offset_ns={values[1]}" if values[1:] else "")
            raise ConfigurationError(
                f"`{argument}` would make the base period (the gcd of every period and "
                f"non-zero offset) {base} ns, below `min_base_period` {self._min_base_ns} ns "
                f"(got {got})"
            )
        lead = self._lead
        if lead is not None and not lead.auto and base <= lead.fixed_ns:
            got = f"period_ns={values[0]}" + (f", offset_ns={values[1]}" if values[1:] else "")
            raise ConfigurationError(
                f"`lead` {lead.fixed_ns} ns must be shorter than the base period, which "
                f"`{argument}` would make {base} ns (got {got})"
            )

    def _lookup(self, name: object) -> Task:
        task = self._by_name.get(name) if isinstance(name, str) else None
        if task is None:
            raise ConfigurationError(f"`name` must be a registered task (got {name!r})")
        return task

    def _new_future(self) -> Future:
        """An asyncio future on the loop we are in; a concurrent one in any other thread."""
        loop = self._loop
        if loop is None:
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                return concurrent.futures.Future()
        elif not in_loop_thread(loop):
            return concurrent.futures.Future()
        future: asyncio.Future[Any] = loop.create_future()
        return future

    # -- changes

    def remove(self, name: str, *, cancel: bool = False) -> Future:
        """Take the task out; returns a future of its final ``TaskStats``.

        From the moment this returns the task is never submitted again. A run
        in flight finishes (with ``cancel=True`` it is cancelled, which is not
        counted as a fault); the future resolves once it is accounted. The name
        is free at once: a task added under it is a new task, with fresh
        statistics. In the loop's thread (or in any running loop before the
        scheduler runs) the future is an ``asyncio.Future``; from any other
        thread a ``concurrent.futures.Future``.
        """
        with self._lock:
            running = self._check_open()
            task = self._lookup(name)
            self._unregister(task)
            task.removed = task.held = task.disabled = True
        future = self._new_future()
        if not running:
            self._drop_unstarted(task)
            future.set_result(self._task_stats(task))
        elif not self._on_loop(self._leave_live, task, bool(cancel), [future]):
            future.set_result(self._task_stats(task))  # the loop is gone: the account is final
        return future

    def pause(self, name: str) -> None:
        """Stop submitting the task; its missed slots count as ``paused_slots``.

        A no-op for a paused task. Applied at the loop's next iteration when
        called from another thread.
        """
        with self._lock:
            running = self._check_open()
            task = self._lookup(name)
            if not running:
                task.paused = task.held = task.disabled = True  # paused from the start
                return
        self._on_loop(self._pause_live, task)

    def resume(self, name: str) -> None:
        """Submit the task again from its next slot after now (phase kept, never a burst).

        A no-op for a task that is not paused.
        """
        with self._lock:
            running = self._check_open()
            task = self._lookup(name)
            if not running:
                if task.paused:
                    task.paused = task.held = False
                    task.disabled = task.fault_state == "disabled" or task.parked
                return
        self._on_loop(self._resume_live, task)

    def reschedule(
        self,
        name: str,
        *,
        period: object = None,
        period_ns: int | None = None,
        offset: object = None,
        offset_ns: int | None = None,
    ) -> None:
        """Move a cyclic task to a new lattice on the same epoch, after its current slot.

        The task runs from the first slot of its new lattice strictly after now
        (after its run in flight, if one is). An omitted period keeps the
        current one; an omitted offset keeps the current one if it fits the
        new period. A paused task stays paused. Telemetry starts a new segment:
        lateness, jitter and drift of the old lattice are not mixed into the
        new one; the counts go on. The lattice the task already has (the same
        period and offset, or those of a change still on its way to the loop)
        is no change: no new segment, no ``task_rescheduled`` event.
        """
        with self._lock:
            running = self._check_open()
            task = self._lookup(name)
            if not task.period_ns:
                raise ConfigurationError(
                    f"`name` must be a cyclic task to reschedule ({name!r} is an event task)"
                )
            old_period, old_offset = task.want
            if period is None and period_ns is None:
                period_ns = old_period
            if offset is None and offset_ns is None:
                offset_ns = old_offset
                if old_offset and (period_ns or 0) and old_offset >= (period_ns or 0):
                    raise ConfigurationError(
                        f"`offset` must be given: the current offset {old_offset} ns does "
                        f"not fit the new period (got period_ns={period_ns})"
                    )
            p, o = resolve_period(period, period_ns, offset, offset_ns)
            if (p, o) == (old_period, old_offset):
                return  # the lattice it has (or is about to get): nothing to re-time
            if task.replica is not None:  # a "one" task's lease must outlive its new slot
                check_one_task("one", self._replica, p)
            self._unregister_lattice(old_period, old_offset)
            try:
                self._check_base([p, o] if o else [p], "period_ns" if period is None else "period")
            except ConfigurationError:
                self._register_lattice(old_period, old_offset)
                raise
            self._register_lattice(p, o)
            task.want = (p, o)
            if not running:
                task.period_ns, task.offset_ns = p, o
                task.telemetry.period_ns = p
                task.telemetry.overrun_ns = task.budget_ns or p
                return
        self._on_loop(self._retime_live, task, p, o)

    def _register_lattice(self, period: int, offset: int) -> None:
        self._gcd.add(period)
        if offset:
            self._gcd.add(offset)

    def _unregister_lattice(self, period: int, offset: int) -> None:
        self._gcd.remove(period)
        if offset:
            self._gcd.remove(offset)

    def _drop_unstarted(self, task: Task) -> None:
        """A task removed before the scheduler ran: out of its group and its triggers."""
        task.group.cyclic.pop(task.grid_index, None)
        for trigger in task.triggers:
            trigger._detach(self, task)
