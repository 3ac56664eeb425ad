"""The realtime timebase's options and its real timer: bad input refused, steps read right."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import time

import pytest

import gridtick
from gridtick import ConfigurationError, DispatchMode, TimerError
from gridtick._wake import _timer as timer_module
from gridtick._wake._timer import RealtimeTimerFdMaster, TimerFd, check_realtime_timerfd
from gridtick.testing import VirtualTime
from helpers import LoopFactory, NullLogger, loop_factories

MS = 1_000_000


def _fds() -> set[str]:
    return set(os.listdir("/proc/self/fd"))


def _timerfds() -> int:
    count = 0
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):  # the listing's own fd is gone
            count += os.readlink(f"/proc/self/fd/{fd}") == "anon_inode:[timerfd]"
    return count


@pytest.mark.parametrize(
    ("timebase", "shown"),
    [("utc", "'utc'"), ("REALTIME", "'REALTIME'"), (1, "1"), (None, "None")],
)
def test_unknown_timebase_is_refused(timebase: object, shown: str) -> None:
    """An unknown timebase is a ConfigurationError naming the argument and the choices."""
    with pytest.raises(
        ConfigurationError,
        match=rf"^`timebase` must be 'monotonic' or 'realtime' \(got {shown}\)$",
    ):
        gridtick.Scheduler(timebase=timebase)  # type: ignore[arg-type]


def test_tai_is_refused_with_the_reason() -> None:
    """timebase='tai' is refused: the kernel has no CLOCK_TAI timerfd."""
    with pytest.raises(ConfigurationError, match=r"\(got 'tai'\); CLOCK_TAI has no timerfd"):
        gridtick.Scheduler(timebase="tai")


def test_realtime_with_legacy_is_refused() -> None:
    """LEGACY keeps no grid, so timebase='realtime' with it is refused."""
    with pytest.raises(
        ConfigurationError,
        match=r"^`timebase` 'realtime' needs mode=DispatchMode.GRID: .*\(got mode='legacy'\)$",
    ):
        gridtick.Scheduler(timebase="realtime", mode=DispatchMode.LEGACY)


def test_realtime_clock_needs_a_monotonic_reference() -> None:
    """An injected realtime clock without monotonic_ns() is refused (steps cannot be sized)."""
    vt = VirtualTime()
    with pytest.raises(ConfigurationError, match=r"must have now_ns\(\) \(realtime\) and mono"):
        gridtick.Scheduler(timebase="realtime", clock=vt.clock, timer=vt.realtime_master_timer)


def test_no_timerfd_is_a_timer_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without timerfd, timebase='realtime' is a TimerError at construction, nothing opened."""
    monkeypatch.setattr(timer_module, "timerfd_available", lambda: False)
    before = _fds()
    with pytest.raises(TimerError, match=r"needs a CLOCK_REALTIME timerfd with TFD_TIMER_CANCEL"):
        gridtick.Scheduler(timebase="realtime")
    assert _fds() == before


def test_cancel_on_set_refused_is_a_timer_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """A kernel that refuses cancel-on-set arming: TimerError, and the probe's fd is closed."""

    def refuse(self: TimerFd, first_ns: int, interval_ns: int) -> None:
        raise TimerError(errno.EINVAL, "timerfd_settime failed: Invalid argument")

    monkeypatch.setattr(TimerFd, "arm_absolute", refuse)
    before = _fds()
    with pytest.raises(TimerError, match=r"needs TFD_TIMER_ABSTIME \| TFD_TIMER_CANCEL_ON_SET"):
        check_realtime_timerfd()
    assert _fds() == before


@pytest.mark.asyncio
async def test_timer_without_step_reports_fails_the_start() -> None:
    """An injected timer that cannot report steps: run() raises ConfigurationError."""
    vt = VirtualTime()
    sched = gridtick.Scheduler(
        timebase="realtime", clock=vt.realtime, timer=vt.master_timer, logger=NullLogger()
    )
    sched.add_cyclic(lambda: None, period_ns=10 * MS, name="t")
    with pytest.raises(ConfigurationError, match=r"reports clock steps .* timebase 'realtime'"):
        await sched.run(duration_ns=50 * MS)
    assert sched.state is gridtick.SchedulerState.FAILED


@pytest.mark.parametrize("held", [True, False], ids=["held-read", "os-read"])
def test_realtime_drain_reports_a_step_and_translates_other_errors(
    monkeypatch: pytest.MonkeyPatch, held: bool
) -> None:
    """ECANCELED on read calls on_clock_step and counts 0; any other error is a TimerError."""
    master = RealtimeTimerFdMaster()
    steps: list[int] = []
    master.on_clock_step = lambda: steps.append(1)
    master._fd = 99  # drain reads through the module's readers, replaced below
    code = [errno.ECANCELED]

    def held_read(fd: int, buf: object, n: int) -> int:  # libc's read: -1 and errno
        ctypes.set_errno(code[0])
        return -1

    def read(fd: int, n: int) -> bytes:  # os.read
        raise OSError(code[0], os.strerror(code[0]))

    monkeypatch.setattr(timer_module, "_HELD_READ", held_read if held else None)
    monkeypatch.setattr(timer_module, "_read", read)
    assert master.drain() == 0 and steps == [1]
    code[0] = errno.EAGAIN  # nothing pending
    assert master.drain() == 0 and steps == [1]
    code[0] = errno.EIO
    with pytest.raises(TimerError, match="timerfd read failed"):
        master.drain()
    master._fd = -1


def test_realtime_timerfd_ticks_on_the_realtime_clock() -> None:
    """A CLOCK_REALTIME timerfd armed with cancel-on-set expires at realtime instants."""
    timer = TimerFd(realtime=True)
    try:
        first = (time.time_ns() // (10 * MS) + 2) * 10 * MS
        timer.arm_absolute(first, 10 * MS)
        assert "realtime" in repr(timer)
        while time.time_ns() < first + 25 * MS:
            time.sleep(0.005)
        assert timer.read_expirations() >= 3
    finally:
        timer.close()


@pytest.mark.realtime
@pytest.mark.parametrize("new_loop", loop_factories())
def test_realtime_scheduler_on_the_real_clock(new_loop: LoopFactory) -> None:
    """timebase='realtime' on the real timerfd: slots on realtime multiples, modest lateness."""
    records: list[gridtick.CycleRecord] = []
    before = _timerfds()

    async def main() -> None:
        sched = gridtick.Scheduler(
            timebase="realtime", on_cycle=records.append, logger=NullLogger(), log_window=None
        )
        sched.add_cyclic(lambda: None, period_ns=5 * MS, name="t")
        await sched.run(duration=0.2)

    loop = new_loop()
    try:
        loop.run_until_complete(main())
    finally:
        loop.close()
    assert len(records) >= 30
    assert {r.nominal_ns % (5 * MS) for r in records} == {0}
    assert abs(records[-1].start_ns - time.time_ns()) < 1_000 * MS  # realtime instants
    lateness = sorted(r.lateness_ns for r in records)
    assert lateness[0] >= 0 and lateness[len(lateness) // 2] < 5 * MS
    assert _timerfds() == before
