"""gridtick: cyclic tasks on an absolute CLOCK_MONOTONIC grid, with honest telemetry.

Tasks registered on a :class:`Scheduler` run inside the asyncio (or uvloop)
event loop, woken by one absolute timerfd at the gcd of their periods, and
every run is measured against the task's own grid on a separate clock.
"""

from __future__ import annotations

from ._clock import Clock, MonotonicClock
from ._exceptions import (
    ConfigurationError,
    GridtickError,
    ImageError,
    ImageFieldError,
    SchedulerStateError,
    SignatureError,
    TaskFailedError,
    TimerError,
    WorkerFailedError,
)
from ._grid import Due, GridTimer, base_period_ns
from ._histogram import Summary
from ._image import ImageSide, ProcessImage
from ._realtime import RealtimeError
from ._runner import loop_factory, run
from ._scheduler import DispatchMode, Scheduler, SchedulerState
from ._stats import LatenessSplit, TaskStats, WakeStats, format_stats
from ._telemetry import Cycle, CycleRecord
from ._thread import ThreadRun
from ._timer import MasterTimer, timerfd_available
from ._trigger import Trigger
from ._worker import Worker

__version__ = "0.1.0"

__all__ = [
    "Clock",
    "ConfigurationError",
    "Cycle",
    "CycleRecord",
    "DispatchMode",
    "Due",
    "GridTimer",
    "GridtickError",
    "ImageError",
    "ImageFieldError",
    "ImageSide",
    "LatenessSplit",
    "MasterTimer",
    "MonotonicClock",
    "ProcessImage",
    "RealtimeError",
    "Scheduler",
    "SchedulerState",
    "SchedulerStateError",
    "SignatureError",
    "Summary",
    "TaskFailedError",
    "TaskStats",
    "ThreadRun",
    "TimerError",
    "Trigger",
    "WakeStats",
    "Worker",
    "WorkerFailedError",
    "__version__",
    "base_period_ns",
    "format_stats",
    "loop_factory",
    "run",
    "timerfd_available",
]
