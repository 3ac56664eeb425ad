"""Pure statistics core: running slopes and the frozen stats values.

Theory of operation
-------------------
Everything here is integer nanoseconds and reads no clock, does no I/O and
never touches asyncio: the runner feeds values in, and freezes snapshots out.
The histograms the values go into are in ``_histogram``.

``LinearFit`` keeps ``n, Σx, Σy, Σxy, Σx²`` as exact Python ints, so the
least-squares slope is one correctly rounded int/int division, however many
points (10**7 cycles of nanosecond lateness lose nothing).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import accumulate

from ._histogram import Summary

__all__ = [
    "LatenessSplit",
    "LinearFit",
    "TaskStats",
    "WakeStats",
    "format_stats",
]


def _sum_squares(n: int) -> int:
    """0² + 1² + … + (n-1)²."""
    return (n - 1) * n * (2 * n - 1) // 6


class LinearFit:
    """Running least-squares slope of ``y`` over ``x``, exact integer accumulators."""

    __slots__ = ("_n", "_sx", "_sxx", "_sxy", "_sy")

    def __init__(self) -> None:
        self._n = 0
        self._sx = 0
        self._sy = 0
        self._sxy = 0
        self._sxx = 0

    def __repr__(self) -> str:
        return f"<LinearFit n={self._n} slope={self.slope()!r}>"

    def add(self, x: int, y: int) -> None:
        """Add the point ``(x, y)`` (ints)."""
        self._n += 1
        self._sx += x
        self._sy += y
        self._sxy += x * y
        self._sxx += x * x

    def add_run(self, x0: int, ys: Sequence[int], sum_ys: int | None = None) -> None:
        """Add the points ``(x0 + k, ys[k])``: one call for a run of consecutive ``x``.

        ``sum_ys``: ``sum(ys)``, if the caller has it already.
        """
        m = len(ys)
        if not m:
            return
        x1 = x0 + m  # exclusive
        self._n += m
        self._sx += (x0 + x1 - 1) * m // 2
        self._sxx += _sum_squares(x1) - _sum_squares(x0)
        sy = sum(ys) if sum_ys is None else sum_ys
        self._sy += sy
        # sum((x0 + k) * y_k) = x0*sum(y) + sum(k * y_k), and sum(k * y_k) is the sum of
        # the suffix sums less sum(y): additions in C instead of a multiply per point
        self._sxy += x0 * sy + sum(accumulate(reversed(ys))) - sy

    @property
    def count(self) -> int:
        """Number of points added."""
        return self._n

    def slope(self) -> float:
        """Least-squares ``dy/dx``; 0.0 with fewer than 2 distinct ``x``."""
        n, sx = self._n, self._sx
        den = n * self._sxx - sx * sx
        if den == 0:
            return 0.0
        return (n * self._sxy - sx * self._sy) / den

    def state(self) -> tuple[int, int, int, int, int]:
        """The accumulators ``(n, sx, sy, sxy, sxx)``: what ``from_state`` rebuilds."""
        return self._n, self._sx, self._sy, self._sxy, self._sxx

    @classmethod
    def from_state(cls, state: tuple[int, int, int, int, int]) -> LinearFit:
        """The fit of ``state()``."""
        fit = cls()
        fit._n, fit._sx, fit._sy, fit._sxy, fit._sxx = state
        return fit

    def reset(self) -> None:
        """Forget every point."""
        self._n = self._sx = self._sy = self._sxy = self._sxx = 0


@dataclass(frozen=True, slots=True)
class LatenessSplit:
    """Where a task's lateness came from, per run, averaged (SPEC §13; ``TaskStats``).

    Each run inherits the split of the master-timer tick of its slot: ``host`` (the
    tick's expiry to the selector's return: the kernel's wake latency), ``loop`` (the
    tick waited behind other callbacks of the event loop), and the rest of the run's
    lateness is ``dispatch`` (its place in the dispatch pass after the tasks before it,
    or a barrier it waited for). ``host + loop + dispatch`` is the run's lateness.
    Over every segment of the task; runs whose tick was not measured are left out.
    """

    cycles: int
    """Runs split (count)."""
    host_mean_ns: int
    """Mean host part, ns."""
    loop_mean_ns: int
    """Mean loop part, ns."""
    dispatch_mean_ns: int
    """Mean dispatch part (lateness minus host and loop), ns."""
    host_max_ns: int
    """Largest host part of a run, ns."""
    loop_max_ns: int
    """Largest loop part of a run, ns."""

    @property
    def dominant(self) -> str | None:
        """``"host"``, ``"loop"`` or ``"dispatch"``: the largest mean part (``None``: no run)."""
        if not self.cycles:
            return None
        parts = {
            "host": self.host_mean_ns,
            "loop": self.loop_mean_ns,
            "dispatch": self.dispatch_mean_ns,
        }
        return max(parts, key=parts.__getitem__)

    def to_dict(self) -> dict[str, int]:
        """The fields as a plain ``{name: int}`` dict (JSON-serialisable)."""
        return {
            "cycles": self.cycles,
            "host_mean_ns": self.host_mean_ns,
            "loop_mean_ns": self.loop_mean_ns,
            "dispatch_mean_ns": self.dispatch_mean_ns,
            "host_max_ns": self.host_max_ns,
            "loop_max_ns": self.loop_max_ns,
        }


@dataclass(frozen=True, slots=True)
class TaskStats:
    """Frozen timing statistics of one task (see SPEC §4-§5 for the definitions)."""

    name: str
    """The task's name."""
    period_ns: int
    """Declared period, ns; 0 for an event task."""
    cycles: int
    """Scans run (count), faulted scans included."""
    skipped_slots: int
    """Grid slots abandoned by skip-realigns (count)."""
    overruns: int
    """Scans whose execution time exceeded the period, or the task's budget (count)."""
    faults: int
    """Scans whose body raised (count)."""
    lateness: Summary
    """Start minus grid point, ns, signed (positive = late)."""
    jitter: Summary
    """``|actual period - declared period|``, ns (from the second scan on)."""
    exec_time: Summary
    """Body execution time (end - start), ns."""
    drift_ns_per_cycle: float
    """Least-squares slope of lateness over cycle index, ns per cycle (0.0 if < 2 cycles)."""
    last_lateness_ns: int | None
    """Lateness of the latest scan, ns; ``None`` before the first."""
    fault_state: str = "ok"
    """``"ok"``, ``"faulted"`` (its fault handler runs in its place) or ``"disabled"``."""
    consecutive_faults: int = 0
    """Faults of the task's own body since its last clean run (count)."""
    paused_slots: int = 0
    """Grid slots missed while the task was paused (count; never in ``skipped_slots``)."""
    segment: int = 0
    """The task's lattice: 0 for its first, +1 per ``reschedule`` (lateness, jitter and
    drift are of the current segment; the counts are cumulative)."""
    paused: bool = False
    """Whether the task is paused now."""
    drift_ci_ns_per_cycle: float | None = None
    """Half-width of a 95 % interval around ``drift_ns_per_cycle``, ns per cycle, from a
    robust fit one stall cannot tilt (``gridtick._record._drift``); ``None`` below 20 cycles."""
    lateness_split: LatenessSplit | None = None
    """Its lateness split into host, loop and dispatch parts; ``None`` where the wakes are
    not measured (uvloop, LEGACY, an injected clock without a probe) and for event tasks."""
    owner: bool | None = None
    """A ``placement="one"`` task: whether this replica holds it now; ``None`` for others."""
    standby_slots: int = 0
    """A "one" task's slots another replica owned (count; not in ``skipped_slots``)."""
    handover_slots: int = 0
    """A "one" task's slots no replica ran while its ownership moved to this replica, as
    this replica counted them (count; exact after a clean release)."""

    def to_dict(self) -> dict[str, object]:
        """Nested plain dicts of ints, floats, str and None (JSON-serialisable)."""
        return {
            "name": self.name,
            "period_ns": self.period_ns,
            "cycles": self.cycles,
            "skipped_slots": self.skipped_slots,
            "overruns": self.overruns,
            "faults": self.faults,
            "lateness": self.lateness.to_dict(),
            "jitter": self.jitter.to_dict(),
            "exec_time": self.exec_time.to_dict(),
            "drift_ns_per_cycle": self.drift_ns_per_cycle,
            "drift_ci_ns_per_cycle": self.drift_ci_ns_per_cycle,
            "last_lateness_ns": self.last_lateness_ns,
            "fault_state": self.fault_state,
            "consecutive_faults": self.consecutive_faults,
            "paused_slots": self.paused_slots,
            "segment": self.segment,
            "paused": self.paused,
            "lateness_split": (
                None if self.lateness_split is None else self.lateness_split.to_dict()
            ),
            "owner": self.owner,
            "standby_slots": self.standby_slots,
            "handover_slots": self.handover_slots,
        }


