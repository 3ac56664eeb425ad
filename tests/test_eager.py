"""Eager start: coroutines run inline until they suspend, and behave as in a Task."""

from __future__ import annotations

import asyncio
import contextvars

import pytest

from gridtick import Cycle
from gridtick.testing import VirtualTime

pytestmark = pytest.mark.asyncio

P = 1_000_000
var: contextvars.ContextVar[int] = contextvars.ContextVar("var", default=0)


async def test_current_task_timeout_and_taskgroup_in_the_sync_prefix() -> None:
    """current_task(), asyncio.timeout() and TaskGroup work before and after suspending."""
    vt = VirtualTime()
    seen: list[object] = []

    async def body() -> None:
        seen.append(asyncio.current_task() is not None)
        async with asyncio.timeout(10):  # entered eagerly, exited inside a real Task
            await asyncio.sleep(0)
            seen.append(asyncio.current_task() is not None)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(asyncio.sleep(0))
        seen.append("done")

    sched = vt.scheduler()
    sched.add_cyclic(body, period_ns=P, name="t")
    await vt.run(sched, 3 * P)
    assert seen == [True, True, "done"] * 3
    assert sched.stats()["t"].faults == 0


async def test_timeout_set_in_the_prefix_cancels_the_real_task() -> None:
    """A timeout entered before the first suspension still cancels the run in its Task."""
    vt = VirtualTime()
    outcomes: list[str] = []

    async def body() -> None:
        try:
            async with asyncio.timeout(0.01):
                await asyncio.sleep(1)
        except TimeoutError:
            outcomes.append("timed out")

    sched = vt.scheduler(stop_timeout=2.0)
    sched.add_cyclic(body, period_ns=P, name="t")
    run = asyncio.get_running_loop().create_task(sched.run(duration_ns=P))
    await vt.settle()
    await vt.advance(P)
    await asyncio.wait_for(run, 5)
    assert outcomes == ["timed out"]
    assert sched.stats()["t"].faults == 0


async def test_each_task_has_its_own_context_kept_across_runs() -> None:
    """A contextvar set by one task is seen by its next run, never by another task."""
    vt = VirtualTime()
    seen: dict[str, list[int]] = {"a": [], "b": []}

    async def a() -> None:
        seen["a"].append(var.get())
        var.set(var.get() + 1)

    def b() -> None:
        seen["b"].append(var.get())

    sched = vt.scheduler()
    sched.add_cyclic(a, period_ns=P, name="a")
    sched.add_cyclic(b, period_ns=P, name="b")
    await vt.run(sched, 3 * P)
    assert seen == {"a": [0, 1, 2], "b": [0, 0, 0]}
    assert var.get() == 0


async def test_plain_function_returning_a_coroutine_is_awaited() -> None:
    """A plain callable that returns a coroutine (e.g. a lambda) has it driven, not leaked."""
    vt = VirtualTime()
    runs: list[int] = []

    async def work() -> None:
        runs.append(1)
        await vt.sleep(10)
        runs.append(2)

    sched = vt.scheduler()
    sched.add_cyclic(lambda: work(), period_ns=P, name="t")
    await vt.run(sched, 2 * P)
    assert runs == [1, 2, 1, 2]


async def test_runs_that_finish_inline_suspend_and_raise_interleave() -> None:
    """Each run is driven afresh whatever the previous one did: returned, suspended or raised."""
    vt = VirtualTime()
    plan = ["inline", "suspend", "raise", "inline", "raise", "raise", "suspend", "inline"]
    done: list[tuple[int, str]] = []
    cycles: list[int] = []

    async def body(cycle: Cycle) -> None:
        cycles.append(cycle.index)
        what = plan[cycle.index]
        if what == "raise":
            raise RuntimeError(cycle.index)
        if what == "suspend":
            await asyncio.sleep(0)
        done.append((cycle.index, what))

    sched = vt.scheduler()
    sched.add_cyclic(body, period_ns=P, name="t")
    await vt.run(sched, len(plan) * P)
    assert cycles == list(range(len(plan)))
    assert done == [(i, w) for i, w in enumerate(plan) if w != "raise"]
    stats = sched.stats()["t"]
    assert (stats.cycles, stats.faults) == (len(plan), plan.count("raise"))


async def test_a_fault_handler_takes_over_and_clear_fault_restores_the_body() -> None:
    """A swapped body is what the next run drives, and swapping back drives the first again."""
    vt = VirtualTime()
    ran: list[str] = []

    async def body() -> None:
        ran.append("body")
        if len(ran) == 1:
            raise RuntimeError("first run fails")

    async def handler() -> None:
        ran.append("handler")

    sched = vt.scheduler()
    sched.add_cyclic(body, period_ns=P, name="t", on_fault=handler)
    async with sched:
        await vt.advance(3 * P)
        sched.clear_fault("t")
        await vt.advance(2 * P)
        sched.stop()
    assert ran == ["body", "handler", "handler", "body", "body"]
