"""gridtick.export.PrometheusCollector on virtual time: its output, read back with
prometheus_client's own parser, against ``sched.stats()`` and the known lateness."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
from typing import Any

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

import gridtick
from gridtick import ConfigurationError, SignatureError
from gridtick.export import PrometheusCollector
from gridtick.export._prometheus import DEFAULT_BUCKETS_NS
from gridtick.export._snapshot import take_snapshot
from gridtick.testing import VirtualTime

P = 1_000_000  # 1 ms
LATENESS_NS = (0, 1_500, 3_000, 40_000, 150_000, 700_000)  # away from every 1-2-5 bound
DEFAULT_LE = [repr(b / 1e9) for b in DEFAULT_BUCKETS_NS]

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def samples(text: str) -> Samples:
    """Every sample of an exposition, by (name, sorted labels), ``_created`` left out."""
    out: Samples = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            if not s.name.endswith("_created"):
                out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def of(found: Samples, name: str, task: str) -> dict[str, float]:
    """The samples of ``name`` for ``task``, by ``le`` (or ``""`` for a plain sample)."""
    return {
        dict(labels).get("le", ""): value
        for (n, labels), value in found.items()
        if n == name and dict(labels).get("task") == task
    }


def latency(expiry_ns: int) -> int:
    """Wake latency cycling through LATENESS_NS, one value per millisecond slot."""
    return LATENESS_NS[(expiry_ns // P) % len(LATENESS_NS)]


async def started(vt: VirtualTime, **options: Any) -> tuple[gridtick.Scheduler, list[int]]:
    sched = vt.scheduler(name="cell", **options)
    seen: list[int] = []

    def fast(cycle: gridtick.Cycle) -> None:
        seen.append(cycle.lateness_ns)

    sched.add_cyclic(fast, period_ns=P, name="fast")
    sched.add_cyclic(lambda: None, period_ns=3 * P, name="slow", group="io")
    await sched.__aenter__()
    await vt.settle()
    return sched, seen


@pytest.mark.asyncio
async def test_render_matches_stats_and_known_lateness() -> None:
    """Buckets are cumulative counts of the known lateness values, +Inf == _count == cycles,
    _sum is their sum, and the counters and gauges equal sched.stats()."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, seen = await started(vt)
    await vt.advance(600 * P)
    found = samples(PrometheusCollector(sched).render().decode())
    stats = sched.stats()
    fast = of(found, "gridtick_task_lateness_seconds_bucket", "fast")
    assert list(fast) == [*DEFAULT_LE, "+Inf"]  # the period (1 ms) is a default bound
    for le, value in fast.items():
        bound = math.inf if le == "+Inf" else float(le) * 1e9
        assert value == sum(1 for v in seen if v <= bound), le
    assert of(found, "gridtick_task_lateness_seconds_count", "fast")[""] == len(seen)
    assert len(seen) == stats["fast"].cycles == stats["fast"].lateness.count
    assert of(found, "gridtick_task_lateness_seconds_sum", "fast")[""] == pytest.approx(
        sum(seen) / 1e9
    )
    for name in ("fast", "slow"):
        s = stats[name]
        assert of(found, "gridtick_task_cycles_total", name)[""] == s.cycles
        assert of(found, "gridtick_task_skipped_slots_total", name)[""] == s.skipped_slots
        assert of(found, "gridtick_task_paused_slots_total", name)[""] == s.paused_slots
        assert of(found, "gridtick_task_overruns_total", name)[""] == s.overruns
        assert of(found, "gridtick_task_faults_total", name)[""] == s.faults
        assert of(found, "gridtick_task_period_seconds", name)[""] == s.period_ns / 1e9
        drift = of(found, "gridtick_task_drift_seconds_per_cycle", name)[""]
        assert drift == pytest.approx(s.drift_ns_per_cycle / 1e9)
        for hist, summary in (
            ("gridtick_task_jitter_seconds", s.jitter),
            ("gridtick_task_execution_duration_seconds", s.exec_time),
        ):
            assert of(found, f"{hist}_count", name)[""] == summary.count
            assert of(found, f"{hist}_bucket", name)["+Inf"] == summary.count
    slow = of(found, "gridtick_task_lateness_seconds_bucket", "slow")
    assert "0.003" in slow  # the task's period is always a bound
    assert list(slow.values()) == sorted(slow.values())  # cumulative
    labels = {labels for (n, labels) in found if n == "gridtick_task_cycles_total"}
    assert labels == {
        (("group", "default"), ("scheduler", "cell"), ("task", "fast")),
        (("group", "io"), ("scheduler", "cell"), ("task", "slow")),
    }
    assert found[("gridtick_loop_stalls_total", (("scheduler", "cell"),))] == 0
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_stalls_and_the_host_s_share_of_them() -> None:
    """Two stalls, one the host's (its wake 2.5 ms late), one the loop's (3.5 ms behind
    other callbacks): both counters, on both paths; none for the host where not split."""
    start = 1_000_000_000  # VirtualTime's start: the epoch
    vt = VirtualTime(
        wake_latency_ns=lambda e: 2_500_000 if e == start + 40 * P else 20_000,
        loop_delay_ns=lambda e: 3_500_000 if e == start + 70 * P else 0,
    )
    sched, _ = await started(vt)
    await vt.advance(100 * P)
    collector = PrometheusCollector(sched)
    registry = CollectorRegistry()
    collector.register(registry)
    key = (("scheduler", "cell"),)
    for text in (collector.render().decode(), generate_latest(registry).decode()):
        found = samples(text)
        assert found[("gridtick_loop_stalls_total", key)] == 2
        assert found[("gridtick_host_stalls_total", key)] == 1
    assert (sched.wake_stats().stalls, sched.wake_stats().host_stalls) == (2, 1)
    await sched.__aexit__(None, None, None)

    unsplit = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(unsplit)
    sched._wakes.probe = None  # what uvloop gives: no wake split
    await unsplit.advance(10 * P)
    text = PrometheusCollector(sched).render().decode()
    assert "# TYPE gridtick_host_stalls counter" in text
    assert not [k for k in samples(text) if k[0] == "gridtick_host_stalls_total"]
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_registry_path_gives_the_same_samples_as_render() -> None:
    """generate_latest over a registry holding the collector == render() (``_created`` aside);
    describe() names every family without taking a snapshot."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(vt)
    await vt.advance(100 * P)
    collector = PrometheusCollector(sched)
    registry = CollectorRegistry()
    collector.register(registry)
    assert collector.last_snapshot is None  # registering only described it
    assert samples(generate_latest(registry).decode()) == samples(collector.render().decode())
    names = {family.name for family in collector.describe()}
    assert names == {
        "gridtick_task_lateness_seconds",
        "gridtick_task_jitter_seconds",
        "gridtick_task_execution_duration_seconds",
        "gridtick_task_cycles",
        "gridtick_task_skipped_slots",
        "gridtick_task_paused_slots",
        "gridtick_task_overruns",
        "gridtick_task_faults",
        "gridtick_task_drift_seconds_per_cycle",
        "gridtick_task_period_seconds",
        "gridtick_loop_stalls",
        "gridtick_host_stalls",
        "gridtick_task_owner",
        "gridtick_task_handover_slots",
    }
    assert all(not family.samples for family in collector.describe())
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_custom_buckets_get_the_period_added() -> None:
    """Custom bounds (seconds) are used as given, plus the task's period, plus +Inf."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, seen = await started(vt)
    await vt.advance(60 * P)
    found = samples(PrometheusCollector(sched, buckets=[0.0001, 0.0005]).render().decode())
    fast = of(found, "gridtick_task_lateness_seconds_bucket", "fast")
    assert list(fast) == ["0.0001", "0.0005", "0.001", "+Inf"]
    assert fast["0.0001"] == sum(1 for v in seen if v <= 100_000)
    slow = of(found, "gridtick_task_lateness_seconds_bucket", "slow")
    assert list(slow) == ["0.0001", "0.0005", "0.003", "+Inf"]
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_follows_the_live_task_set() -> None:
    """A task added while running appears; a removed one's series disappear; a re-added
    name starts from zero; a re-timed task gets its new period as a bound."""
    vt = VirtualTime()
    sched, _ = await started(vt)
    collector = PrometheusCollector(sched)
    await vt.advance(10 * P)
    sched.add_cyclic(lambda: None, period_ns=2 * P, name="late")
    await vt.advance(40 * P)
    found = samples(collector.render().decode())
    late_cycles = of(found, "gridtick_task_cycles_total", "late")[""]
    assert late_cycles == sched.stats()["late"].cycles > 0
    await sched.remove("late")
    found = samples(collector.render().decode())
    assert not [key for key in found if dict(key[1]).get("task") == "late"]
    sched.add_cyclic(lambda: None, period_ns=2 * P, name="late")
    await vt.advance(4 * P)
    found = samples(collector.render().decode())
    again = of(found, "gridtick_task_cycles_total", "late")[""]
    assert again == sched.stats()["late"].cycles
    assert 0 < again < late_cycles
    sched.reschedule("slow", period_ns=4 * P)
    await vt.advance(20 * P)
    found = samples(collector.render().decode())
    assert "0.004" in of(found, "gridtick_task_lateness_seconds_bucket", "slow")
    assert "0.003" not in of(found, "gridtick_task_lateness_seconds_bucket", "slow")
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_snapshot_from_another_thread_is_taken_on_the_loop_in_slices() -> None:
    """From another thread, the snapshot is taken by loop callbacks, one task per slice at a
    zero budget, and equals the one taken on the loop at once."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(vt)
    for i in range(5):
        sched.add_cyclic(lambda: None, period_ns=5 * P, name=f"extra{i}")
    await vt.advance(50 * P)
    here = take_snapshot(sched)
    there = await asyncio.to_thread(take_snapshot, sched, budget_ns=0)
    assert here.slices == 0
    assert there.slices == len(there.tasks) == 7
    assert [(t.name, t.cycles, t.lateness.counts) for t in there.tasks] == [
        (t.name, t.cycles, t.lateness.counts) for t in here.tasks
    ]
    collector = PrometheusCollector(sched)
    at_once = collector.render()
    assert collector.last_snapshot is not None and collector.last_snapshot.slices == 0
    assert await asyncio.to_thread(collector.render) == at_once
    assert collector.last_snapshot.slices >= 1
    assert collector.render() == at_once  # the cached lines and counts: the same bytes
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_snapshot_leaves_pending_values_to_the_loop() -> None:
    """A snapshot from another thread buckets no value on the loop (the histograms and the
    values waiting for them are left as they were, one task per slice at a zero budget),
    yet counts every run, as stats() does."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, seen = await started(vt)
    await vt.advance(500 * P)
    fast = sched._tasks.by_name["fast"].telemetry
    assert fast._lat or fast._starts  # piled up below a histogram batch
    before = {n: t.telemetry.lateness.counts() for n, t in sched._tasks.by_name.items()}
    waiting = {n: t.telemetry.pending for n, t in sched._tasks.by_name.items()}
    there = await asyncio.to_thread(take_snapshot, sched, budget_ns=0)
    assert there.slices == len(there.tasks)
    assert {n: t.telemetry.lateness.counts() for n, t in sched._tasks.by_name.items()} == before
    assert {n: t.telemetry.pending for n, t in sched._tasks.by_name.items()} == waiting
    counts = {t.name: sum(t.lateness.counts.values()) for t in there.tasks}
    stats = sched.stats()
    assert counts == {name: s.lateness.count for name, s in stats.items()}
    assert counts["fast"] == len(seen)
    assert {t.name: t.drift_ns_per_cycle for t in there.tasks} == {
        name: s.drift_ns_per_cycle for name, s in stats.items()
    }
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_incremental_render_equals_a_fresh_one() -> None:
    """Scrape after scrape (values pending, then moved into the histograms by the loop's
    own batches and by stats(), a re-timing in between), the collector's cached counts give
    the same bytes as a new collector's first render."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(vt)
    collector = PrometheusCollector(sched)
    for step in range(12):
        await vt.advance((137 + 61 * step) * P)
        if step == 4:
            sched.stats()  # every pending value into the histograms
        if step == 7:
            sched.reschedule("slow", period_ns=4 * P)
        assert collector.render() == PrometheusCollector(sched).render(), step
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_stopped_and_never_started_schedulers_export() -> None:
    """A scheduler not started exports its tasks at zero; a stopped one its final counts."""
    vt = VirtualTime()
    sched = vt.scheduler(name="idle")
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    collector = PrometheusCollector(sched)
    assert of(samples(collector.render().decode()), "gridtick_task_cycles_total", "t") == {"": 0}
    await sched.__aenter__()
    await vt.advance(20 * P)
    await sched.__aexit__(None, None, None)
    found = samples(collector.render().decode())
    assert of(found, "gridtick_task_cycles_total", "t")[""] == sched.stats()["t"].cycles > 0


def test_label_values_are_escaped() -> None:
    """Quotes, backslashes and newlines in names survive the round trip through the parser."""
    vt = VirtualTime()
    sched = vt.scheduler(name='a "b"\\c')
    sched.add_cyclic(lambda: None, period_ns=P, name="x\ny")
    found = samples(PrometheusCollector(sched).render().decode())
    assert found[("gridtick_loop_stalls_total", (("scheduler", 'a "b"\\c'),))] == 0
    assert of(found, "gridtick_task_cycles_total", "x\ny") == {"": 0}


# -- bad input


def test_rejects_a_scheduler_that_is_not_one() -> None:
    """Anything but a gridtick.Scheduler is a SignatureError naming `sched`."""
    with pytest.raises(SignatureError, match=r"^`sched` must be a gridtick.Scheduler \(got"):
        PrometheusCollector(object())  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "buckets",
    [[], [0.01, 0.005], [0.001, 0.001], [-0.001], [0.0], [math.inf], [math.nan], ["1ms"], "0.1"],
)
def test_rejects_bad_buckets(buckets: Any) -> None:
    """Buckets must be non-empty, strictly increasing, finite positive seconds."""
    sched = VirtualTime().scheduler()
    with pytest.raises(ConfigurationError, match=r"^`buckets` must be a non-empty sequence"):
        PrometheusCollector(sched, buckets=buckets)


def test_registering_twice_is_refused_and_changes_nothing() -> None:
    """The same collector twice, or a second gridtick collector, in one registry: a
    ConfigurationError, and the registry still holds just the first."""
    vt = VirtualTime()
    sched = vt.scheduler(name="one")
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    registry = CollectorRegistry()
    collector = PrometheusCollector(sched).register(registry)
    before = generate_latest(registry)
    with pytest.raises(ConfigurationError, match=r"^`registry` already holds this collector"):
        collector.register(registry)
    other = vt.scheduler(name="two")
    with pytest.raises(ConfigurationError, match=r"^`registry` already holds <PrometheusColl"):
        PrometheusCollector(other).register(registry)
    assert generate_latest(registry) == before
    collector.unregister(registry)
    second = PrometheusCollector(other).register(registry)  # the registry is free again
    assert b'scheduler="two"' in generate_latest(registry)
    registry.unregister(second)  # the registry's own call frees it too
    collector.register(registry)
    assert b'scheduler="one"' in generate_latest(registry)


def test_registering_where_the_names_are_taken_is_refused() -> None:
    """A registry whose names are taken otherwise: ConfigurationError, nothing registered."""
    from prometheus_client import Counter

    registry = CollectorRegistry()
    Counter("gridtick_task_cycles", "someone else's", registry=registry)
    before = generate_latest(registry)
    with pytest.raises(ConfigurationError, match=r"^`registry` already has metrics of these"):
        PrometheusCollector(VirtualTime().scheduler()).register(registry)
    assert generate_latest(registry) == before


def test_missing_extra_names_the_install_command(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without prometheus_client: ImportError naming pip install 'gridtick[prometheus]'."""
    for name in [m for m in sys.modules if m.startswith("prometheus_client")]:
        monkeypatch.setitem(sys.modules, name, None)
    sched = VirtualTime().scheduler()
    with pytest.raises(ImportError, match=r"pip install 'gridtick\[prometheus\]'"):
        PrometheusCollector(sched)


