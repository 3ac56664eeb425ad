"""Precision wake (``lead=``): armed early, spun to the grid point, never early (virtual time)."""

from __future__ import annotations

import asyncio
import datetime
from collections.abc import Callable, Iterator

import pytest
from structlog.testing import capture_logs

import gridtick
from gridtick import ConfigurationError, DispatchMode
from gridtick._wake._lead import LEAD_MIN_NS, LeadState, spin_until
from gridtick.testing import VirtualClock, VirtualTime
from helpers import loop_factories

P = 1_000_000  # 1 ms


def _noop() -> None:
    pass


async def _run(vt: VirtualTime, cycles: int, **options: object) -> gridtick.Scheduler:
    sched = vt.scheduler(log_window=None, **options)
    sched.add_cyclic(_noop, period_ns=P, name="t")
    await vt.run(sched, cycles * P)
    return sched


@pytest.mark.asyncio
async def test_fixed_lead_starts_on_the_point() -> None:
    """Wakes 30 µs late against a 100 µs lead: every run starts at its grid point exactly."""
    vt = VirtualTime(wake_latency_ns=30_000)
    sched = await _run(vt, 50, lead="100us")
    stats, wake = sched.stats()["t"], sched.wake_stats()
    assert stats.cycles == 50 and stats.skipped_slots == 0
    assert stats.lateness.max_ns == 0 and stats.lateness.min_ns == 0
    assert wake.lead_ns == 100_000
    assert wake.spin is not None and wake.spin.count == 50 and wake.spin.mean_ns == 70_000
    assert (wake.early_starts, wake.late_wakes, wake.preempted_spins) == (0, 0, 0)
    first, interval = vt.timers[0].armings[0]
    assert sched.epoch_ns is not None and first == sched.epoch_ns + P - 100_000
    assert interval == P


@pytest.mark.asyncio
async def test_without_lead_the_wake_latency_shows() -> None:
    """The same wakes without a lead: every run is the wake latency late, no spin figures."""
    vt = VirtualTime(wake_latency_ns=30_000)
    sched = await _run(vt, 50)
    stats, wake = sched.stats()["t"], sched.wake_stats()
    assert stats.lateness.min_ns == stats.lateness.max_ns == 30_000
    assert wake.lead_ns is None and wake.spin is None and wake.early_starts == 0


@pytest.mark.asyncio
async def test_wake_later_than_the_lead_is_late_by_the_rest() -> None:
    """A wake 150 µs after a 100 µs-early arming: 50 µs late, no spin, counted as a late wake."""
    vt = VirtualTime(wake_latency_ns=150_000)
    sched = await _run(vt, 20, lead_ns=100_000)
    stats, wake = sched.stats()["t"], sched.wake_stats()
    assert stats.lateness.min_ns == stats.lateness.max_ns == 50_000
    assert wake.spin is not None and wake.spin.max_ns == 0
    assert wake.late_wakes == 20 and wake.early_starts == 0


@pytest.mark.asyncio
async def test_one_spin_per_wake_whatever_the_groups() -> None:
    """Three groups due on the same point: one spin per wake, every group on time."""
    vt = VirtualTime(wake_latency_ns=10_000)
    sched = vt.scheduler(log_window=None, lead=datetime.timedelta(microseconds=80))
    assert gridtick.Scheduler(lead=0.00008).wake_stats().lead_ns == 80_000  # seconds too
    for g in "abc":
        sched.add_cyclic(_noop, period_ns=P, name=g, group=g)
    await vt.run(sched, 30 * P)
    wake = sched.wake_stats()
    assert wake.spin is not None and wake.spin.count == 30 and wake.spin.mean_ns == 70_000
    assert all(s.lateness.max_ns == 0 and s.cycles == 30 for s in sched.stats().values())


