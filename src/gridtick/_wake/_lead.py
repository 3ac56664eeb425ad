"""Precision wake: arm the master timer early, then spin on the clock to the grid point.

The bare timerfd wake is late by the host's wake latency (idle-state exit, the
scheduler, a vCPU's own wake-up): tens to hundreds of µs on a VM. With a
``lead`` the master timer is armed that much **before** each grid point. The
wake chooses the phases of the point and the first one that starts sets itself
up (what is due, its barrier, the current task), then busy-waits on the
scheduling clock until the point itself (``_spin_to``, in ``_start_phase``),
and its first run starts right after: the set-up's few µs are spent before the
point, not after it. A wake in which no phase starts does not spin. Only pure
spinning works (measured: a
``sched_yield`` or a short sleep inside the spin goes back through the same
slow wake path); what is left of the tail is the vCPU being preempted while it
spins, counted as ``preempted_spins`` (a gap above 20 µs between two
consecutive clock reads).

Invariants:

* at most one spin per wake, however many groups there are, and never past the
  grid point: the first run starts at ``now >= point`` and every phase is chosen
  for the point, so the grid (which only hands out slots whose time has come)
  can never start a run early; ``early_starts``
  counts runs whose telemetry start still lies before their nominal time
  (a clock that is not monotonic, or a bug), measured off the hot path;
* the grid itself does not know about the lead: slot times, lateness and the
  base period are unchanged, only the armed expiries are ``point - lead``;
* ``lead="auto"`` learns from the lateness of the timer's own wakes against
  their armed time: a quantile tracker in the log domain (grow by 1/8 after a
  wake later than the estimate, shrink by 1/1592 otherwise, whose equilibrium
  is the 99.5th percentile), plus a margin, clamped to ``[20 µs, base / 2]``.
  It re-arms the timer (after the pass, off the wake-to-start path) only when
  the lead moved by more than 1/16, so a steady lead costs no syscall.

Without a lead none of this runs: the scheduler binds the plain wake callback.
"""

from __future__ import annotations

import datetime
import numbers
from collections.abc import Callable

from .._exceptions import ConfigurationError
from .._record._histogram import Histogram
from .._units import exact_ns, to_ns

__all__ = [
    "LEAD_MIN_NS",
    "PREEMPT_GAP_NS",
    "LeadState",
    "parse_lead",
    "spin_until",
]

LEAD_MIN_NS = 20_000
"""The smallest lead ``"auto"`` takes, ns."""
PREEMPT_GAP_NS = 20_000
"""A gap between two clock reads of a spin above this counts as a preemption, ns."""
AUTO_START_NS = 150_000
"""The auto tracker's first estimate, ns (clamped to the base period): a VM's p99.5."""
AUTO_MARGIN_NS = 10_000
"""Added to the tracked quantile, ns."""
_GROW_SHIFT = 3  # q += q / 8 after a wake later than q
_SHRINK_DIV = 1592  # q -= q / 1592 otherwise: equilibrium P(late > q) = 0.5 %


def parse_lead(lead: object, lead_ns: object) -> int | str | None:
    """``lead=`` / ``lead_ns=`` as ``None``, ``"auto"`` or a positive int of ns.

    ``lead`` takes what every duration of the library takes (seconds, a ``timedelta``,
    text with a unit such as ``"150us"``) or ``"auto"``; ``lead_ns`` an exact int.
    """
    if lead is not None and lead_ns is not None:
        raise ConfigurationError("give at most one of `lead` and `lead_ns` (both were given)")
    if lead_ns is not None:
        return exact_ns(lead_ns, "lead_ns", allow_zero=False)
    if lead is None or lead == "auto":
        return lead
    if isinstance(lead, (str, datetime.timedelta, numbers.Real)) and not isinstance(lead, bool):
        return to_ns(lead, "lead")
    raise ConfigurationError(
        f'`lead` must be None, "auto", seconds, a timedelta or text with a unit such as '
        f'"150us" (got {lead!r})'
    )


def spin_until(now_ns: Callable[[], int], target_ns: int, now: int) -> tuple[int, int]:
    """Read ``now_ns`` until it reaches ``target_ns``; ``(now, preempted gaps)``."""
    preempted = 0
    previous = now
    while now < target_ns:
        now = now_ns()
        if now - previous > PREEMPT_GAP_NS:
            preempted += 1
        previous = now
    return now, preempted


class LeadState:
    """One scheduler's lead: fixed or learnt, and what the spins cost."""

    __slots__ = (
        "armed_ns",
        "auto",
        "base_ns",
        "fixed_ns",
        "late_wakes",
        "lead_ns",
        "preempted",
        "q_ns",
        "spin",
        "spins",
    )

    def __init__(self, setting: int | str) -> None:
        self.auto = setting == "auto"
        self.fixed_ns = 0 if self.auto else int(setting)
        self.q_ns = AUTO_START_NS
        self.base_ns = 0
        self.lead_ns = self.fixed_ns  # what it should be now
        self.armed_ns = 0  # what the timer is armed with
        self.spins: list[int] = []  # spin ns per wake, folded off the hot path
        self.spin = Histogram()
        self.preempted = 0  # spins with a gap > PREEMPT_GAP_NS
        self.late_wakes = 0  # wakes that came after the grid point despite the lead

    def for_base(self, base_ns: int) -> int:
        """The lead to arm with for ``base_ns`` (0: no grid, no lead)."""
        self.base_ns = base_ns
        if not base_ns:
            self.lead_ns = 0
        elif self.auto:
            self.lead_ns = self._clamped()
        else:
            self.lead_ns = self.fixed_ns
        return self.lead_ns

    def _clamped(self) -> int:
        half = self.base_ns // 2
        return max(min(self.q_ns + AUTO_MARGIN_NS, half), min(LEAD_MIN_NS, half))

    def learn(self, late_ns: int) -> bool:
        """One wake ``late_ns`` after its armed time; whether the timer should be re-armed.

        A wake later than half the base period is not learnt from: no lead could have
        caught it (the loop was blocked, or the vCPU was not running), and chasing it
        would only spin away half of every period.
        """
        q = self.q_ns
        high = self.base_ns // 2
        if late_ns > high:
            return False
        if late_ns > q:
            q += q >> _GROW_SHIFT
        else:
            q -= q // _SHRINK_DIV
        self.q_ns = q = max(min(q, high), LEAD_MIN_NS - AUTO_MARGIN_NS)
        lead = self._clamped()
        self.lead_ns = lead
        armed = self.armed_ns
        return abs(lead - armed) > (armed >> 4)

    def spun(self, spin_ns: int, preempted: int, late: bool) -> None:
        """One precision wake's spin: its length, whether it was preempted, whether the
        wake came after the grid point despite the lead."""
        self.spins.append(spin_ns)
        if preempted:
            self.preempted += 1
        if late:
            self.late_wakes += 1

    def fields(self) -> dict[str, int]:
        """The lead's figures for ``scheduler_stopped`` and ``cycle_window``."""
        self.fold()
        spin = self.spin.summary()
        return {
            "lead_ns": self.lead_ns,
            "spin_mean_ns": spin.mean_ns,
            "spin_p99_ns": spin.p99_ns,
            "preempted_spins": self.preempted,
            "late_wakes": self.late_wakes,
        }

    def fold(self, limit: int | None = None) -> None:
        """Move the buffered spins into their histogram (the oldest ``limit`` of them)."""
        spins = self.spins
        if spins:
            if limit is None or len(spins) <= limit:
                self.spins = []
            else:
                spins, self.spins = spins[:limit], spins[limit:]
            self.spin.record_many(spins)
