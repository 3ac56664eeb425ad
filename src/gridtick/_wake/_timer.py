"""The master timer: one wake source per scheduler.

Some facts about timerfd (timerfd_create(2)):

* Armed with ``TFD_TIMER_ABSTIME`` the first expiry is an absolute
  ``CLOCK_MONOTONIC`` instant and later ones are ``first + k*interval``,
  computed by the kernel. Nothing we do between ticks can shift the grid;
  a relative re-arm would leak every wake-to-dispatch delay into the period.
* The fd is readable while one or more expirations are unread. A read of
  exactly 8 bytes returns them as a native uint64 and resets the count; a
  late reader gets one readable event with a count > 1 (ticks are merged,
  never queued). With ``TFD_NONBLOCK`` a read with nothing pending fails with
  EAGAIN, which means 0 expirations (a spurious or already-drained wake).
* The fd is level-triggered in epoll: a wake that is not drained fires again
  at once, so every readiness event must read it.
* epoll returns on readiness whatever its own timeout, so the event loop's
  millisecond rounding of timeouts never delays a timerfd wake.
* ``os.read`` releases the interpreter lock around the syscall. In a thread
  beside a CPU-bound one (``run_in_thread``) that is a second hand-over per
  tick: the other thread, waiting for the lock, may take it during the read,
  and the tick then waits a switch interval or more to get it back. The
  masters drain through libc's ``read`` called via ``ctypes.PyDLL``, which
  keeps the lock (a non-blocking read of 8 bytes never waits; it costs the same).
* A value of 0 in ``it_value`` disarms the timer, so 0 is never a valid
  absolute first expiry (CLOCK_MONOTONIC is far past 0 on a running host).

And about ``CLOCK_REALTIME`` (``timebase="realtime"``):

* Armed with ``TFD_TIMER_ABSTIME | TFD_TIMER_CANCEL_ON_SET``, a read fails
  with ECANCELED (and the fd becomes readable at once) whenever the realtime
  clock is stepped: ``clock_settime``, ``ADJ_SETOFFSET``, a leap second, a
  resume from suspend. Slews (NTP/PTP frequency) move CLOCK_MONOTONIC too and
  are not reported. Re-arming after a step arms the timer as usual.
* ``timerfd_create(CLOCK_TAI)`` fails with EINVAL: there is no TAI timerfd.

``TimerFd`` is the fd itself; ``TimerFdMaster``, ``RealtimeTimerFdMaster`` and
``CallAtMaster`` implement the ``MasterTimer`` protocol the scheduler drives
(start / drain / close).
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import errno
import os
import sys
import time
from collections.abc import Callable
from typing import Any, Protocol

from .._exceptions import TimerError

__all__ = [
    "NEVER_NS",
    "CallAtMaster",
    "ClockedMaster",
    "MasterTimer",
    "RealtimeTimerFdMaster",
    "RelativeTimer",
    "TimerFd",
    "TimerFdMaster",
    "check_realtime_timerfd",
    "default_master_timer",
    "timerfd_available",
]

NEVER_NS = 1 << 62
"""An absolute expiry no monotonic clock reaches (timerfd accepts it): a timer armed
for nothing."""

_BYTEORDER = sys.byteorder
_read = os.read
_from_bytes = int.from_bytes
_CLOCK_REALTIME = 0
_CLOCK_MONOTONIC = 1
_TFD_TIMER_ABSTIME = 1
_TFD_TIMER_CANCEL_ON_SET = 2  # 1 << 1, <linux/timerfd.h>
_TFD_CLOEXEC = 0o2000000
_TFD_NONBLOCK = 0o4000


class MasterTimer(Protocol):
    """What the scheduler needs of a wake source."""

    def start(
        self,
        loop: asyncio.AbstractEventLoop,
        on_wake: Callable[[], None],
        first_ns: int,
        interval_ns: int,
    ) -> None:
        """Arm at absolute ``first_ns``, then every ``interval_ns`` (0 = one shot)."""

    def drain(self) -> int:
        """Consume and return the expirations since the last drain (0 = spurious)."""

    def rearm(self, first_ns: int, interval_ns: int) -> None:
        """Arm afresh (as ``start``, on the same loop and callback); pending expirations
        are dropped. A timer without it is replaced by a new one when the base changes."""

    def close(self) -> None:
        """Stop waking; idempotent."""


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _load_libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.timerfd_create.restype = ctypes.c_int
        libc.timerfd_settime.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.POINTER(_Itimerspec),
        ]
        libc.timerfd_settime.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


_HAVE_OS_TIMERFD = sys.version_info >= (3, 13) and hasattr(os, "timerfd_create")
_libc = None if _HAVE_OS_TIMERFD else _load_libc()


def _held_read() -> Any:
    """libc's ``read`` called through ``ctypes.PyDLL`` (keeping the interpreter lock),
    ``(fd, POINTER(c_uint64), 8) -> ssize_t`` with errno kept; ``None`` without libc."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.PyDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True).read
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(ctypes.c_uint64), ctypes.c_size_t]
    fn.restype = ctypes.c_ssize_t
    return fn