@pytest.mark.asyncio
async def test_a_wake_with_nothing_due_does_not_spin() -> None:
    """Tasks of 2 and 3 ms (base 1 ms): the spin runs in the phase that starts, so the
    ticks at 1, 5, 7 and 11 ms, where nothing is due, spin 0; the others 70 µs each."""
    vt = VirtualTime(wake_latency_ns=30_000)
    sched = vt.scheduler(log_window=None, lead="100us")
    starts: list[tuple[str, int]] = []
    for name, k in (("a", 2), ("b", 3)):
        sched.add_cyclic(
            lambda name=name: starts.append((name, vt.clock.now_ns())), period_ns=k * P, name=name
        )
    await vt.run(sched, 12 * P)
    epoch, wake = sched.epoch_ns, sched.wake_stats()
    assert epoch is not None and wake.spin is not None
    assert [(n, (t - epoch) // P) for n, t in starts] == [
        ("a", 2), ("b", 3), ("a", 4), ("a", 6), ("b", 6), ("a", 8),
        ("b", 9), ("a", 10), ("a", 12), ("b", 12),
    ]  # fmt: skip
    assert all((t - epoch) % P == 0 for _, t in starts)  # on the point, never before
    assert wake.spin.count == 12 and wake.spin.min_ns == 0 and wake.spin.max_ns == 70_000
    assert wake.spin.mean_ns == round(8 * 70_000 / 12)
    assert wake.early_starts == 0


@pytest.mark.asyncio
@pytest.mark.parametrize("probed", [True, False])
async def test_a_wake_with_nothing_due_is_not_early_in_the_wake_lateness(probed: bool) -> None:
    """With a probe (asyncio) or without (as on uvloop), a wake that did not spin
    counts 0 lateness, not the lead it woke ahead of a point where nothing ran."""
    vt = VirtualTime(wake_latency_ns=30_000)
    sched = vt.scheduler(log_window=None, lead="100us")
    sched.add_cyclic(_noop, period_ns=2 * P, name="a")
    sched.add_cyclic(_noop, period_ns=3 * P, name="b")
    await sched.__aenter__()
    if not probed:
        sched._wakes.probe = None
    assert sched.epoch_ns is not None
    await vt.advance_to(sched.epoch_ns + 12 * P)
    await sched.__aexit__(None, None, None)
    wake = sched.wake_stats()
    assert wake.wakes == 12 and wake.lateness.min_ns == 0 and wake.lateness.max_ns == 0
    assert wake.early_starts == 0


@pytest.mark.asyncio
async def test_the_spin_runs_in_the_first_group_that_starts() -> None:
    """A first group still busy from the last wake (its barrier open): the next group's
    phase spins, once, and starts on the point."""
    vt = VirtualTime(wake_latency_ns=20_000)
    sched = vt.scheduler(log_window=None, lead="100us")

    async def slow() -> None:
        await vt.sleep(P + P // 2)  # open across the next wake

    sched.add_cyclic(slow, period_ns=P, name="slow", group="slow")
    sched.add_cyclic(_noop, period_ns=P, name="fast", group="fast")
    await vt.run(sched, 20 * P)
    stats, wake = sched.stats(), sched.wake_stats()
    assert stats["fast"].cycles == 20 and stats["fast"].lateness.max_ns == 0
    assert stats["slow"].skipped_slots > 0  # its barrier held it over every other slot
    assert wake.spin is not None and wake.spin.count == 20 and wake.spin.min_ns == 80_000
    assert wake.early_starts == 0


@pytest.mark.asyncio
async def test_auto_lead_shrinks_then_grows_fast() -> None:
    """auto: 2 000 quiet wakes shrink the lead; a few late ones grow it back beyond them."""
    late = {"ns": 5_000}
    vt = VirtualTime(wake_latency_ns=lambda _expiry: late["ns"])
    sched = vt.scheduler(log_window=None, lead="auto")
    sched.add_cyclic(_noop, period_ns=P, name="t")
    run = asyncio.get_running_loop().create_task(sched.run())
    await vt.advance(2_000 * P)
    quiet = sched.wake_stats().lead_ns
    assert quiet is not None and LEAD_MIN_NS <= quiet < 60_000  # from 160 µs
    rearms = len(vt.timers[0].armings)
    assert rearms > 5  # re-armed as it moved, not on every wake
    assert rearms < 200
    late["ns"] = 120_000
    await vt.advance(12 * P)
    grown = sched.wake_stats().lead_ns
    assert grown is not None and grown > 120_000
    assert sched.stats()["t"].lateness.min_ns == 0 and sched.wake_stats().early_starts == 0
    sched.stop()
    await vt.settle()
    await run


@pytest.mark.asyncio
async def test_auto_lead_is_clamped_to_half_the_base() -> None:
    """auto on a 100 µs base with 80 µs wakes: the lead stays at base/2 (50 µs), never more."""
    vt = VirtualTime(wake_latency_ns=80_000)
    sched = vt.scheduler(log_window=None, lead="auto", min_base_period_ns=100_000)
    sched.add_cyclic(_noop, period_ns=100_000, name="t")
    await vt.run(sched, 200 * 100_000)
    wake = sched.wake_stats()
    assert wake.lead_ns == 50_000
    assert sched.stats()["t"].lateness.max_ns == 30_000  # 80 - 50: late by what is left


@pytest.mark.asyncio
async def test_lead_follows_a_new_base_period() -> None:
    """A live task that halves the base re-arms the timer at the new point minus the lead."""
    vt = VirtualTime(wake_latency_ns=0)
    sched = vt.scheduler(log_window=None, lead="200us")
    sched.add_cyclic(_noop, period_ns=2 * P, name="slow")
    run = asyncio.get_running_loop().create_task(sched.run())
    await vt.advance(5 * P)
    sched.add_cyclic(_noop, period_ns=P, name="fast")
    await vt.settle()
    first, interval = vt.timers[0].armings[-1]
    assert interval == P and sched.epoch_ns is not None
    assert (first + 200_000 - sched.epoch_ns) % P == 0
    await vt.advance(10 * P)
    stats = sched.stats()
    assert stats["fast"].cycles >= 9 and stats["fast"].lateness.max_ns == 0
    assert stats["slow"].lateness.max_ns == 0
    sched.stop()
    await vt.settle()
    await run


@pytest.mark.asyncio
async def test_early_starts_are_measured_on_the_telemetry_clock() -> None:
    """A telemetry clock that falls 1 µs behind after 5 ms: the 5 runs after count as early."""
    vt = VirtualTime(wake_latency_ns=0)
    start = vt.clock.now_ns()

    def behind() -> int:
        now = vt.clock.now_ns()
        return now - 1_000 if now > start + 5 * P + P // 2 else now

    sched = vt.scheduler(log_window=None, lead="50us", telemetry_clock=behind)
    sched.add_cyclic(_noop, period_ns=P, name="t")
    await vt.run(sched, 10 * P)
    assert sched.stats()["t"].cycles == 10
    assert sched.wake_stats().early_starts == 5


@pytest.mark.asyncio
async def test_logs_carry_the_lead() -> None:
    """cycle_window and scheduler_stopped carry lead, spin and preemption figures."""
    vt = VirtualTime(wake_latency_ns=20_000)
    with capture_logs() as logs:
        sched = vt.scheduler(log_window=0.005, lead="100us")
        sched.add_cyclic(_noop, period_ns=P, name="t")
        await vt.run(sched, 20 * P)
    windows = [e for e in logs if e["event"] == "cycle_window"]
    stopped = next(e for e in logs if e["event"] == "scheduler_stopped")
    assert windows and all(w["lead_ns"] == 100_000 for w in windows)
    assert windows[-1]["spin_mean_ns"] == 80_000
    assert stopped["lead_ns"] == 100_000 and stopped["spin_mean_ns"] == 80_000
    assert stopped["preempted_spins"] == 0 and stopped["early_starts"] == 0
    assert stopped["late_wakes"] == 0


@pytest.mark.asyncio
async def test_no_lead_logs_no_lead_fields() -> None:
    """Without a lead, scheduler_stopped has no lead fields."""
    vt = VirtualTime()
    with capture_logs() as logs:
        await _run(vt, 3)
    stopped = next(e for e in logs if e["event"] == "scheduler_stopped")
    assert "lead_ns" not in stopped and "early_starts" not in stopped


def _scripted(values: list[int]) -> Callable[[], int]:
    it: Iterator[int] = iter(values)
    return lambda: next(it)


def test_spin_counts_gaps_over_20us() -> None:
    """spin_until reads to the target and counts each gap > 20 µs between reads."""
    clock = _scripted([1_000, 2_000, 30_000, 30_500, 51_000, 60_000])
    assert spin_until(clock, 60_000, 0) == (60_000, 2)
    assert spin_until(_scripted([]), 10, 10) == (10, 0)  # already there: no read


def test_tracker_equilibrium_is_a_high_quantile() -> None:
    """The auto tracker, fed 1 late wake in 100, settles between the bulk and the outliers."""
    state = LeadState("auto")
    state.for_base(P)
    for i in range(200_000):
        state.learn(300_000 if i % 100 == 0 else 40_000)  # 1 % at 300 µs
    assert 40_000 < state.q_ns <= 300_000
    for _ in range(20_000):
        state.learn(40_000)  # the outliers stop: it comes down to the bulk
    assert 40_000 <= state.q_ns < 60_000
    assert not state.learn(P)  # beyond base/2: not learnt from


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"lead": "-5us"}, r"^`lead` must be positive \(got '-5us'\)$"),
        ({"lead": "0us"}, r"^`lead` must be positive \(got '0us'\)$"),
        ({"lead": "soon"}, r"^`lead` must be a number with an optional unit"),
        ({"lead": [1]}, r'^`lead` must be None, "auto", seconds, a timedelta or text'),
        ({"lead": True}, r'^`lead` must be None, "auto", seconds, a timedelta or text'),
        ({"lead": -0.0001}, r"^`lead` must be positive \(got -0.0001\)$"),
        ({"lead": datetime.timedelta(0)}, r"^`lead` must be positive \(got datetime"),
        ({"lead_ns": 0}, r"^`lead_ns` must be positive \(got 0\)$"),
        ({"lead_ns": 1.5}, r"^`lead_ns` must be an int of nanoseconds \(got 1.5\)$"),
        ({"lead": "auto", "lead_ns": 5}, r"^give at most one of `lead` and `lead_ns`"),
        (
            {"lead": "auto", "mode": DispatchMode.LEGACY},
            r"^`lead` needs mode=DispatchMode.GRID: .*\(got lead='auto' with LEGACY\)$",
        ),
        (
            {"cpu_latency_us": -1},
            r"^`cpu_latency_us` must be an int >= 0 \(µs\) or None \(got -1\)$",
        ),
    ],
)
def test_bad_options_are_refused(options: dict[str, object], message: str) -> None:
    """Bad lead / cpu_latency_us options: ConfigurationError naming argument, value, rule."""
    with pytest.raises(ConfigurationError, match=message):
        gridtick.Scheduler(**options)  # type: ignore[arg-type]


