"""The records a run produces: ``Cycle`` (what a task body receives) and ``CycleRecord``."""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["Cycle", "CycleRecord"]


class Cycle(NamedTuple):
    """What a task function taking one argument receives at the start of each run.

    Instants are on the telemetry clock, in integer nanoseconds.
    """

    index: int  # type: ignore[assignment]  # the field name is fixed; shadows tuple.index
    """Run count of this task, from 0, gap-free (faulted runs included)."""
    slot: int
    """Grid slot being served, from 0 (the first run) on the task's anchored grid."""
    nominal_ns: int
    """Where the slot starts on the anchored grid."""
    start_ns: int
    """When this run started."""
    lateness_ns: int
    """``start_ns - nominal_ns``: signed, positive = late."""
    skipped: int
    """Whole slots abandoned before this run (skip-realign)."""
    period_ns: int
    """The task's declared period (0 for event tasks)."""
    fence: int | None = None
    """A ``placement="one"`` task's fencing token: strictly increasing each time its
    ownership moves between replicas (``None`` for other tasks)."""


class CycleRecord(NamedTuple):
    """One finished run of a task (SPEC §4). Integer nanoseconds, telemetry clock."""

    task: str
    """Task name."""
    index: int  # type: ignore[assignment]  # the field name is fixed; shadows tuple.index
    """Run count, from 0, gap-free (faulted runs included)."""
    slot: int
    """Grid slot served (``index`` plus every skipped slot so far)."""
    nominal_ns: int
    """Start of the slot on the anchored grid (event tasks: when the trigger fired)."""
    start_ns: int
    """When the body started."""
    end_ns: int
    """When the body finished (or failed)."""
    lateness_ns: int
    """``start_ns - nominal_ns``, signed, positive = late."""
    actual_period_ns: int | None
    """``start_ns`` minus the previous run's ``start_ns``; ``None`` on the first record."""
    jitter_ns: int | None
    """``|actual_period_ns - (1 + skipped) * period|``; ``None`` on the first record."""
    exec_ns: int
    """``end_ns - start_ns``."""
    skipped: int
    """Whole slots abandoned just before this run."""
    faulted: bool
    """The body raised (or was cancelled)."""
    overrun: bool
    """``exec_ns > period`` (cyclic tasks only)."""