@dataclass(frozen=True, slots=True)
class WakeStats:
    """Frozen statistics of the master timer's wakes (``Scheduler.wake_stats()``).

    A wake's lateness is ``now - expiry`` of the latest tick it drained; where the
    split is available (the standard asyncio loop) it is the sum of ``host``
    (expiry to the selector's return: the kernel's wake latency) and ``loop``
    (the time the tick waited behind other callbacks of the event loop).
    """

    wakes: int
    """Master-timer wakes measured (count)."""
    lateness: Summary
    """Wake lateness, ns: ``now - expiry`` at the wake."""
    host: Summary | None
    """Its part owed to the host, ns; ``None`` where the split is not available."""
    loop: Summary | None
    """Its part owed to the event loop's other callbacks, ns; ``None`` likewise."""
    congested_wakes: int
    """Wakes whose loop part dominated (above the host part and the threshold) (count)."""
    split: bool
    """Whether the host/loop split is measured on this loop (asyncio: yes, uvloop: no)."""
    lead_ns: int | None = None
    """The precision wake's lead now, ns (``None``: no lead). With a lead, ``lateness``
    is taken after the spin and ``host``/``loop`` split the timer's own lateness
    against its armed time (grid point - lead)."""
    spin: Summary | None = None
    """Time spun per wake to reach the grid point, ns (``None``: no lead)."""
    preempted_spins: int = 0
    """Spins in which two consecutive clock reads were > 20 µs apart (count)."""
    late_wakes: int = 0
    """Wakes that arrived after the grid point despite the lead (count)."""
    early_starts: int = 0
    """Runs whose start lies before their nominal time, over every task (count; 0)."""
    stalls: int = 0
    """Wakes that found merged ticks, or came later than ``stall_threshold`` (count):
    the ``loop_stalled`` events, throttled in the log, all counted here."""
    host_stalls: int | None = None
    """Of those, the ones the host owed: at least half of the wake's lateness was its
    host part (the process slept through the expiry: a vCPU or CPU given to another,
    a deep idle state), the rest the loop's (callbacks or blocking code ran through
    it) (count; ``None`` where the split is not measured)."""

    def to_dict(self) -> dict[str, object]:
        """Nested plain dicts (JSON-serialisable)."""
        return {
            "wakes": self.wakes,
            "lateness": self.lateness.to_dict(),
            "host": None if self.host is None else self.host.to_dict(),
            "loop": None if self.loop is None else self.loop.to_dict(),
            "congested_wakes": self.congested_wakes,
            "split": self.split,
            "lead_ns": self.lead_ns,
            "spin": None if self.spin is None else self.spin.to_dict(),
            "preempted_spins": self.preempted_spins,
            "late_wakes": self.late_wakes,
            "early_starts": self.early_starts,
            "stalls": self.stalls,
            "host_stalls": self.host_stalls,
        }