def test_lead_not_below_the_base_period_is_refused() -> None:
    """A fixed lead >= the base period refuses the task that would make it so; nothing added."""
    sched = gridtick.Scheduler(lead="1ms", log_window=None)
    with pytest.raises(
        ConfigurationError,
        match=r"^`lead` 1000000 ns must be shorter than the base period, which `period` "
        r"would make 1000000 ns \(got period_ns=1000000\)$",
    ):
        sched.add_cyclic(_noop, period=0.001, name="t")
    assert sched.task_names == [] and sched.base_period_ns == 0
    sched.add_cyclic(_noop, period=0.002, name="t")  # 2 ms is fine
    assert sched.task_names == ["t"]


@pytest.mark.realtime
@pytest.mark.parametrize("factory", loop_factories())
def test_auto_lead_on_the_real_timer(factory: Callable[[], asyncio.AbstractEventLoop]) -> None:
    """1 kHz for 1 s with lead="auto": never an early start, the lead and spin are reported."""
    sched = gridtick.Scheduler(lead="auto", log_window=None)
    sched.add_cyclic(_noop, period=0.001, name="t")
    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(sched.run(duration=1.0))
    stats, wake = sched.stats()["t"], sched.wake_stats()
    assert stats.cycles > 500
    assert stats.lateness.min_ns >= 0 and wake.early_starts == 0
    assert wake.lead_ns is not None and LEAD_MIN_NS <= wake.lead_ns <= 500_000
    assert wake.spin is not None and wake.spin.count > 500


