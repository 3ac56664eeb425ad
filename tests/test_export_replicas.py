"""The replica metrics (SPEC §14) on virtual time: gridtick_task_owner and
gridtick_task_handover_slots_total on the Prometheus paths and in OpenTelemetry."""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any

import pytest
from opentelemetry.sdk.metrics import MeterProvider
from opentelemetry.sdk.metrics.export import InMemoryMetricReader
from prometheus_client import CollectorRegistry, generate_latest

import gridtick
from gridtick.export import PrometheusCollector, instrument_otel
from gridtick.testing import MemoryCoordinator, MemoryStore, VirtualTime
from test_export_prometheus import samples

P = 100_000_000  # 100 ms
S = 1_000_000_000


def values(text: str, name: str) -> dict[str, float]:
    """The samples of ``name`` by task (scheduler "svc", group "default" checked)."""
    out = {}
    for (n, labels), value in samples(text).items():
        if n == name:
            d = dict(labels)
            assert (d["scheduler"], d["group"]) == ("svc", "default")
            out[d["task"]] = value
    return out


async def _two_replicas(vt: VirtualTime) -> tuple[list[gridtick.Scheduler], list[Any], Any]:
    """Two replicas (ttl 1 s) with "one" tasks a, b, c and an "each" task."""
    store = MemoryStore(vt)
    scheds = []
    for _ in range(2):
        sched = vt.scheduler(replicas=MemoryCoordinator(store, ttl="1s"), name="svc", align=True)
        for name in ("a", "b", "c"):
            sched.add_cyclic(lambda: None, period_ns=P, name=name, placement="one")
        sched.add_cyclic(lambda: None, period_ns=P, name="each")
        scheds.append(sched)
    loop = asyncio.get_running_loop()
    runs = [loop.create_task(s.run()) for s in scheds]
    await vt.settle()
    await vt.advance(S)
    return scheds, runs, store


async def _stop(vt: VirtualTime, scheds: list[gridtick.Scheduler], runs: list[Any]) -> None:
    for s, r in zip(scheds, runs, strict=True):
        if not r.done():
            s.stop()
    while not all(r.done() for r in runs):
        await vt.advance(10_000_000)
    for r in runs:
        with contextlib.suppress(asyncio.CancelledError):
            await r


@pytest.mark.asyncio
async def test_owner_and_handover_on_both_prometheus_paths() -> None:
    """Each "one" task is owned (1) by one replica and 0 on the other; no sample for the
    "each" task; after the owner of "a" dies, the survivor owns all three and its
    handover counter is the slots it counted (TaskStats), on render() and the registry."""
    vt = VirtualTime(start_ns=10 * S)
    scheds, runs, store = await _two_replicas(vt)
    texts = [PrometheusCollector(s).render().decode() for s in scheds]
    owners = [values(t, "gridtick_task_owner") for t in texts]
    assert all(set(o) == {"a", "b", "c"} for o in owners)  # "each" has none
    for task in "abc":
        assert sorted(o[task] for o in owners) == [0.0, 1.0]
        for s, o in zip(scheds, owners, strict=True):
            assert o[task] == float(bool(s.stats()[task].owner))
    dead = next(i for i, s in enumerate(scheds) if s.stats()["a"].owner)
    stats = scheds[dead].replica_stats()
    assert stats is not None
    store.kill(stats.replica)
    runs[dead].cancel()
    await vt.advance(3 * S)
    alive = scheds[1 - dead]
    collector = PrometheusCollector(alive)
    registry = CollectorRegistry()
    collector.register(registry)
    for text in (collector.render().decode(), generate_latest(registry).decode()):
        assert values(text, "gridtick_task_owner") == {"a": 1.0, "b": 1.0, "c": 1.0}
        handover = values(text, "gridtick_task_handover_slots_total")
        assert handover == {t: float(alive.stats()[t].handover_slots) for t in "abc"}
    await _stop(vt, scheds, runs)


@pytest.mark.asyncio
async def test_no_replica_samples_without_replicas() -> None:
    """A scheduler without replicas: the families are described, with no sample."""
    vt = VirtualTime()
    sched = vt.scheduler(name="svc")
    sched.add_cyclic(lambda: None, period_ns=P, name="t")
    async with sched:
        await vt.advance(3 * P)
        text = PrometheusCollector(sched).render().decode()
    assert "# TYPE gridtick_task_owner gauge" in text
    assert "# TYPE gridtick_task_handover_slots counter" in text
    assert not [
        k
        for k in samples(text)
        if k[0].startswith(("gridtick_task_owner", "gridtick_task_handover"))
    ]


@pytest.mark.asyncio
async def test_owner_and_handover_in_opentelemetry() -> None:
    """gridtick.task.owner (1/0) and gridtick.task.handover_slots ({slot}) per "one" task,
    as TaskStats reports them; none for the "each" task."""
    vt = VirtualTime(start_ns=10 * S)
    scheds, runs, _ = await _two_replicas(vt)
    for sched in scheds:
        reader = InMemoryMetricReader()
        instrument_otel(sched, meter_provider=MeterProvider(metric_readers=[reader]))
        data = reader.get_metrics_data()
        assert data is not None
        found = {
            m.name: m
            for rm in data.resource_metrics
            for sm in rm.scope_metrics
            for m in sm.metrics
        }
        owner = {
            p.attributes["task"]: p.value for p in found["gridtick.task.owner"].data.data_points
        }
        handover = found["gridtick.task.handover_slots"]
        assert handover.unit == "{slot}"
        stats = sched.stats()
        assert owner == {t: int(bool(stats[t].owner)) for t in "abc"}
        assert {p.attributes["task"]: p.value for p in handover.data.data_points} == {
            t: stats[t].handover_slots for t in "abc"
        }
    await _stop(vt, scheds, runs)
