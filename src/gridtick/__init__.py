"""gridtick: cyclic tasks on an absolute CLOCK_MONOTONIC grid, with honest telemetry.

Tasks registered on a :class:`Scheduler` run inside the asyncio (or uvloop)
event loop, woken by one absolute timerfd at the gcd of their periods, and
every run is measured against the task's own grid on a separate clock.
"""

from __future__ import annotations

import typing as _typing
from importlib import import_module as _import_module

if _typing.TYPE_CHECKING:
    from ._clock import Clock, MonotonicClock
    from ._exceptions import (
        ConfigurationError,
        GridtickError,
        ImageError,
        ImageFieldError,
        ReplicaError,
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
    from ._records import Cycle, CycleRecord
    from ._runner import loop_factory, run
    from ._scheduler import DispatchMode, Scheduler, SchedulerState
    from ._stats import LatenessSplit, TaskStats, WakeStats, format_stats
    from ._thread import ThreadRun
    from ._timer import MasterTimer, timerfd_available
    from ._trigger import Trigger
    from ._worker import Worker

# The public names are imported on first use (PEP 562): ``gridtick audit`` and its
# worker processes only need the log readers, not the scheduler, asyncio or structlog
# (importing them all took most of a small audit's second).
_LAZY: dict[str, str] = {
    "Clock": "._clock",
    "ConfigurationError": "._exceptions",
    "Cycle": "._records",
    "CycleRecord": "._records",
    "DispatchMode": "._scheduler",
    "Due": "._grid",
    "GridTimer": "._grid",
    "GridtickError": "._exceptions",
    "ImageError": "._exceptions",
    "ImageFieldError": "._exceptions",
    "ImageSide": "._image",
    "LatenessSplit": "._stats",
    "MasterTimer": "._timer",
    "MonotonicClock": "._clock",
    "ProcessImage": "._image",
    "RealtimeError": "._realtime",
    "ReplicaError": "._exceptions",
    "Scheduler": "._scheduler",
    "SchedulerState": "._scheduler",
    "SchedulerStateError": "._exceptions",
    "SignatureError": "._exceptions",
    "Summary": "._histogram",
    "TaskFailedError": "._exceptions",
    "TaskStats": "._stats",
    "ThreadRun": "._thread",
    "TimerError": "._exceptions",
    "Trigger": "._trigger",
    "WakeStats": "._stats",
    "Worker": "._worker",
    "WorkerFailedError": "._exceptions",
    "base_period_ns": "._grid",
    "format_stats": "._stats",
    "loop_factory": "._runner",
    "run": "._runner",
    "timerfd_available": "._timer",
}


def __getattr__(name: str) -> _typing.Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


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
    "ReplicaError",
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
