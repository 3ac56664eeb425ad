"""The master timer's drain keeps the interpreter lock (no hand-over inside a tick)."""

from __future__ import annotations

import sys
import threading
import time

import pytest

from gridtick._wake._timer import _HELD_READ, TimerFd, TimerFdMaster

MS = 1_000_000


@pytest.mark.skipif(_HELD_READ is None, reason="libc's read is not reachable here (no Linux)")
def test_drain_does_not_let_a_waiting_thread_take_the_lock() -> None:
    """A thread waiting for the lock never runs while the drain reads the timerfd."""
    timer = TimerFd()
    master = TimerFdMaster()
    counter = [0]
    stop = threading.Event()

    def contender() -> None:  # wants the lock all the time; lets it go every 1 000 steps
        while not stop.is_set():
            counter[0] += 1
            if counter[0] % 1000 == 0:
                time.sleep(0)

    saved = sys.getswitchinterval()
    sys.setswitchinterval(1.0)  # no forced switch within the test: only a release lets it in
    thread = threading.Thread(target=contender)
    try:
        timer.arm_absolute(time.monotonic_ns() + MS, 20_000)  # expirations pending at each read
        master._fd = timer.fileno()
        thread.start()
        while counter[0] == 0:
            time.sleep(0.001)
        time.sleep(0.003)  # a few expirations pile up
        drained, handovers = [], 0
        for _ in range(2000):  # with os.read, 1-3 % of these let the contender in
            before = counter[0]
            drained.append(master.drain())
            handovers += counter[0] != before
    finally:
        stop.set()
        sys.setswitchinterval(saved)
        thread.join()
        master._fd = -1
        timer.close()
    assert drained[0] >= 1 and drained.count(0) > 0  # both paths: data, then EAGAIN
    assert handovers == 0