_HELD_READ = _held_read()


def _os_create(clock_id: int) -> int:
    if sys.version_info >= (3, 13):  # the os module has timerfd from 3.13
        return os.timerfd_create(clock_id, flags=os.TFD_NONBLOCK | os.TFD_CLOEXEC)
    raise AssertionError("unreachable")  # pragma: no cover


def _os_settime(fd: int, first_ns: int, interval_ns: int, cancel_on_set: bool) -> None:
    if sys.version_info >= (3, 13):
        flags = os.TFD_TIMER_ABSTIME
        if cancel_on_set:
            flags |= os.TFD_TIMER_CANCEL_ON_SET
        os.timerfd_settime_ns(fd, flags=flags, initial=first_ns, interval=interval_ns)


def timerfd_available() -> bool:
    """Whether this platform has timerfd (Linux, via ``os`` on 3.13+ or libc)."""
    return bool(_HAVE_OS_TIMERFD or _libc is not None)


class TimerFd:
    """A non-blocking, close-on-exec timerfd, ``CLOCK_MONOTONIC`` unless ``realtime``.

    A ``realtime`` timer is armed with ``TFD_TIMER_CANCEL_ON_SET``: its read fails
    with ECANCELED when the realtime clock is stepped.
    """

    __slots__ = ("_cancel_on_set", "_fd")

    def __init__(self, *, realtime: bool = False) -> None:
        self._cancel_on_set = realtime
        clock_id = _CLOCK_REALTIME if realtime else _CLOCK_MONOTONIC
        if _HAVE_OS_TIMERFD:
            try:
                self._fd = _os_create(clock_id)
            except OSError as exc:
                raise TimerError(exc.errno, f"timerfd_create failed: {exc.strerror}") from exc
            return
        if _libc is None:
            raise TimerError(errno.ENOSYS, "timerfd is not available on this platform")
        fd: int = _libc.timerfd_create(clock_id, _TFD_NONBLOCK | _TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise TimerError(err, f"timerfd_create failed: {os.strerror(err)}")
        self._fd = fd

    def fileno(self) -> int:
        return self._fd

    @property
    def closed(self) -> bool:
        return self._fd < 0

    def arm_absolute(self, first_ns: int, interval_ns: int) -> None:
        """First expiry at absolute ``first_ns`` on its clock, then every ``interval_ns``.

        A realtime timer is armed with cancel-on-set.
        """
        if first_ns <= 0:
            raise TimerError(errno.EINVAL, f"absolute first expiry must be > 0 (got {first_ns})")
        if _HAVE_OS_TIMERFD:
            try:
                _os_settime(self._fd, first_ns, interval_ns, self._cancel_on_set)
            except OSError as exc:
                raise TimerError(exc.errno, f"timerfd_settime failed: {exc.strerror}") from exc
            return
        assert _libc is not None
        spec = _Itimerspec(
            _Timespec(*divmod(interval_ns, 1_000_000_000)),
            _Timespec(*divmod(first_ns, 1_000_000_000)),
        )
        flags = _TFD_TIMER_ABSTIME | (_TFD_TIMER_CANCEL_ON_SET if self._cancel_on_set else 0)
        rc: int = _libc.timerfd_settime(self._fd, flags, ctypes.byref(spec), None)
        if rc < 0:
            err = ctypes.get_errno()
            raise TimerError(err, f"timerfd_settime failed: {os.strerror(err)}")

    def read_expirations(self) -> int:
        """Expirations since the last read; 0 when none are pending (EAGAIN)."""
        try:
            data = os.read(self._fd, 8)
        except BlockingIOError:
            return 0
        except InterruptedError:  # pragma: no cover - PEP 475 retries; kept for clarity
            return 0
        return int.from_bytes(data, _BYTEORDER)

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)

    def __repr__(self) -> str:
        clock = "realtime" if self._cancel_on_set else "monotonic"
        return f"<TimerFd fd={self._fd} {clock}>"


