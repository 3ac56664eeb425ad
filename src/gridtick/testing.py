"""Virtual time: drive the real dispatcher deterministically, with no sleeps.

``VirtualTime`` owns a virtual clock, a virtual master timer (the timerfd's
semantics: absolute expiries, merged counts, level-triggered readiness) and a
virtual relative timer for LEGACY. Build schedulers with ``vt.scheduler(...)``,
then move time with ``await vt.advance(ns)``: every wake due in between is
delivered in order, each followed by running the event loop until it is idle,
so you see exactly which tasks ran, with what lateness and skip counts.

* ``wake_latency_ns``: how late every wake is delivered after its expiry
  (an int, or a callable ``expiry_ns -> latency``); a latency longer than the
  base period merges ticks, exactly like a late timerfd reader.
* ``loop_delay_ns``: how long the loop is busy with other callbacks queued
  ahead of each master-timer wake once it is delivered (an int, or a callable
  ``expiry_ns -> delay``): a service sharing the loop, deterministically.
* ``vt.consume(ns)``: time passes inside the running code (a CPU-bound body);
  no wake is delivered meanwhile, the next ones arrive late and merged.

The loop's "select" is virtual too (``vt.probe``): it is called when the loop
is idle and returns when the next virtual instant is delivered, so a
scheduler's wake statistics and its tasks' lateness split
(``TaskStats.lateness_split``) see ``wake_latency_ns`` as the host's part and
``loop_delay_ns`` (or a ``consume`` that held the loop past an expiry) as the
loop's, exactly.
* ``await vt.sleep(ns)``: an ``await`` that takes ``ns`` of virtual time.
* A precision wake (``Scheduler(lead=...)``) spins on the virtual clock by moving it
  to the grid point (``VirtualClock.spin_until``), as a spin would use up the time.
* ``vt.realtime``: a virtual CLOCK_REALTIME (the monotonic clock plus an
  offset) for ``vt.scheduler(timebase="realtime")``; ``vt.step_realtime(ns)``
  steps it forward or back, as ``clock_settime`` would, at any moment (also
  while a run is in flight): the monotonic clock does not move, and every
  realtime master timer reports the step like a cancel-on-set timerfd (its
  next read fails, at once). The machine's clocks are never touched.

Replicas (``Scheduler(replicas=...)``) on virtual time: ``MemoryStore(vt)`` is an
in-memory coordinator's store and ``MemoryCoordinator(store, ttl=...)`` one member's
handle on it; the test expires leases (``store.expire``), kills members
(``store.kill``) and cuts one off (``handle.reachable = False``).

Works on the standard asyncio loop (it reads the loop's ready queue to know
when the loop is idle). The pytest plugin provides a ``virtual_time`` fixture.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
from collections.abc import Callable
from typing import Any

from ._replica.memory import MemoryCoordinator, MemoryStore
from ._scheduler import Scheduler
from ._wake._timer import ClockedMaster

__all__ = [
    "DEFAULT_REALTIME_START_NS",
    "MemoryCoordinator",
    "MemoryStore",
    "VirtualClock",
    "VirtualMasterTimer",
    "VirtualProbe",
    "VirtualRealtimeClock",
    "VirtualTime",
]

DEFAULT_REALTIME_START_NS = 1_767_225_600 * 1_000_000_000
"""Where ``VirtualTime.realtime`` starts by default: 2026-01-01T00:00:00Z."""


class VirtualClock:
    """A clock that moves only when told to. ``now_ns()`` like ``time.monotonic_ns``."""

    __slots__ = ("_now",)

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self._now = start_ns

    def now_ns(self) -> int:
        return self._now

    def spin_until(self, target_ns: int, now_ns: int) -> tuple[int, int]:
        """A precision wake's spin (``Scheduler(lead=...)``): time moves to ``target_ns``.

        Returns ``(now, preempted spins)`` like the real spin (never preempted here).
        """
        self._move_to(target_ns)
        return self._now, 0

    def _move_to(self, instant_ns: int) -> None:
        if instant_ns > self._now:
            self._now = instant_ns

    def __repr__(self) -> str:
        return f"VirtualClock(now_ns={self._now})"


class VirtualRealtimeClock:
    """A virtual CLOCK_REALTIME: the virtual monotonic clock plus an offset that only
    ``VirtualTime.step_realtime`` changes. ``now_ns()`` like ``time.time_ns``;
    ``monotonic_ns()`` is its step-free reference (the scheduler measures steps by it)."""

    __slots__ = ("_mono", "offset_ns")

    def __init__(self, monotonic: VirtualClock, offset_ns: int) -> None:
        self._mono = monotonic
        self.offset_ns = offset_ns

    def now_ns(self) -> int:
        return self._mono.now_ns() + self.offset_ns

    def monotonic_ns(self) -> int:
        return self._mono.now_ns()

    def spin_until(self, target_ns: int, now_ns: int) -> tuple[int, int]:
        """A precision wake's spin on this clock: the monotonic clock moves to the target."""
        self._mono._move_to(target_ns - self.offset_ns)
        return self.now_ns(), 0

    def __repr__(self) -> str:
        return f"VirtualRealtimeClock(now_ns={self.now_ns()}, offset_ns={self.offset_ns})"