def test_importing_gridtick_export_imports_no_metrics_library() -> None:
    """`import gridtick.export` imports neither prometheus_client nor opentelemetry."""
    code = (
        "import sys, gridtick.export\n"
        "print(sorted(m for m in sys.modules"
        " if m.startswith(('prometheus_client', 'opentelemetry'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "[]"


@pytest.mark.asyncio
async def test_a_missed_capture_is_taken_afresh() -> None:
    """When the exporter's side lost what the loop's side remembers (a capture given up),
    the next render notices it and takes everything afresh: still the fresh bytes."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(vt)
    collector = PrometheusCollector(sched)
    await vt.advance(200 * P)
    collector.render()
    collector._lines.clear()  # the loop's memory kept: the next deltas follow nothing
    await vt.advance(100 * P)
    assert collector.render() == PrometheusCollector(sched).render()
    await vt.advance(100 * P)
    assert collector.render() == PrometheusCollector(sched).render()
    await sched.__aexit__(None, None, None)


@pytest.mark.asyncio
async def test_pending_values_only_grow_until_a_histogram_takes_them() -> None:
    """What render()'s deltas rely on: between two fills a series' pending list is the
    same object and only grows; a fill puts all of it into the histogram and starts a
    new list."""
    vt = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(vt)
    await vt.advance(100 * P)
    tel = sched._tasks.by_name["slow"].telemetry
    tel.fold_piece()  # the buffered runs accounted, no histogram filled (below a piece)
    pending, before, counts = tel._exe, list(tel._exe), tel.exec_time.counts()
    await vt.advance(30 * P)
    tel.fold_piece()
    assert tel._exe is pending and tel._exe[: len(before)] == before
    assert len(tel._exe) > len(before) and tel.exec_time.counts() == counts
    sched.stats()
    assert tel._exe is not pending and not tel._exe
    assert tel.exec_time.count == len(pending) + sum(counts.values())
    await sched.__aexit__(None, None, None)


def test_raw_values_fall_under_the_bounds_their_buckets_do() -> None:
    """cumulative() of pending raw values equals cumulative() of the same values bucketed
    first, for values on, just off and between every bound (negative ones included)."""
    import random

    from gridtick._record._histogram import Histogram
    from gridtick.export._snapshot import HistSnapshot, cumulative, thresholds

    bounds = sorted({*DEFAULT_BUCKETS_NS, 3 * P, 7_777})
    keys_at = thresholds(bounds)
    rng = random.Random(7)
    values = [b + d for b in bounds for d in (-1, 0, 1, b // 300, -b // 300)]
    values += [rng.randrange(-2_000_000, 2_000_000_000) for _ in range(3000)]
    values += [-v for v in values[:200]] + list(range(-200, 200))
    h = Histogram()
    h.record_many(values)
    folded = HistSnapshot(h.counts(), h.total)
    raw = HistSnapshot({}, 0, pending=values)
    half = HistSnapshot({}, 0, pending=values[:1000])
    h2 = Histogram()
    h2.record_many(values[1000:])
    mixed = HistSnapshot(h2.counts(), h2.total, h2.min, h2.max, pending=values[:1000])
    assert cumulative(raw, keys_at) == cumulative(folded, keys_at) == cumulative(mixed, keys_at)
    assert mixed.counts == folded.counts and mixed.total_ns == folded.total_ns == sum(values)
    assert (mixed.min_ns, mixed.max_ns) == (min(values), max(values))
    assert cumulative(half, keys_at)[1] == 1000


def test_gated_samples_step_aside_every_few_and_stay_a_list() -> None:
    """A family's samples call the gate every GATE_EVERY items while iterated, and
    compare, index and copy as the plain list they are."""
    from gridtick.export._prometheus import GATE_EVERY, GatedSamples

    calls: list[int] = []
    items = list(range(2 * GATE_EVERY + 1))
    gated = GatedSamples(items, lambda: calls.append(1))
    assert list(gated) == items
    assert len(calls) == 3  # before items 0, GATE_EVERY and 2 * GATE_EVERY
    assert gated == items and gated[-1] == items[-1] and len(gated) == len(items)
    assert [s for s in gated if s % 2] == [s for s in items if s % 2]


async def off_the_loop(vt: VirtualTime, fn: Any, awaitable: Any = None) -> Any:
    """``fn()`` in a thread (or ``awaitable``), virtual time moving 1 ms at a time meanwhile:
    a snapshot held for the grid's next wake gets it."""
    job = asyncio.ensure_future(asyncio.to_thread(fn) if awaitable is None else awaitable)
    while not job.done():
        await asyncio.wait([job], timeout=0.01)
        if not job.done():
            await vt.advance(P)
    return job.result()


@pytest.mark.asyncio
async def test_registry_collection_from_another_thread_is_gated_and_incremental() -> None:
    """collect() from a scraping thread takes render()'s deltas on the loop (in slices)
    and hands the registry gated sample lists; repeated, its samples equal render()'s."""
    from gridtick.export._prometheus import GatedSamples

    vt = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(vt)
    await vt.advance(50 * P)
    collector = PrometheusCollector(sched)

    def collect() -> list[Any]:
        return list(collector.collect())

    for _ in range(3):
        families = await off_the_loop(vt, collect)
        assert collector.last_snapshot is not None and collector.last_snapshot.slices >= 1
        assert all(isinstance(f.samples, GatedSamples) for f in families[:10])
        registry = CollectorRegistry()
        collector.register(registry)
        assert samples(generate_latest(registry).decode()) == samples(collector.render().decode())
        collector.unregister(registry)
        await vt.advance(7 * P)
    await sched.__aexit__(None, None, None)


@pytest.mark.realtime
@pytest.mark.asyncio
async def test_scrapes_overlapping_the_stop_return_the_final_account_at_once() -> None:
    """Scrapes from a thread through the stop, and while the loop is blocked after it,
    each return within a second (no wait for the loop, no TimeoutError), the last ones
    with the final cycle counts; both render() and the registry path."""
    import threading
    import time

    sched = gridtick.Scheduler(name="stopping")
    sched.add_cyclic(lambda: None, period=0.001, name="fast")
    sched.add_cyclic(lambda: None, period=0.01, name="slow")
    collector = PrometheusCollector(sched)
    registry = CollectorRegistry()
    collector.register(registry)
    took: list[float] = []
    errors: list[BaseException] = []
    last: list[str] = []
    done = threading.Event()

    def scrape() -> None:
        while not done.is_set():
            for one in (collector.render, lambda: generate_latest(registry)):
                t0 = time.monotonic()
                try:
                    text = one().decode()
                except BaseException as exc:  # the failure this test is about
                    errors.append(exc)
                    return
                took.append(time.monotonic() - t0)
                last[:] = [text]

    async with sched:
        await asyncio.sleep(0.3)
        thread = threading.Thread(target=scrape, daemon=True)
        thread.start()
        await asyncio.sleep(0.2)
    time.sleep(1.5)  # the loop blocked after the stop: scrapes must not wait for it
    done.set()
    await asyncio.to_thread(thread.join, 10)
    assert not errors, errors
    assert took and max(took) < 1.0, max(took)
    final = sched.stats()
    found = samples(last[0])
    for task in ("fast", "slow"):
        assert of(found, "gridtick_task_cycles_total", task)[""] == final[task].cycles > 0


def test_start_http_server_serves_render_on_loopback() -> None:
    """gridtick.export.start_http_server answers render()'s samples to GET on 127.0.0.1
    (port 0: a free one), 405 to POST, and stops with shutdown()."""
    import urllib.error
    import urllib.request

    from gridtick.export import start_http_server

    vt = VirtualTime()
    sched = vt.scheduler(name="served")
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    server, thread = start_http_server(sched, 0)
    try:
        host, port = server.server_address[:2]
        assert host == "127.0.0.1"
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(f"http://127.0.0.1:{port}/metrics", timeout=10) as response:
            assert response.headers["Content-Type"] == PrometheusCollector.CONTENT_TYPE
            text = response.read().decode()
        assert samples(text) == samples(PrometheusCollector(sched).render().decode())
        request = urllib.request.Request(f"http://127.0.0.1:{port}/", data=b"", method="POST")
        with pytest.raises(urllib.error.HTTPError) as refused:
            opener.open(request, timeout=10)
        assert refused.value.code == 405
        refused.value.close()
    finally:
        server.shutdown()
        server.server_close()
    thread.join(5)
    assert not thread.is_alive()


@pytest.mark.parametrize("port", [-1, 65536, "9464", 1.5, True])
def test_start_http_server_rejects_a_bad_port(port: Any) -> None:
    """A port that is not an integer from 0 to 65535: ConfigurationError naming it."""
    from gridtick.export import start_http_server

    sched = VirtualTime().scheduler(name="p")
    with pytest.raises(ConfigurationError, match=r"`port` must be an integer from 0 to 65535"):
        start_http_server(sched, port)


def test_serving_helpers_reject_what_is_not_a_scheduler_or_buckets_twice() -> None:
    """start_http_server/make_asgi_app: SignatureError for a non-scheduler; buckets with a
    ready collector is a ConfigurationError (they are the collector's own)."""
    from gridtick.export import make_asgi_app, start_http_server

    with pytest.raises(SignatureError, match=r"`sched` must be a gridtick\.Scheduler or a"):
        start_http_server("sched", 0)  # type: ignore[arg-type]
    collector = PrometheusCollector(VirtualTime().scheduler(name="b"))
    with pytest.raises(ConfigurationError, match="`buckets` is the collector's own"):
        make_asgi_app(collector, buckets=[0.001])


@pytest.mark.asyncio
async def test_make_asgi_app_renders_in_a_thread_and_refuses_other_methods() -> None:
    """The ASGI app answers GET with render()'s samples (rendered off the loop) and HEAD
    with an empty body, and 405 to POST."""
    from gridtick.export import make_asgi_app

    vt = VirtualTime(wake_latency_ns=latency)
    sched, _ = await started(vt)
    await vt.advance(20 * P)
    app = make_asgi_app(sched)

    async def call(method: str) -> list[dict[str, Any]]:
        sent: list[dict[str, Any]] = []

        async def receive() -> dict[str, Any]:
            return {"type": "http.request", "body": b""}

        async def send(message: dict[str, Any]) -> None:
            sent.append(message)

        scope = {"type": "http", "method": method, "path": "/metrics"}
        await off_the_loop(vt, lambda: None, app(scope, receive, send))
        return sent

    start, body = await call("GET")
    assert start["status"] == 200
    assert dict(start["headers"])[b"content-type"] == PrometheusCollector.CONTENT_TYPE.encode()
    now = PrometheusCollector(sched).render()  # virtual time stands still until the next await
    assert samples(body["body"].decode()) == samples(now.decode())
    start, body = await call("HEAD")
    assert start["status"] == 200 and body["body"] == b""
    start, _ = await call("POST")
    assert start["status"] == 405
    await sched.__aexit__(None, None, None)


def test_collect_pauses_automatic_collection_until_it_ends() -> None:
    """While a registry scrape's families are handed out, the young-generation threshold
    is 0 (no automatic collection); it is restored when the scrape ends, and nested
    scrapes restore it only when the last one ends."""
    import gc

    sched = VirtualTime().scheduler(name="gc")
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    collector = PrometheusCollector(sched)
    before = gc.get_threshold()
    assert before[0] > 0
    first, second = collector.collect(), collector.collect()
    next(first)
    assert gc.get_threshold()[0] == 0
    next(second)
    list(first)
    assert gc.get_threshold()[0] == 0  # the second scrape is still going
    list(second)
    assert gc.get_threshold() == before


class _Grid:
    def __init__(self, deadline: int) -> None:
        self.deadline = deadline

    def next_deadline_ns(self) -> int:
        return self.deadline


class _Group:
    def __init__(self, grid: _Grid) -> None:
        self.grid = grid


class _FakeSched:
    """What GridGate reads of a scheduler: its grids, lead, clock and tick count."""

    def __init__(self, now: int, deadline: int) -> None:
        self.now = now
        self._grid_groups = [_Group(_Grid(deadline))]
        self._lead = None
        self._ticks = 0

    def _now(self) -> int:
        return self.now


def test_grid_gate_sleeps_past_a_near_wake_once_and_until_its_runs_started(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """GridGate: no sleep with room before the wake; with less, one sleep to just after
    it, then short ones until the loop counts the wake's ticks; not again for that wake."""
    from gridtick.export import _snapshot

    sched = _FakeSched(now=1_000_000, deadline=1_100_000)  # the wake in 100 µs
    slept: list[float] = []

    def sleep(seconds: float) -> None:
        slept.append(seconds)
        if len(slept) == 3:
            sched._ticks += 1  # the loop served the wake meanwhile

    monkeypatch.setattr(_snapshot.time, "sleep", sleep)
    far = _snapshot.GridGate(_FakeSched(now=0, deadline=1_000_000))  # 1 ms away
    far()
    assert slept == [] and far.waits == 0
    gate = _snapshot.GridGate(sched)
    gate()
    assert gate.waits == 1
    assert slept[0] == pytest.approx((100_000 + _snapshot.GATE_AFTER_NS) / 1e9)
    assert slept[1:] == [_snapshot.GATE_POLL_NS / 1e9] * 2  # until the ticks moved
    gate()
    assert len(slept) == 3 and gate.waits == 1  # that wake was waited for already


def test_grid_gate_asks_for_twice_the_longest_recent_piece(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A piece of work longer than half the default room makes the gate wait before a
    wake it would otherwise have let the next piece run into."""
    from gridtick.export import _snapshot

    clock = [10**9]
    monkeypatch.setattr(_snapshot.time, "perf_counter_ns", lambda: clock[0])
    monkeypatch.setattr(_snapshot.time, "sleep", lambda seconds: None)
    sched = _FakeSched(now=0, deadline=300_000)  # 300 µs away: room for 150 µs pieces
    sched._ticks = None  # type: ignore[assignment]  # no tick count: no wait after the wake
    gate = _snapshot.GridGate(sched)
    gate()
    assert gate.waits == 0
    clock[0] += 200_000  # a 200 µs piece: the next one needs 400 µs
    gate()
    assert gate.waits == 1
