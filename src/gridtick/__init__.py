"""gridtick: cyclic tasks on an absolute CLOCK_MONOTONIC grid, with honest telemetry."""

from __future__ import annotations

from ._exceptions import (
    ConfigurationError,
    GridtickError,
    SchedulerStateError,
    SignatureError,
    TimerError,
)
from ._grid import Due, GridTimer, base_period_ns

__version__ = "0.1.0"

__all__ = [
    "ConfigurationError",
    "Due",
    "GridTimer",
    "GridtickError",
    "SchedulerStateError",
    "SignatureError",
    "TimerError",
    "base_period_ns",
]