@pytest.mark.asyncio
async def test_stall_under_auto_lead_is_reported_and_healed() -> None:
    """A 2.5 ms body under lead="auto": loop_stalled counts the merged tick; then on time."""
    vt = VirtualTime(wake_latency_ns=10_000)
    runs = {"n": 0}

    def body() -> None:
        runs["n"] += 1
        if runs["n"] == 5:
            vt.consume(2_500_000)

    with capture_logs() as logs:
        sched = vt.scheduler(log_window=None, lead="auto")
        sched.add_cyclic(body, period_ns=P, name="t")
        await vt.run(sched, 20 * P)
    stalls = [e for e in logs if e["event"] == "loop_stalled"]
    assert len(stalls) == 1
    # run 5 (at P5) ends at P7.5: P6 and P7 merged; blocked since P6
    assert stalls[0]["missed_ticks"] == 1 and stalls[0]["blocked_ns"] == 1_500_000
    stats = sched.stats()["t"]
    assert stats.skipped_slots == 1 and stats.cycles == 19
    assert stats.lateness.p50_ns == 0 and sched.wake_stats().early_starts == 0


class _PreemptedClock(VirtualClock):
    """Every read takes 100 ns; the third read after the first spin is 2 µs late (preempted)."""

    def __init__(self) -> None:
        super().__init__()
        self._reads: int | None = None
        self._spins = 0

    def now_ns(self) -> int:
        self._now += 100
        if self._reads is not None:
            self._reads += 1
            if self._reads == 3:
                self._now += 2_000
                self._reads = None
        return self._now

    def spin_until(self, target_ns: int, now_ns: int) -> tuple[int, int]:
        self._spins += 1
        if self._spins == 1:
            self._reads = 0
        return super().spin_until(target_ns, now_ns)


