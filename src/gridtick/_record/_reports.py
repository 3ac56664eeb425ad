"""What a task's telemetry reports: its ``TaskStats``, its ``cycle_window`` summaries
and its lateness split.

``TaskTelemetry`` (``_telemetry``) accounts the runs; this is the read side, kept apart
from that hot path. Every report folds what is buffered first, so it is exact up to the
last run.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol

from ._drift import MedianBlocks, drift_ci
from ._histogram import Histogram, encode_buckets
from ._stats import LatenessSplit, LinearFit, TaskStats

if TYPE_CHECKING:
    from .._wake._congestion import WakeJournal

__all__ = ["Account", "TelemetryReports", "account_stats"]


class Account(Protocol):
    """What ``TaskStats`` is made of: a task's telemetry, folded, or a copy of it (a
    Worker's statistics stream keeps one in the parent, ``_worker._stream``)."""

    __slots__ = ()

    name: str
    period_ns: int
    segment: int
    cycles: int
    skipped: int
    overruns: int
    faults: int
    paused: int
    last_lateness: int | None
    lateness: Histogram
    jitter: Histogram
    exec_time: Histogram
    fit: LinearFit
    blocks: MedianBlocks
    split: list[int]


class TelemetryReports(Account):
    """The reports of ``TaskTelemetry``, which keeps the account they read."""

    # The window's state (since the last ``cycle_window``) is this side's own.
    __slots__ = (
        "w_base",
        "w_cycles",
        "w_faults",
        "w_first_index",
        "w_first_slot",
        "w_max",
        "w_min",
        "w_overruns",
        "w_paused",
        "w_skipped",
        "w_split",
        "w_sum",
    )

    w_base: dict[int, int]
    w_cycles: int
    w_faults: int
    w_first_index: int
    w_first_slot: int
    w_max: int
    w_min: int | None
    w_overruns: int
    w_paused: int
    w_skipped: int
    w_split: list[int]
    w_sum: int

    if TYPE_CHECKING:  # the rest of the account, kept by TaskTelemetry
        journal: WakeJournal | None
        window_hook: Callable[..., dict[str, Any] | None] | None
        split: list[int]
        _starts: list[int]
        _sp_nom: list[int]

        @property
        def slot(self) -> int: ...
        def fold(self) -> None: ...
        def _replay(self) -> None: ...
        def _split(self) -> None: ...
        def _fill_lateness(self) -> None: ...

    def take_window(self, start_ns: int, end_ns: int) -> dict[str, Any] | None:
        """The ``cycle_window`` fields since the last call, and reset; ``None`` if empty
        (a "one" task's replica fields added by its ``window_hook``).

        ``lateness_hist`` is the window's lateness histogram (``encode_buckets``), for
        windows with runs: the audit adds them up to the run's exact percentiles.
        """
        window = self._take_window(start_ns, end_ns)
        hook = self.window_hook
        return window if hook is None else hook(window, start_ns, end_ns)

    def _take_window(
        self, start_ns: int, end_ns: int
    ) -> dict[str, int | float | list[int] | None] | None:
        # A window needs its lateness only: the other series wait for the background.
        if self._starts:
            self._replay()
        if self._sp_nom:
            self._split()
        self._fill_lateness()
        window: dict[str, int | float | list[int] | None]
        if not self.w_cycles:
            if not self.w_skipped and not self.w_paused:
                return None
            # no run since the last window, only the final account of skipped slots
            window = {
                "period_ns": self.period_ns,
                "cycles": 0,
                "first_index": self.cycles,
                "last_index": self.cycles - 1,
                "first_slot": self.slot - self.w_skipped - self.w_paused + 1,
                "last_slot": self.slot,
                "skipped": self.w_skipped,
                "paused": self.w_paused,
                "segment": self.segment,
                "overruns": 0,
                "faults": 0,
                "lateness_min_ns": 0,
                "lateness_mean_ns": 0,
                "lateness_max_ns": 0,
                "lateness_p99_ns": 0,
                **self._drift(),
                "window_start_ns": start_ns,
                "window_end_ns": end_ns,
            }
            self.w_skipped = self.w_paused = 0
            return window
        lateness = self.lateness
        buckets = lateness.counts_since(self.w_base)
        p99 = lateness.percentile_since(self.w_base, 99, buckets)
        self.w_base = lateness.counts()
        low, high = self.w_min or 0, self.w_max  # w_min is set: the runs were folded
        window = {
            "period_ns": self.period_ns,
            "cycles": self.w_cycles,
            "first_index": self.w_first_index,
            "last_index": self.cycles - 1,
            "first_slot": self.w_first_slot,
            "last_slot": self.slot,
            "skipped": self.w_skipped,
            "paused": self.w_paused,
            "segment": self.segment,
            "overruns": self.w_overruns,
            "faults": self.w_faults,
            "lateness_min_ns": low,
            "lateness_mean_ns": self.w_sum // self.w_cycles,
            "lateness_max_ns": high,
            "lateness_p99_ns": min(max(p99, low), high),
            # the window's lateness histogram: the audit merges them exactly
            "lateness_hist": encode_buckets(buckets),
            **self._drift(),
            **self._window_split(),
            "window_start_ns": start_ns,
            "window_end_ns": end_ns,
        }
        self.w_min, self.w_sum = None, 0
        self.w_cycles = self.w_skipped = self.w_overruns = self.w_faults = self.w_paused = 0
        return window

    def _window_split(self) -> dict[str, int]:
        """The window's lateness split fields (none if not measured), and reset."""
        if self.journal is None or not self.period_ns:
            return {}
        runs, total, host, loop = self.w_split
        self.w_split = [0, 0, 0, 0]
        return {
            "split_cycles": runs,
            "lateness_host_mean_ns": _mean(host, runs),
            "lateness_loop_mean_ns": _mean(loop, runs),
            "lateness_dispatch_mean_ns": _mean(total - host - loop, runs),
        }

    def _drift(self) -> dict[str, float | None]:
        """The segment's drift fields: the least-squares slope and its interval's half-width."""
        slope = self.fit.slope()
        return {"drift_ns_per_cycle": slope, "drift_ci_ns_per_cycle": drift_ci(slope, self.blocks)}

    def stats(
        self,
        fault_state: str = "ok",
        consecutive_faults: int = 0,
        *,
        paused_slots: int = 0,
        paused: bool = False,
    ) -> TaskStats:
        """A frozen snapshot of everything recorded so far.

        ``paused_slots``: paused slots not accounted here yet (a pause in progress).
        """
        self.fold()
        return account_stats(
            self,
            self.journal is not None,
            fault_state,
            consecutive_faults,
            paused_slots=paused_slots,
            paused=paused,
        )


