"""The registry: every task by name, the kinds of their functions, the groups and the
base period of the set, with every check of a registration or a change first.

The scheduler's calls (``add_cyclic``, ``remove``, ``reschedule``, ...) check their
arguments here, in the caller's thread, under the registry's one lock, so a mistake
raises where it was made and changes nothing (same tasks, same base period, the timer
untouched). What passes is recorded at once; the running dispatcher applies it on its
loop (``_live.LiveSet``).
"""

from __future__ import annotations

import contextvars
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .._due._gcdset import GcdSet
from .._exceptions import ConfigurationError, SignatureError
from .._wake._trigger import Trigger
from ._dispatch import Group
from ._task import Body, Task, inspect_callable, resolve_period

if TYPE_CHECKING:
    from .._wake._lead import LeadState

__all__ = ["FaultOptions", "Registry", "resolve_trigger"]

FaultOptions = tuple[str, Body | None, int, int, bool]
"""``resolve_fault_options``'s result: policy, handler, max faults, budget, cancel."""


def resolve_trigger(trigger: object) -> int | None:
    """An event task's trigger: ``None`` for a ``gridtick.Trigger``, else the fd to watch."""
    fd: int | None = None
    if isinstance(trigger, Trigger):
        return None
    if isinstance(trigger, int) and not isinstance(trigger, bool):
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
    if not 0 <= fd < 2**31:
        raise ConfigurationError(f"`trigger` file descriptor must be in [0, 2**31) (got {fd})")
    return fd


class Registry:
    """The registered tasks and the base period of the set (see the module docstring).

    Every method but ``tasks`` expects the caller to hold ``lock``.
    """

    def __init__(self, min_base_ns: int, lead: LeadState | None) -> None:
        self.lock = threading.Lock()  # names, kinds, the base period; the start, the close
        self.by_name: dict[str, Task] = {}  # in registration order
        self.kind_of: dict[int, tuple[str, int]] = {}  # id(fn) -> (kind, tasks with that fn)
        self.groups: dict[str, Group] = {}  # the barrier groups, by name
        self.gcd = GcdSet()  # periods and non-zero offsets of every registered cyclic task
        self.min_base_ns = min_base_ns
        self._lead = lead  # a fixed lead must stay below the base period
        self._registered = 0  # registrations so far (the order of tasks before start)

    def tasks(self) -> list[Task]:
        """Every registered task, in registration order (a copy: another thread may change
        the set)."""
        return list(self.by_name.values())

    def new_task(
        self,
        fn: Callable[..., Any],
        name: str | None,
        group: str | None,
        kind: str,
        lattice: tuple[int, int],
        faults: FaultOptions,
        argument: str,
    ) -> Task:
        """A task that passed every check (``argument``: the period's, for the base check)."""
        is_coro, takes_cycle, default_name = inspect_callable(fn)
        task_name = default_name if name is None else name
        if not isinstance(task_name, str) or not task_name:
            raise ConfigurationError(f"`name` must be a non-empty str (got {name!r})")
        if task_name in self.by_name:
            raise ConfigurationError(
                f"`name` must be unique in the scheduler ({task_name!r} is already registered)"
            )
        other, _ = self.kind_of.get(id(fn), (None, 0))
        if other is not None and other != kind:
            raise ConfigurationError(
                f"`fn` {default_name} is already registered as a {other} task; a task is "
                "either cyclic or event-triggered, not both"
            )
        group_name = "default" if group is None else group
        if not isinstance(group_name, str) or not group_name:
            raise ConfigurationError(f"`group` must be a non-empty str or None (got {group!r})")
        period, offset = lattice
        if period:
            self.check_base([period, offset] if offset else [period], argument)
        group_obj = self.groups.get(group_name) or Group(group_name)
        task = Task(fn, task_name, is_coro, takes_cycle, period, offset, group_obj)
        task.fault_policy, task.fault_handler, task.max_faults, task.budget_ns, cancel = faults
        task.cancel_overrun = cancel
        task.telemetry.overrun_ns = task.budget_ns or task.period_ns
        return task

    def register(self, task: Task, kind: str, running: bool) -> None:
        """Record a task made by ``new_task``: registration is all or nothing."""
        self.by_name[task.name] = task
        known, count = self.kind_of.get(id(task.fn), (kind, 0))
        self.kind_of[id(task.fn)] = (known, count + 1)
        if task.period_ns:
            self.add_lattice(task.period_ns, task.offset_ns)
        if running:
            task.context = contextvars.copy_context()  # the caller's, as run()'s at start
        else:
            self.groups.setdefault(task.group.name, task.group)
            if task.period_ns:  # in registration order until the grid is built at start
                task.grid_index = self._registered
                task.group.cyclic[task.grid_index] = task
        self._registered += 1

    def unregister(self, task: Task) -> None:
        """Take a task out of the registry (its name is free at once)."""
        del self.by_name[task.name]
        kind, count = self.kind_of[id(task.fn)]
        if count > 1:
            self.kind_of[id(task.fn)] = (kind, count - 1)
        else:
            del self.kind_of[id(task.fn)]
        if task.period_ns:
            self.remove_lattice(*task.want)

    def lookup(self, name: object) -> Task:
        task = self.by_name.get(name) if isinstance(name, str) else None
        if task is None:
            raise ConfigurationError(f"`name` must be a registered task (got {name!r})")
        return task

    def check_base(self, values: list[int], argument: str) -> None:
        """Refuse a lattice that would make the base period finer than allowed."""
        base = self.gcd.gcd_with(*values)
        if base < self.min_base_ns:
            got = f"period_ns={values[0]}" + (f", offset_ns={values[1]}" if values[1:] else "")
            raise ConfigurationError(
                f"`{argument}` would make the base period (the gcd of every period and "
                f"non-zero offset) {base} ns, below `min_base_period` {self.min_base_ns} ns "
                f"(got {got})"
            )
        lead = self._lead
        if lead is not None and not lead.auto and base <= lead.fixed_ns:
            got = f"period_ns={values[0]}" + (f", offset_ns={values[1]}" if values[1:] else "")
            raise ConfigurationError(
                f"`lead` {lead.fixed_ns} ns must be shorter than the base period, which "
                f"`{argument}` would make {base} ns (got {got})"
            )

    def retime(
        self,
        task: Task,
        period: object,
        period_ns: int | None,
        offset: object,
        offset_ns: int | None,
    ) -> tuple[int, int] | None:
        """Check and record a cyclic task's new lattice; ``(period, offset)`` in ns, or
        ``None`` for the lattice it has (or is about to get): nothing to re-time."""
        if not task.period_ns:
            raise ConfigurationError(
                f"`name` must be a cyclic task to reschedule ({task.name!r} is an event task)"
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
            return None
        self.remove_lattice(old_period, old_offset)
        try:
            self.check_base([p, o] if o else [p], "period_ns" if period is None else "period")
        except ConfigurationError:
            self.add_lattice(old_period, old_offset)
            raise
        self.add_lattice(p, o)
        task.want = (p, o)
        return p, o

    def add_lattice(self, period: int, offset: int) -> None:
        self.gcd.add(period)
        if offset:
            self.gcd.add(offset)

    def remove_lattice(self, period: int, offset: int) -> None:
        self.gcd.remove(period)
        if offset:
            self.gcd.remove(offset)

    def shrink(self) -> None:
        """After many removals: copy the tables, so memory returns to what the set needs."""
        with self.lock:
            self.by_name = dict(self.by_name)
            self.kind_of = dict(self.kind_of)
            self.gcd.shrink()