class TimerFdMaster:
    """GRID's wake source on Linux: one absolute timerfd watched with ``add_reader``."""

    __slots__ = ("_buf", "_fd", "_loop", "_ref", "_timer")

    def __init__(self) -> None:
        self._timer: TimerFd | None = None
        self._fd = -1  # the timer's fd while started, for drain
        self._loop: asyncio.AbstractEventLoop | None = None
        self._buf = ctypes.c_uint64()  # this master's own: only its loop thread drains it
        self._ref = ctypes.pointer(self._buf)

    def _read(self, fd: int) -> int:
        """Expirations pending on ``fd`` (0 if none); ``OSError`` for any other failure."""
        read = _HELD_READ
        if read is None:
            try:
                return _from_bytes(_read(fd, 8), _BYTEORDER)
            except BlockingIOError:
                return 0
        if read(fd, self._ref, 8) == 8:
            return self._buf.value
        err = ctypes.get_errno()
        if err in (errno.EAGAIN, errno.EINTR):  # none pending (or read at the next pass)
            return 0
        raise OSError(err, os.strerror(err))

    def start(
        self,
        loop: asyncio.AbstractEventLoop,
        on_wake: Callable[[], None],
        first_ns: int,
        interval_ns: int,
    ) -> None:
        timer = self._new_fd()
        try:
            timer.arm_absolute(first_ns, interval_ns)
            loop.add_reader(timer.fileno(), on_wake)
        except BaseException:
            timer.close()
            raise
        self._timer, self._fd, self._loop = timer, timer.fileno(), loop

    def _new_fd(self) -> TimerFd:
        return TimerFd()

    def rearm(self, first_ns: int, interval_ns: int) -> None:
        # timerfd_settime resets the expiration count: nothing pending survives it.
        assert self._timer is not None
        self._timer.arm_absolute(first_ns, interval_ns)

    def drain(self) -> int:
        # This runs once per tick, first thing.
        fd = self._fd
        if fd < 0:
            return 0
        return self._read(fd)

    def close(self) -> None:
        timer, loop = self._timer, self._loop
        self._timer = self._loop = None
        self._fd = -1
        if timer is None:
            return
        try:
            if loop is not None and not loop.is_closed():
                loop.remove_reader(timer.fileno())
        finally:
            timer.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self._timer!r}>"


class RealtimeTimerFdMaster(TimerFdMaster):
    """``timebase="realtime"``'s wake source: an absolute ``CLOCK_REALTIME`` timerfd
    armed with ``TFD_TIMER_CANCEL_ON_SET``.

    A read that fails with ECANCELED (the clock was stepped) calls
    ``on_clock_step`` (the scheduler measures the step, re-anchors and re-arms)
    and counts as no expiration.
    """

    __slots__ = ("on_clock_step",)

    def __init__(self) -> None:
        super().__init__()
        self.on_clock_step: Callable[[], None] | None = None
        """Called from ``drain`` when the realtime clock was stepped."""

    def _new_fd(self) -> TimerFd:
        return TimerFd(realtime=True)

    def drain(self) -> int:
        fd = self._fd
        if fd < 0:
            return 0
        try:
            return self._read(fd)
        except OSError as exc:
            if exc.errno != errno.ECANCELED:
                raise TimerError(exc.errno, f"timerfd read failed: {exc.strerror}") from exc
        on_clock_step = self.on_clock_step
        if on_clock_step is not None:
            on_clock_step()
        return 0