def format_stats(stats: Mapping[str, TaskStats]) -> str:
    """A plain-text table of ``sched.stats()``: one row per task, lateness in µs.

    Columns: cycles, skipped slots, faults, lateness p50/p99/p99.9/max, drift in
    ns per cycle with the half-width of its 95 % interval (``—`` below 20 cycles) and
    the p99 execution time.
    """
    width = max([4, *(len(name) for name in stats)])
    header = (
        f"{'task':<{width}} {'cycles':>8} {'skipped':>7} {'faults':>6} {'p50 µs':>8} "
        f"{'p99 µs':>8} {'p99.9 µs':>9} {'max µs':>9} {'drift ns/cyc':>12} {'± 95 %':>10} "
        f"{'exec p99 µs':>11}"
    )
    lines = [header, "-" * len(header)]
    for name, s in stats.items():
        late = s.lateness
        ci = "—" if s.drift_ci_ns_per_cycle is None else f"{s.drift_ci_ns_per_cycle:.3f}"
        lines.append(
            f"{name:<{width}} {s.cycles:>8} {s.skipped_slots:>7} {s.faults:>6} "
            f"{late.p50_ns / 1e3:>8.1f} {late.p99_ns / 1e3:>8.1f} {late.p999_ns / 1e3:>9.1f} "
            f"{late.max_ns / 1e3:>9.1f} {s.drift_ns_per_cycle:>12.3f} {ci:>10} "
            f"{s.exec_time.p99_ns / 1e3:>11.1f}"
        )
    return "\n".join(lines)
