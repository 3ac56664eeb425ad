"""Live task changes sent to a ``gridtick.Worker``'s child: applied there, refusals raised here."""

from __future__ import annotations

import asyncio
import re
import threading
import time
from typing import Any

import pytest

import gridtick
from gridtick import ConfigurationError, SchedulerStateError, SignatureError
from helpers import NullLogger

pytestmark = pytest.mark.realtime

MS = 1_000_000


async def wait_until(
    condition: Any, timeout: float = 30.0, worker: gridtick.Worker | None = None
) -> None:
    """Poll ``condition()`` on the running loop until true (fail after ``timeout`` s; a
    loaded CI host can stretch the child's stream, so the bound is generous)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() >= deadline:
            seen = (
                ""
                if worker is None
                else (
                    f"; last stats {(time.monotonic_ns() - worker.stats_ns) / 1e9:.1f} s old: "
                    f"{worker.stats()}"
                )
            )
            raise AssertionError(f"condition not reached in {timeout:g} s{seen}")
        await asyncio.sleep(0.01)


def ticking(**options: Any) -> gridtick.Worker:
    """A worker running two 1 ms tasks ``t0``, ``t1``, streaming every 50 ms."""
    return gridtick.Worker(
        "worker_targets:ticking",
        kwargs={"tasks": 2},
        stats_interval=0.05,
        logger=NullLogger(),
        **options,
    )


@pytest.mark.asyncio
async def test_pause_resume_reschedule_remove_apply_in_the_child() -> None:
    """Each change is applied by the child's scheduler and shows in the streamed stats."""
    async with ticking() as worker:
        # paused before its first run, t0 would count no paused slots (SPEC §9's rule:
        # slots before a segment's first run are neither skipped nor paused)
        await wait_until(lambda: "t0" in worker.stats() and worker.stats()["t0"].cycles > 0)
        await worker.pause("t0")
        await wait_until(lambda: worker.stats()["t0"].paused)
        paused_at = worker.stats()["t0"].cycles
        await worker.pause("t0")  # a no-op, as on a Scheduler
        await wait_until(lambda: worker.stats()["t0"].paused_slots > 0, worker=worker)
        assert worker.stats()["t0"].cycles == paused_at
        await worker.resume("t0")
        await wait_until(lambda: worker.stats()["t0"].cycles > paused_at)
        assert not worker.stats()["t0"].paused

        await worker.reschedule("t1", period="2ms", offset_ns=MS)
        await wait_until(lambda: worker.stats()["t1"].segment == 1)
        assert worker.stats()["t1"].period_ns == 2 * MS

        final = await worker.remove("t0")
        assert isinstance(final, gridtick.TaskStats) and final.name == "t0"
        assert final.cycles >= paused_at and final.paused_slots > 0
        assert "t0" not in worker.stats()  # at once, not at the next snapshot
        await asyncio.sleep(0.15)
        assert set(worker.stats()) == {"t1"}
    assert set(worker.stats()) == {"t1"}  # the final account


@pytest.mark.asyncio
async def test_add_cyclic_by_import_path_and_by_factory_with_the_image() -> None:
    """A body named by its import path runs; a factory gets the image and its kwargs."""
    with gridtick.ProcessImage(
        inputs={"setpoint": float}, outputs={"measured": float, "count": int, "pid": int}
    ) as image:
        worker = gridtick.Worker(
            "worker_targets:ticking", image=image, stats_interval=0.05, logger=NullLogger()
        )
        async with worker:
            name = await worker.add_cyclic("worker_targets:noop", period="2ms")
            assert name == "noop"
            made = await worker.add_cyclic(
                "worker_targets:make_writer",
                factory=True,
                kwargs={"value": 2.5},
                name="writer",
                period_ns=MS,
            )
            assert made == "writer"
            await wait_until(lambda: image.outputs.read()["count"] > 3)
            assert image.outputs.read()["measured"] == 2.5
            assert image.outputs.read()["pid"] == worker.pid
            await wait_until(lambda: worker.stats().get("noop", None) is not None)
            await wait_until(lambda: worker.stats()["noop"].cycles > 3)
            assert worker.stats()["noop"].period_ns == 2 * MS
            assert set(worker.stats()) == {"t0", "noop", "writer"}


