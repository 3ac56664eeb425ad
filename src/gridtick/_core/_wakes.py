"""The master timer's wakes, accounted: lateness, its host and loop parts, stalls, congestion.

One object per scheduler owns every figure about its wakes and the one implementation
that records them. The dispatch pass hands it a wake after the wake's runs started (off
the wake-to-start path): ``split`` where the selector is probed (see ``_congestion``),
``late_only`` for a precision wake without a probe, ``stalled`` for a wake that found
merged ticks or came later than the stall threshold. The buffers are folded into the
histograms off the hot path (``fold``, a piece at a time from the background fold once
``FOLD_AT`` wakes are waiting), and ``stats`` is what ``Scheduler.wake_stats`` reports.

A plain wake and a precision wake are the same record with different reference
instants: a plain wake is split against the tick's expiry and is late by ``now -
expiry``; a precision wake is split against its armed time (``lead`` before the tick),
its loop part is what remains of the timer's own lateness, and what the tasks see is
``now - tick`` after the spin.
"""

from __future__ import annotations

from .._record._histogram import Histogram
from .._record._log import EventLog
from .._wake._congestion import SelectProbe, WakeJournal, split_wake

__all__ = ["FOLD_AT", "WakeAccount"]

FOLD_AT = 256
"""Wakes (or spins) buffered before the wake asks for a background fold."""


class WakeAccount:
    """The wakes' figures and their recording (see the module docstring)."""

    def __init__(self, events: EventLog, stall_ns: int, congestion_ns: int) -> None:
        self.events = events
        self.stall_ns = stall_ns  # 0: a stall is only a wake that found merged ticks
        self.congestion_ns = congestion_ns  # 0 until the start sets the default
        self.probe: SelectProbe | None = None  # the selector's stamps, where measured
        self.journal = WakeJournal()  # every tick's split, for the tasks' runs
        self.late: list[int] = []
        self.host: list[int] = []
        self.loop: list[int] = []  # with a lead: measured against the armed time
        self.hists = (Histogram(), Histogram(), Histogram())  # lateness, host, loop
        self.congested = 0
        self.stalls = 0  # wakes that found merged ticks (or came past the threshold)
        self.host_stalls = 0  # of them, those whose wake was mostly the host's

    def split(
        self,
        probe: SelectProbe,
        late: int,
        armed: int,
        late_armed: int,
        tick: int,
        expirations: int,
        now: int,
        base: int,
    ) -> bool:
        """Record a probed wake; whether enough are buffered to ask for a fold.

        ``late`` is what the tasks see (``now - tick``), ``armed`` the timer's expiry
        (the tick itself without a lead) and ``late_armed`` the timer's own lateness
        against it: its host part is split from the selector's stamps, the rest is the
        loop's. Each tick the wake drained goes into the journal with its own split.
        """
        host = split_wake(late_armed, armed, probe.call_ns, probe.return_ns)
        loop = late_armed - host
        self.late.append(late)
        self.host.append(host)
        self.loop.append(loop)
        if expirations == 1:  # the tick, for its tasks' runs (see _congestion)
            self.journal.add(tick, host, loop)
        else:  # a wake that drained merged ticks: each split against its own expiry
            journal = self.journal
            for k in range(expirations):
                expiry = tick + k * base
                host_k = split_wake(now - expiry, expiry, probe.call_ns, probe.return_ns)
                journal.add(expiry, host_k, now - expiry - host_k)
        if loop > host and loop >= self.congestion_ns:
            self.congested += 1
            self.events.loop_congested(loop, host, self.congested)
        return len(self.late) >= FOLD_AT

    def late_only(self, late: int) -> None:
        """Record a wake whose parts are not measured (a precision wake without a probe)."""
        self.late.append(late)

    def stalled(self, first: int, expirations: int, now: int, armed_early_ns: int = 0) -> None:
        """Count and log a stalled wake, and say whose it was where the split is measured.

        The first tick of this wake was due at ``first``; the wake came ``now - first``
        after it. Its host part is the timer's expiry (``armed_early_ns`` before the
        tick with a precision wake) to the selector's return, as for any wake (see
        ``_congestion``); the stall is the host's when that part is at least half of it
        (the process slept through the expiry), else the loop's (it was busy).
        """
        blocked = now - first
        self.stalls += 1
        probe = self.probe
        parts = None
        if probe is not None and blocked >= 0:
            expiry = first - armed_early_ns
            host = split_wake(now - expiry, expiry, probe.call_ns, probe.return_ns)
            parts = (host, now - expiry - host)
            if host >= parts[1]:
                self.host_stalls += 1
        self.events.loop_stalled(blocked, expirations - 1, self.stalls, parts)

    def fold(self, limit: int | None = None) -> None:
        """Move the buffered wakes into their histograms (the oldest ``limit`` of them)."""
        late, host, loop = self.late, self.host, self.loop
        if not late:
            return
        if limit is None or len(late) <= limit:
            self.late, self.host, self.loop = [], [], []
        else:  # host and loop are as long as late, or empty (not measured): one cut
            late, self.late = late[:limit], late[limit:]
            host, self.host = host[:limit], host[limit:]
            loop, self.loop = loop[:limit], loop[limit:]
        lateness, host_hist, loop_hist = self.hists
        lateness.record_many(late)
        if host:
            host_hist.record_many(host)
            loop_hist.record_many(loop)

    def measured(self) -> bool:
        """Whether wakes are (or were, before the stop removed the probe) split."""
        return self.probe is not None or bool(self.host) or self.hists[1].count > 0

    def measured_host_stalls(self) -> int | None:
        """The stalls the host owed, or ``None`` where wakes are not split."""
        return self.host_stalls if self.measured() else None