@pytest.mark.asyncio
async def test_a_preempted_anchor_run_does_not_shift_the_grid() -> None:
    """A 2 µs preemption as the first run starts: no later run on its point measures early."""
    vt = VirtualTime(wake_latency_ns=5_000)
    vt.clock = _PreemptedClock()
    sched = vt.scheduler(log_window=None, lead="50us")
    sched.add_cyclic(_noop, period_ns=P, name="t")
    await vt.run(sched, 30 * P)
    stats = sched.stats()["t"]
    assert stats.cycles == 30 and stats.lateness.min_ns >= 0
    assert sched.wake_stats().early_starts == 0


@pytest.mark.asyncio
async def test_lead_on_the_realtime_timebase_survives_a_clock_step() -> None:
    """timebase="realtime" with a lead: a forward step re-arms ahead of the next point."""
    vt = VirtualTime(wake_latency_ns=20_000)
    records: list[gridtick.CycleRecord] = []
    sched = vt.scheduler(
        timebase="realtime", lead="100us", on_cycle=records.append, log_window=None
    )
    sched.add_cyclic(_noop, period_ns=10 * P, name="t")
    run = asyncio.get_running_loop().create_task(sched.run(duration_ns=1000 * P))
    await vt.settle()
    await vt.advance(55 * P)
    vt.step_realtime(250 * P)
    await vt.advance(30 * P)
    sched.stop()
    await run
    timer = vt.timers[-1]
    first, interval = timer.armings[-1]  # after the step: a boundary minus the lead
    assert interval == 10 * P and (first + 100_000) % (10 * P) == 0
    assert {r.lateness_ns for r in records} == {0}
    assert [r.skipped for r in records if r.skipped] == [25]
    assert sched.wake_stats().early_starts == 0
