"""gridtick: cyclic tasks on an absolute CLOCK_MONOTONIC grid, with honest telemetry.

Tasks registered on a :class:`Scheduler` run inside the asyncio (or uvloop)
event loop, woken by one absolute timerfd at the gcd of their periods, and
every run is measured against the task's own grid on a separate clock.
"""

from __future__ import annotations

import typing as _typing
from importlib import import_module as _import_module

if _typing.TYPE_CHECKING:
    from ._due._grid import Due, GridTimer, base_period_ns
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
    from ._isolation._image import ImageSide, ProcessImage
    from ._isolation._thread import ThreadRun
    from ._isolation._worker._parent import Worker
    from ._record._histogram import Summary
    from ._record._stats import LatenessSplit, TaskStats, WakeStats, format_stats
    from ._records import Cycle, CycleRecord
    from ._runner import loop_factory, run
    from ._scheduler import DispatchMode, Scheduler, SchedulerState
    from ._wake._clock import Clock, MonotonicClock
    from ._wake._realtime import RealtimeError
    from ._wake._timer import MasterTimer, timerfd_available
    from ._wake._trigger import Trigger

# The public names are imported on first use (PEP 562): ``gridtick audit`` and its
# worker processes only need the log readers, not the scheduler, asyncio or structlog
# (importing them all took most of a small audit's second).
_LAZY: dict[str, str] = {
    "Clock": "._wake._clock",
    "ConfigurationError": "._exceptions",
    "Cycle": "._records",
    "CycleRecord": "._records",
    "DispatchMode": "._scheduler",
    "Due": "._due._grid",
    "GridTimer": "._due._grid",
    "GridtickError": "._exceptions",
    "ImageError": "._exceptions",
    "ImageFieldError": "._exceptions",
    "ImageSide": "._isolation._image",
    "LatenessSplit": "._record._stats",
    "MasterTimer": "._wake._timer",
    "MonotonicClock": "._wake._clock",
    "ProcessImage": "._isolation._image",
    "RealtimeError": "._wake._realtime",
    "ReplicaError": "._exceptions",
    "Scheduler": "._scheduler",
    "SchedulerState": "._scheduler",
    "SchedulerStateError": "._exceptions",
    "SignatureError": "._exceptions",
    "Summary": "._record._histogram",
    "TaskFailedError": "._exceptions",
    "TaskStats": "._record._stats",
    "ThreadRun": "._isolation._thread",
    "TimerError": "._exceptions",
    "Trigger": "._wake._trigger",
    "WakeStats": "._record._stats",
    "Worker": "._isolation._worker._parent",
    "WorkerFailedError": "._exceptions",
    "base_period_ns": "._due._grid",
    "format_stats": "._record._stats",
    "loop_factory": "._runner",
    "run": "._runner",
    "timerfd_available": "._wake._timer",
}


def __getattr__(name: str) -> _typing.Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_import_module(module, __name__), name)
    _publish(value)
    globals()[name] = value
    return value


def _publish(value: object) -> None:
    """Say a public name's home is ``gridtick`` (its reprs, tracebacks, pickles), not the
    private module it is defined in; ``gridtick._exceptions`` does it for its own at once,
    as an error may be raised before its name is ever looked up here."""
    if getattr(value, "__module__", "").startswith(__name__ + "."):  # classes, functions
        value.__module__ = __name__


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