def account_stats(
    account: Account,
    split_measured: bool,
    fault_state: str = "ok",
    consecutive_faults: int = 0,
    *,
    paused_slots: int = 0,
    paused: bool = False,
) -> TaskStats:
    """The ``TaskStats`` of a folded account (``split_measured``: its wakes were split)."""
    slope = account.fit.slope()
    return TaskStats(
        name=account.name,
        period_ns=account.period_ns,
        cycles=account.cycles,
        skipped_slots=account.skipped,
        overruns=account.overruns,
        faults=account.faults,
        lateness=account.lateness.summary(),
        jitter=account.jitter.summary(),
        exec_time=account.exec_time.summary(),
        drift_ns_per_cycle=slope,
        drift_ci_ns_per_cycle=drift_ci(slope, account.blocks),
        last_lateness_ns=account.last_lateness,
        fault_state=fault_state,
        consecutive_faults=consecutive_faults,
        paused_slots=account.paused + paused_slots,
        segment=account.segment,
        paused=paused,
        lateness_split=_split_of(account.split, split_measured and bool(account.period_ns)),
    )


def _split_of(split: list[int], measured: bool) -> LatenessSplit | None:
    if not measured:
        return None
    runs, total, host, loop, host_max, loop_max = split
    if not runs:
        return LatenessSplit(0, 0, 0, 0, 0, 0)
    return LatenessSplit(
        cycles=runs,
        host_mean_ns=_mean(host, runs),
        loop_mean_ns=_mean(loop, runs),
        dispatch_mean_ns=_mean(total - host - loop, runs),
        host_max_ns=host_max,
        loop_max_ns=loop_max,
    )


def _mean(total: int, n: int) -> int:
    """``total / n`` rounded half up to an int; 0 for ``n == 0``."""
    return (2 * total + n) // (2 * n) if n else 0