class VirtualMasterTimer(ClockedMaster):
    """The master-timer protocol on virtual time, with timerfd's counting rules.

    With ``realtime=True`` it counts on ``vt.realtime`` and behaves like a
    CLOCK_REALTIME timerfd armed with cancel-on-set: after a step, its next
    ``drain`` reports it (``on_clock_step``) and returns 0, and a wake is
    delivered at once to make that read happen.
    """

    def __init__(self, vt: VirtualTime, *, realtime: bool = False) -> None:
        super().__init__(vt.realtime.now_ns if realtime else vt.clock.now_ns)
        self._vt = vt
        self.realtime = realtime
        self._cancelled = False
        self.probe = vt.probe
        """The virtual select's instants, for the scheduler's wake split."""
        self._arming = 0  # deliveries scheduled under an earlier arming are dropped
        self.wakes = 0
        """Readiness events delivered so far."""
        self.armings: list[tuple[int, int]] = []
        """Every ``(first_ns, interval_ns)`` the timer was armed with, in order."""
        self.cancels = 0
        """Reads that reported a clock step (ECANCELED)."""
        if realtime:
            self.on_clock_step: Callable[[], None] | None = None
            """Called from ``drain`` when the virtual realtime clock was stepped."""

    def _armed(self) -> None:
        self._arming += 1
        self._cancelled = False
        self.armings.append((self._first, self._interval))
        self._schedule_delivery()

    def _schedule_delivery(self) -> None:
        if self._interval == 0 and self._consumed:
            return  # one-shot, already served
        expiry = self._first + self._consumed * self._interval
        arming = self._arming
        at = expiry - (self._now_ns() - self._vt.clock.now_ns())  # on the monotonic queue
        self._vt._at(at + self._vt._latency(at), lambda: self._deliver(arming))

    def _clock_set(self) -> None:
        """The realtime clock was stepped: cancel-on-set, as the kernel does it."""
        if not self.realtime or self._loop is None or self.closed:
            return
        self._cancelled = True
        self._arming += 1  # deliveries planned on the old clock are void
        arming = self._arming
        now = self._vt.clock.now_ns()
        self._vt._at(now + self._vt._latency(now), lambda: self._deliver_cancel(arming))

    def _deliver_cancel(self, arming: int) -> None:
        if self._on_wake is None or self._loop is None or arming != self._arming:
            return
        self.wakes += 1
        self._loop.call_soon(self._wake_and_rearm, arming)

    def drain(self) -> int:
        if not self._cancelled:
            return super().drain()
        # The read fails with ECANCELED and zeroes the count: what expired is consumed.
        self._cancelled = False
        self.cancels += 1
        self._consumed = max(self._consumed, self._expired_by(self._now_ns()))
        on_clock_step = getattr(self, "on_clock_step", None)
        if on_clock_step is not None:
            on_clock_step()
        return 0

    def _deliver(self, arming: int) -> None:
        if self._on_wake is None or self._loop is None or arming != self._arming:
            return
        if self._expired_by(self._now_ns()) > self._consumed or self._cancelled:
            self.wakes += 1
            delay = self._vt._loop_delay(self._first + self._consumed * self._interval)
            if delay:  # other callbacks ready ahead of the wake, in the same pass
                self._loop.call_soon(self._vt.consume, delay)
            self._loop.call_soon(self._wake_and_rearm, arming)
        else:
            self._schedule_delivery()

    def _wake_and_rearm(self, arming: int) -> None:
        if self._on_wake is None or arming != self._arming:
            return
        self._on_wake()
        if self._on_wake is not None and arming == self._arming:
            self._schedule_delivery()


