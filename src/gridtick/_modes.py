"""The scheduler's two small enums: how cyclic tasks are woken, and its lifecycle."""

from __future__ import annotations

import enum

__all__ = ["DispatchMode", "SchedulerState"]


class DispatchMode(enum.Enum):
    """How cyclic tasks are woken."""

    GRID = "grid"
    """One absolute master timer at the base period; no drift (the default)."""
    LEGACY = "legacy"
    """``loop.call_at(loop.time() + period)`` re-armed after each run: drifts, for comparison."""


class SchedulerState(enum.Enum):
    """Lifecycle: created → running → stopping → closed (or failed). Closed is final."""

    CREATED = "created"
    RUNNING = "running"
    STOPPING = "stopping"
    CLOSED = "closed"
    FAILED = "failed"
