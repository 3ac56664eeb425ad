"""The scheduling timebase: ``CLOCK_MONOTONIC`` (default) or ``CLOCK_REALTIME``.

With ``timebase="realtime"`` the grid is anchored on the ``CLOCK_REALTIME``
origin: slot ``k`` of a task is at ``O + k*P`` realtime nanoseconds, a
multiple of every base period, so two hosts whose clocks are disciplined by
PTP or chrony run every lattice in phase with no configuration (and so do two
processes, whatever their task sets). The epoch is 0; each task's first slot
is its first strictly after the start.

Theory of operation
-------------------
The scheduler reads realtime as ``monotonic + offset`` (``WallClock``): the
offset is measured once at start and again at each step, and stays fixed in
between, because slews (NTP/PTP frequency corrections) move both clocks
alike; only a step changes it. So the scheduler's view of time changes at
one instant only, when the step is handled, never behind its back while a
pass runs. The measured offset errs on the late side by the gap between the
two clock reads (tens of ns): the view is never behind the kernel's realtime,
so a timerfd wake always finds its slot due.

The master timer is a ``CLOCK_REALTIME`` timerfd armed with
``TFD_TIMER_ABSTIME | TFD_TIMER_CANCEL_ON_SET``; a step makes its read fail
with ECANCELED, and the scheduler's clock steps (``_core._clock_steps``) then:

1. measures the step: the new offset minus the old (the monotonic reference
   is what makes the size exact; a realtime reading alone cannot tell a step
   from elapsed time);
2. re-anchors by slot index. Forward: every slot the step jumped over (and
   any slot due before it and not served yet) is skipped, counted like a
   skip-realign's and reported on the task's next run; the next run is its
   first slot strictly after the new now. Backward: nothing moves; each task
   waits for its next slot not yet served, on the new clock, so no slot ever
   runs twice;
3. re-arms the timer on the base lattice after the new now, and logs
   ``clock_stepped`` (``step_ns``, ``at_ns``, ``slots_skipped``, ...).

Lateness, honestly: every lateness is measured against the slot's nominal
realtime instant, on the clock as it read when the run started (the
telemetry clock is the same view, so ``*_ns`` instants in records and logs
are realtime and comparable across hosts). Across a forward step the next
run is on time against its own slot: the jumped slots are counted as
skipped, never hidden as lateness, and never run late. Across a backward step
the held slot runs on time against the new clock. ``actual_period_ns`` and
``jitter_ns`` are realtime differences too, so across a step they show the
grid (the first run after it has jitter of about 0), not the wall time that
passed, which ``clock_stepped`` reports. A run in flight across a step keeps
its start's clock: its end is moved back by the step, so ``exec_ns`` is the
time it really took, and its lateness was fixed at its start.
"""

from __future__ import annotations

from collections.abc import Callable

from .._exceptions import ConfigurationError
from .._modes import DispatchMode
from ._timer import check_realtime_timerfd

__all__ = ["TIMEBASES", "WallClock", "resolve_timebase"]

TIMEBASES = ("monotonic", "realtime")


class WallClock:
    """``CLOCK_REALTIME`` as the scheduler reads it: its monotonic reference plus an offset
    re-measured only when a step is reported (see the module docstring)."""

    __slots__ = ("_mono", "_real", "offset_ns")

    def __init__(self, realtime_ns: Callable[[], int], monotonic_ns: Callable[[], int]) -> None:
        self._real, self._mono = realtime_ns, monotonic_ns
        self.offset_ns = self.measure()

    def measure(self) -> int:
        """The realtime clock minus the monotonic one now, from the tightest of 5 reads.

        ``real - mono_before`` is never below the true offset, and above it by at most
        the gap between the two reads.
        """
        real, mono = self._real, self._mono
        best_gap = best = None
        for _ in range(5):
            before = mono()
            now = real()
            gap = mono() - before
            if best_gap is None or gap < best_gap:
                best_gap, best = gap, now - before
        assert best is not None
        return best

    def now_ns(self) -> int:
        return self._mono() + self.offset_ns

    def monotonic_ns(self) -> int:
        return self._mono()

    def remeasure(self) -> int:
        """Take the offset afresh; returns the step (new offset minus old)."""
        offset = self.measure()
        step, self.offset_ns = offset - self.offset_ns, offset
        return step

    def __repr__(self) -> str:
        return f"<WallClock offset_ns={self.offset_ns}>"


def resolve_timebase(
    timebase: object,
    mode: DispatchMode,
    clock: object,
    telemetry_clock: object,
    timer: object,
) -> tuple[WallClock | None, object, object]:
    """Check ``timebase`` against the other options; ``(wall, clock, telemetry_clock)``.

    ``wall`` is ``None`` on the monotonic timebase (the clocks are passed through).
    Raises before anything is created; probes the kernel for a realtime timerfd
    with cancel-on-set unless a ``timer`` factory is given.
    """
    if not isinstance(timebase, str) or timebase not in TIMEBASES:
        raise ConfigurationError(
            f"`timebase` must be 'monotonic' or 'realtime' (got {timebase!r})"
            + ("; CLOCK_TAI has no timerfd on Linux" if timebase == "tai" else "")
        )
    if timebase == "monotonic":
        return None, clock, telemetry_clock
    if mode is DispatchMode.LEGACY:
        raise ConfigurationError(
            "`timebase` 'realtime' needs mode=DispatchMode.GRID: LEGACY re-arms a relative "
            f"timer and keeps no grid to anchor on CLOCK_REALTIME (got mode={mode.value!r})"
        )
    if clock is None:
        import time

        wall = WallClock(time.time_ns, time.monotonic_ns)
    else:
        real = getattr(clock, "now_ns", None)
        mono = getattr(clock, "monotonic_ns", None)
        if not (callable(real) and callable(mono)):
            raise ConfigurationError(
                "`clock` with timebase 'realtime' must have now_ns() (realtime) and "
                f"monotonic_ns() (its step-free reference), as gridtick.testing's (got {clock!r})"
            )
        wall = WallClock(real, mono)
    if timer is None:
        check_realtime_timerfd()
    return wall, wall, wall if telemetry_clock is None else telemetry_clock
