"""Triggers: what wakes an event task."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .._core._dispatch import Dispatcher
    from .._core._task import Task

__all__ = ["Trigger"]


class Trigger:
    """Wakes the event tasks it was registered with.

    ``fire()`` is for the event loop's own thread; ``fire_threadsafe()`` may be
    called from any thread. Fires that arrive before the task has run are
    merged: a task whose triggers fired several times in one wake phase runs
    once. Fires before the scheduler starts are kept and served at start.
    """

    __slots__ = ("_targets", "name")

    def __init__(self, name: str | None = None) -> None:
        self.name = name
        self._targets: list[tuple[Dispatcher, Task]] = []

    def _attach(self, scheduler: Dispatcher, task: Task) -> None:
        self._targets.append((scheduler, task))

    def _detach(self, scheduler: Dispatcher, task: Task) -> None:
        self._targets = [(s, t) for s, t in self._targets if s is not scheduler or t is not task]

    def fire(self) -> None:
        """Wake the attached tasks (call from the event loop's thread)."""
        for scheduler, task in self._targets:
            scheduler._fire(task)

    def fire_threadsafe(self) -> None:
        """Wake the attached tasks from any thread."""
        for scheduler, task in self._targets:
            scheduler._fire_threadsafe(task)

    def __repr__(self) -> str:
        return f"<Trigger {self.name!r} tasks={[t.name for _, t in self._targets]}>"
