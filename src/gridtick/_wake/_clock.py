"""Clocks: anything with ``now_ns() -> int``; the default reads ``CLOCK_MONOTONIC``."""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "MonotonicClock", "as_now_ns"]


@runtime_checkable
class Clock(Protocol):
    """A source of absolute time in integer nanoseconds."""

    def now_ns(self) -> int: ...


class MonotonicClock:
    """``CLOCK_MONOTONIC`` (``time.monotonic_ns``), the timeline timerfd ticks on."""

    __slots__ = ()
    now_ns = staticmethod(time.monotonic_ns)

    def __repr__(self) -> str:
        return "MonotonicClock()"


def as_now_ns(clock: object, argument: str) -> object:
    """The bound ``now_ns`` of a clock, accepting an object with ``now_ns`` or a callable."""
    from .._exceptions import SignatureError

    if clock is None:
        return time.monotonic_ns
    now_ns = getattr(clock, "now_ns", None)
    if callable(now_ns):
        return now_ns
    if callable(clock):
        return clock
    raise SignatureError(
        f"`{argument}` must have a now_ns() method or be a callable returning int "
        f"nanoseconds (got {clock!r})"
    )