class _VirtualRelativeTimer:
    """LEGACY's ``call_at(loop.time() + delay)`` on virtual time."""

    def __init__(self, vt: VirtualTime, loop: asyncio.AbstractEventLoop) -> None:
        self._vt, self._loop = vt, loop

    def call_later(self, delay_ns: int, callback: Callable[[], None]) -> _Handle:
        target = self._vt.clock.now_ns() + delay_ns
        handle = _Handle(self._loop, callback)
        self._vt._at(target + self._vt._latency(target), handle.fire)
        return handle


class _Handle:
    __slots__ = ("_callback", "_loop", "cancelled")

    def __init__(self, loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> None:
        self._loop, self._callback, self.cancelled = loop, callback, False

    def cancel(self) -> None:
        self.cancelled = True

    def fire(self) -> None:
        if not self.cancelled:
            self._loop.call_soon(self._callback)


class VirtualProbe:
    """The virtual loop's select: ``call_ns`` when it went idle, ``return_ns`` when woken."""

    __slots__ = ("call_ns", "return_ns")

    def __init__(self) -> None:
        self.call_ns = self.return_ns = 0

    def remove(self) -> None:
        """Nothing to undo (the scheduler's probe protocol)."""

    def __repr__(self) -> str:
        return f"VirtualProbe(call_ns={self.call_ns}, return_ns={self.return_ns})"


class VirtualTime:
    """A virtual clock plus virtual timers, and the means to move time."""

    def __init__(
        self,
        start_ns: int = 1_000_000_000,
        *,
        wake_latency_ns: int | Callable[[int], int] = 0,
        realtime_start_ns: int = DEFAULT_REALTIME_START_NS,
        loop_delay_ns: int | Callable[[int], int] = 0,
    ) -> None:
        self.clock = VirtualClock(start_ns)
        self.realtime = VirtualRealtimeClock(self.clock, realtime_start_ns - start_ns)
        """The virtual CLOCK_REALTIME (``vt.step_realtime`` steps it)."""
        self.wake_latency_ns = wake_latency_ns
        self.loop_delay_ns = loop_delay_ns
        self.probe = VirtualProbe()
        self._queue: list[tuple[int, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self.timers: list[VirtualMasterTimer] = []
        """Every master timer handed out, in order (inspect ``closed``, ``wakes``)."""

    # -- what schedulers are built with

    def now_ns(self) -> int:
        return self.clock.now_ns()

    def master_timer(self) -> VirtualMasterTimer:
        timer = VirtualMasterTimer(self)
        self.timers.append(timer)
        return timer

    def realtime_master_timer(self) -> VirtualMasterTimer:
        """A master timer on ``vt.realtime`` with cancel-on-set (``timebase="realtime"``)."""
        timer = VirtualMasterTimer(self, realtime=True)
        self.timers.append(timer)
        return timer

    def relative_timer(self, loop: asyncio.AbstractEventLoop) -> _VirtualRelativeTimer:
        return _VirtualRelativeTimer(self, loop)

    def scheduler(self, **options: Any) -> Scheduler:
        """A ``Scheduler`` on this virtual time (both clocks, both timers); options pass on.

        With ``timebase="realtime"`` its clock is ``vt.realtime`` (the telemetry
        clock is the scheduler's own realtime view of it) and its master timer a
        realtime one.
        """
        if options.get("timebase") == "realtime":
            options.setdefault("clock", self.realtime)
            options.setdefault("timer", self.realtime_master_timer)
        else:
            options.setdefault("clock", self.clock)
            options.setdefault("telemetry_clock", self.clock)
            options.setdefault("timer", self.master_timer)
        options.setdefault("relative_timer", self.relative_timer)
        return Scheduler(**options)

    # -- moving time

    def _latency(self, expiry_ns: int) -> int:
        latency = self.wake_latency_ns
        return latency(expiry_ns) if callable(latency) else latency

    def _loop_delay(self, expiry_ns: int) -> int:
        delay = self.loop_delay_ns
        return delay(expiry_ns) if callable(delay) else delay

    def _at(self, instant_ns: int, action: Callable[[], None]) -> None:
        heapq.heappush(self._queue, (instant_ns, next(self._seq), action))

    def step_realtime(self, ns: int) -> None:
        """Step the virtual CLOCK_REALTIME by ``ns`` (negative: back); monotonic time stays.

        Like ``clock_settime``: every realtime master timer reports the step (a
        cancel-on-set read), delivered at once, so a scheduler on it handles the
        step at the loop's next iteration, even with a run in flight.
        """
        if type(ns) is not int:
            raise ValueError(f"`ns` must be an int of nanoseconds (got {ns!r})")
        self.realtime.offset_ns += ns
        for timer in self.timers:
            timer._clock_set()

    def consume(self, ns: int) -> None:
        """Let ``ns`` pass inside running code: no wake is delivered meanwhile."""
        if ns < 0:
            raise ValueError(f"`ns` must not be negative (got {ns})")
        self.clock._move_to(self.clock.now_ns() + ns)

    async def sleep(self, ns: int) -> None:
        """An await that lasts ``ns`` of virtual time."""
        future = asyncio.get_running_loop().create_future()

        def wake() -> None:
            if not future.done():
                future.set_result(None)

        self._at(self.clock.now_ns() + ns, wake)
        await future

    async def advance(self, ns: int) -> None:
        """Move time forward by ``ns``, delivering every wake due on the way."""
        await self.advance_to(self.clock.now_ns() + ns)

    async def advance_to(self, instant_ns: int) -> None:
        """Move time to ``instant_ns``, delivering every wake due on the way, in order."""
        await self.settle()
        queue = self._queue
        probe = self.probe
        while queue and queue[0][0] <= instant_ns:
            when, _, action = heapq.heappop(queue)
            probe.call_ns = self.clock.now_ns()  # idle: the loop is in its select
            self.clock._move_to(when)
            probe.return_ns = self.clock.now_ns()
            action()
            await self.settle()
        self.clock._move_to(instant_ns)
        await self.settle()

    async def run(
        self, scheduler: Scheduler, duration_ns: int, *, step_ns: int | None = None
    ) -> None:
        """Run ``scheduler`` for ``duration_ns`` of virtual time and wait until it has stopped."""
        run = asyncio.get_running_loop().create_task(scheduler.run(duration_ns=duration_ns))
        await self.settle()
        end = self.clock.now_ns() + duration_ns
        step = step_ns or duration_ns
        while not run.done() and self.clock.now_ns() < end:
            await self.advance(min(step, end - self.clock.now_ns()))
        # Runs still in flight at the end get virtual time to finish while the scheduler
        # waits for them (its stop_timeout is real time, so this loop is bounded).
        while not run.done():
            await self.advance(scheduler.base_period_ns or 1_000_000)
        await run

    async def settle(self) -> None:
        """Run the event loop until nothing is ready (virtual wakes excluded)."""
        loop = asyncio.get_running_loop()
        for _ in range(10_000):
            await asyncio.sleep(0)
            ready = getattr(loop, "_ready", None)
            if ready is None:  # a loop without a visible ready queue: a fixed number of rounds
                for _ in range(50):
                    await asyncio.sleep(0)
                return
            if not ready:
                return
        raise RuntimeError("the event loop never became idle (a busy callback loop?)")

    def close(self) -> None:
        """Drop pending virtual wakes."""
        self._queue.clear()

    def __repr__(self) -> str:
        return f"<VirtualTime now_ns={self.clock.now_ns()} pending={len(self._queue)}>"