def check_realtime_timerfd() -> None:
    """Raise ``TimerError`` unless a ``CLOCK_REALTIME`` timerfd with cancel-on-set can be
    created and armed here (creates one, arms it far ahead, closes it)."""
    if not timerfd_available():
        raise TimerError(
            errno.ENOSYS,
            "`timebase` 'realtime' needs a CLOCK_REALTIME timerfd with TFD_TIMER_CANCEL_ON_SET "
            f"(Linux); timerfd is not available on this platform ({sys.platform})",
        )
    try:
        timer = TimerFd(realtime=True)
    except TimerError as exc:
        raise TimerError(
            exc.errno, f"`timebase` 'realtime' needs a CLOCK_REALTIME timerfd: {exc.strerror}"
        ) from exc
    try:
        timer.arm_absolute(time.time_ns() + 3600 * 1_000_000_000, 0)
    except TimerError as exc:
        raise TimerError(
            exc.errno,
            "`timebase` 'realtime' needs TFD_TIMER_ABSTIME | TFD_TIMER_CANCEL_ON_SET on a "
            f"CLOCK_REALTIME timerfd: {exc.strerror}",
        ) from exc
    finally:
        timer.close()


class ClockedMaster:
    """A master timer counted on a clock, with timerfd's rules: expiry ``k`` is at
    ``first + k*interval``, ``drain`` returns how many passed since the last drain
    (merged, never queued), 0 when none did. Subclasses decide how a wake is
    delivered (``_armed`` is called once the schedule is set).
    """

    __slots__ = ("_consumed", "_first", "_interval", "_loop", "_now_ns", "_on_wake")

    def __init__(self, now_ns: Callable[[], int]) -> None:
        self._now_ns = now_ns
        self._loop: asyncio.AbstractEventLoop | None = None
        self._on_wake: Callable[[], None] | None = None
        self._first = self._interval = self._consumed = 0

    def start(
        self,
        loop: asyncio.AbstractEventLoop,
        on_wake: Callable[[], None],
        first_ns: int,
        interval_ns: int,
    ) -> None:
        self._loop, self._on_wake = loop, on_wake
        self._first, self._interval, self._consumed = first_ns, interval_ns, 0
        self._armed()

    def rearm(self, first_ns: int, interval_ns: int) -> None:
        self._first, self._interval, self._consumed = first_ns, interval_ns, 0
        self._armed()

    def _armed(self) -> None:
        raise NotImplementedError

    def _expired_by(self, instant_ns: int) -> int:
        if instant_ns < self._first:
            return 0
        if not self._interval:
            return 1
        return (instant_ns - self._first) // self._interval + 1

    def drain(self) -> int:
        total = self._expired_by(self._now_ns())
        pending, self._consumed = total - self._consumed, max(total, self._consumed)
        return max(pending, 0)

    def close(self) -> None:
        self._on_wake = None

    @property
    def closed(self) -> bool:
        return self._on_wake is None


class CallAtMaster(ClockedMaster):
    """Fallback wake source: ``loop.call_at`` on absolute targets.

    Each target is ``first + k*interval`` on the scheduler's clock, converted to
    loop time afresh at every re-arm, so errors never accumulate (no drift); the
    loop's timer resolution still rounds each wake (about 0.5 ms late on average).
    """

    __slots__ = ("_handle",)

    def __init__(self, now_ns: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__(now_ns)
        self._handle: asyncio.TimerHandle | None = None

    def _armed(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
        self._arm(self._first)

    def _arm(self, target_ns: int) -> None:
        assert self._loop is not None
        delay = (target_ns - self._now_ns()) / 1e9
        self._handle = self._loop.call_at(self._loop.time() + delay, self._fire)

    def _fire(self) -> None:
        self._handle = None
        on_wake = self._on_wake
        if on_wake is None:
            return
        on_wake()
        if self._on_wake is None or self._handle is not None:
            return
        if self._interval:
            elapsed = self._now_ns() - self._first
            self._arm(self._first + (max(elapsed, 0) // self._interval + 1) * self._interval)
        elif self._consumed == 0:
            self._arm(self._first)  # one-shot not yet due (woke early): try again

    def close(self) -> None:
        super().close()
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

    def __repr__(self) -> str:
        return f"<CallAtMaster interval_ns={self._interval}>"


def default_master_timer(now_ns: Callable[[], int] = time.monotonic_ns) -> MasterTimer:
    """A timerfd master on Linux, the absolute ``call_at`` fallback elsewhere."""
    if timerfd_available():
        return TimerFdMaster()
    return CallAtMaster(now_ns)


class RelativeTimer:
    """LEGACY's wake: ``loop.call_at(loop.time() + delay)``, exactly that naive."""

    __slots__ = ("_loop",)

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def call_later(self, delay_ns: int, callback: Callable[[], None]) -> asyncio.TimerHandle:
        loop = self._loop
        return loop.call_at(loop.time() + delay_ns / 1e9, callback)