@pytest.mark.asyncio
async def test_child_refusals_raise_here_as_the_same_error_and_change_nothing() -> None:
    """Unknown names, bad periods and bad targets are refused by the child, with its message."""
    async with ticking(image=None) as worker:
        with pytest.raises(
            ConfigurationError, match=r"^`name` must be a registered task \(got 'nope'\)$"
        ):
            await worker.pause("nope")
        with pytest.raises(ConfigurationError, match=r"^`name` must be a registered task"):
            await worker.remove("nope")
        with pytest.raises(ConfigurationError, match=r"^`period` must be positive"):
            await worker.reschedule("t1", period=-0.001)
        with pytest.raises(ConfigurationError, match=r"^`period_ns` would make the base period"):
            await worker.reschedule("t1", period_ns=1_000)
        with pytest.raises(ConfigurationError, match=r"^`name` must be unique in the scheduler"):
            await worker.add_cyclic("worker_targets:noop", name="t0", period="1ms")
        with pytest.raises(ConfigurationError, match=r"^`target` 'worker_targets:missing' could"):
            await worker.add_cyclic("worker_targets:missing", period="1ms")
        with pytest.raises(SignatureError, match=r"^`fn` must be a function or coroutine"):
            await worker.add_cyclic("worker_targets:NOT_CALLABLE", period="1ms")
        with pytest.raises(ConfigurationError, match=r"make_writer.* raised TypeError"):
            await worker.add_cyclic("worker_targets:make_writer", factory=True, period="1ms")
        before = worker.stats_ns
        await wait_until(lambda: worker.stats_ns > before)  # a snapshot after the refusals
        stats = worker.stats()
        assert set(stats) == {"t0", "t1"}
        assert stats["t1"].period_ns == MS and stats["t1"].segment == 0
        assert not stats["t0"].paused and worker.state is gridtick.SchedulerState.RUNNING


def test_parent_side_refusals_before_anything_is_sent() -> None:
    """What cannot cross to the child is refused here; a worker not running takes no call."""
    worker = ticking()
    with pytest.raises(
        SchedulerStateError, match=r"^pause\(\) needs a running worker .* created\)$"
    ):
        worker.pause_sync("t0")
    with pytest.raises(ConfigurationError, match=r"^`name` must be a non-empty str \(got 3\)$"):
        worker.resume_sync(3)  # type: ignore[arg-type]
    with pytest.raises(ConfigurationError, match=r"^`target` must be an import path"):
        worker.add_cyclic_sync("no colon", period="1ms")
    with pytest.raises(ConfigurationError, match=r"^`kwargs` are for a factory"):
        worker.add_cyclic_sync("m:f", kwargs={"a": 1}, period="1ms")
    with pytest.raises(ConfigurationError, match=r"^`on_fault` of a worker's task must be a"):
        worker.add_cyclic_sync("m:f", on_fault=print, period="1ms")
    with pytest.raises(ConfigurationError, match=r"^`perido` is not an option of add_cyclic"):
        worker.add_cyclic_sync("m:f", perido="1ms")
    with pytest.raises(ConfigurationError, match=r"^`kwargs` must be picklable"):
        worker.add_cyclic_sync("m:f", factory=True, kwargs={"lock": threading.Lock()})
    with pytest.raises(ConfigurationError, match=r"^`timeout` must be"):
        worker.remove_sync("t0", timeout=-1)
    worker.stop_sync()
    with pytest.raises(SchedulerStateError, match=r"needs a running worker .* closed\)$"):
        worker.reschedule_sync("t0", period="2ms")
    assert worker.state is gridtick.SchedulerState.CLOSED


@pytest.mark.asyncio
async def test_unanswered_call_times_out_and_a_call_pending_at_the_end_fails() -> None:
    """A child whose loop is blocked answers late: TimeoutError here; later calls work."""
    with gridtick.ProcessImage(inputs={"go": bool}, outputs={"holding": bool}) as image:
        worker = gridtick.Worker("worker_targets:held", image=image, logger=NullLogger())
        await worker.start()
        await wait_until(lambda: image.outputs.snapshot().holding)  # t holds the loop
        t0 = time.monotonic()
        with pytest.raises(
            TimeoutError, match=re.escape("did not answer pause('u') within 0.3 s (`timeout`)")
        ):
            await worker.pause("u", timeout=0.3)
        assert 0.3 <= time.monotonic() - t0 < 3
        for _ in range(63):  # the child owes 64 answers: the control pipe could fill up
            with pytest.raises(TimeoutError):
                await worker.pause("u", timeout=0.001)
        with pytest.raises(SchedulerStateError, match=r"has 64 calls unanswered"):
            await worker.resume("u")
        image.inputs.write(go=True)  # the loop runs again; the late answers are dropped
        await wait_until(lambda: worker._calls.unanswered == 0)
        await worker.resume("u")
        image.inputs.write(go=False)  # blocked again from t's next run
        await wait_until(lambda: image.outputs.snapshot().holding)
        pending = asyncio.ensure_future(worker.resume("u", timeout=30))
        await asyncio.sleep(0.05)
        await worker.stop(timeout=0.3)  # not heard: killed after 0.3 s
        with pytest.raises(SchedulerStateError, match=r"ended before it answered resume\(\)$"):
            await pending
        assert worker.state is gridtick.SchedulerState.CLOSED


def test_sync_calls_from_a_plain_thread() -> None:
    """The *_sync forms block a plain thread until the child has applied the change."""
    worker = ticking()
    worker.start_sync()
    try:
        worker.pause_sync("t1")
        worker.reschedule_sync("t0", period_ns=3 * MS)
        assert worker.add_cyclic_sync("worker_targets:noop", name="n", period="5ms") == "n"
        final = worker.remove_sync("t1", cancel=True)
        assert final.name == "t1" and final.paused
    finally:
        worker.stop_sync()
    stats = worker.stats()
    assert set(stats) == {"t0", "n"} and stats["t0"].period_ns == 3 * MS
