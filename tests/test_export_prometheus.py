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
    sched._probe = None  # what uvloop gives: no wake split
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
    fast = sched._by_name["fast"].telemetry
    assert fast._lat or fast._starts  # piled up below a histogram batch
    before = {n: t.telemetry.lateness.counts() for n, t in sched._by_name.items()}
    waiting = {n: t.telemetry.pending for n, t in sched._by_name.items()}
    there = await asyncio.to_thread(take_snapshot, sched, budget_ns=0)
    assert there.slices == len(there.tasks)
    assert {n: t.telemetry.lateness.counts() for n, t in sched._by_name.items()} == before
    assert {n: t.telemetry.pending for n, t in sched._by_name.items()} == waiting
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
    tel = sched._by_name["slow"].telemetry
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

    from gridtick._histogram import Histogram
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
