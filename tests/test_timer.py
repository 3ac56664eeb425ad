"""The master timer: timerfd facts (flags, merged counts, EAGAIN) and the call_at fallback."""

from __future__ import annotations

import asyncio
import fcntl
import os
import time

import pytest

import gridtick
from gridtick._wake._timer import CallAtMaster, TimerFd, timerfd_available

pytestmark = pytest.mark.skipif(not timerfd_available(), reason="timerfd is Linux-only")


def test_timerfd_is_nonblocking_cloexec_and_counts_merged_expirations() -> None:
    """A fresh timerfd reads 0 (EAGAIN); a late read returns every expiry once; close is final."""
    timer = TimerFd()
    fd = timer.fileno()
    assert os.get_blocking(fd) is False
    assert fcntl.fcntl(fd, fcntl.F_GETFD) & fcntl.FD_CLOEXEC
    assert timer.read_expirations() == 0
    first = time.monotonic_ns() + 1_000_000
    timer.arm_absolute(first, 1_000_000)

    def expired() -> int:  # expiries due by now, on the kernel's own schedule
        return (time.monotonic_ns() - first) // 1_000_000 + 1

    time.sleep(0.0105)  # about ten expirations, read at once (more if the host is slow)
    due_before = expired()
    merged = timer.read_expirations()
    due_after = expired()
    assert 10 <= due_before <= merged <= due_after
    # Read once, never again: a second read returns only expiries that came since.
    assert timer.read_expirations() <= expired() - merged
    timer.close()
    timer.close()
    assert timer.closed
    with pytest.raises(OSError):
        os.fstat(fd)


def test_arm_rejects_zero() -> None:
    """An absolute expiry of 0 would disarm the timer: refused."""
    timer = TimerFd()
    with pytest.raises(gridtick.TimerError, match="must be > 0"):
        timer.arm_absolute(0, 1_000_000)
    timer.close()


@pytest.mark.realtime
def test_call_at_fallback_holds_the_grid() -> None:
    """Without timerfd, GRID on absolute call_at targets does not drift (ms-rounded wakes)."""
    sched = gridtick.Scheduler(timer=CallAtMaster, log_window=None)
    sched.add_cyclic(lambda: None, period=0.002, name="t")
    asyncio.run(sched.run(duration=1.0))
    stats = sched.stats()["t"]
    assert 450 <= stats.cycles + stats.skipped_slots <= 500
    # LEGACY on the same call_at wakes drifts 150-270 µs per cycle here. A host that stalls
    # the loop for tens of ms late in a 1 s run tilts even the robust fit by a few µs per
    # cycle (7.7 seen under CI), so the bound is an order below LEGACY, not a tight one.
    assert abs(stats.drift_ns_per_cycle) < 20_000
