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


async def test_each_run_sees_its_own_name_and_cancel_state_in_one_pass() -> None:
    """In one pass, current_task() is named after the run in progress; a cancel asked for
    by a run that finished inline does not reach the next run, and runs that suspend
    each finish in their own Task."""
    vt = VirtualTime()
    seen: list[tuple[str, str]] = []
    outcomes: list[str] = []

    async def a() -> None:
        seen.append(("a", asyncio.current_task().get_name()))  # type: ignore[union-attr]
        async with asyncio.timeout(10):  # suspends, and its Task is the one timed
            await asyncio.sleep(0)
        outcomes.append("a done")

    async def b() -> None:
        me = asyncio.current_task()
        assert me is not None
        seen.append(("b", me.get_name()))
        me.cancel()  # asked for, then the run ends without suspending: nothing to cancel
        me.uncancel()

    async def c() -> None:
        seen.append(("c", asyncio.current_task().get_name()))  # type: ignore[union-attr]
        await asyncio.sleep(0)  # not cancelled by b's request
        outcomes.append("c done")

    def d() -> None:  # a plain function sees the pass's stand-in, named after it
        seen.append(("d", asyncio.current_task().get_name()))  # type: ignore[union-attr]

    sched = vt.scheduler()
    for fn in (a, b, c, d):
        sched.add_cyclic(fn, period_ns=P, name=fn.__name__)
    await vt.run(sched, 2 * P)
    assert seen == [("a", "a"), ("b", "b"), ("c", "c"), ("d", "d")] * 2
    assert outcomes == ["a done", "c done"] * 2
    assert all(s.faults == 0 for s in sched.stats().values())


async def test_a_cancel_asked_for_in_the_prefix_cancels_the_run_once_it_suspends() -> None:
    """current_task().cancel() before the first suspension cancels that run's Task, only."""
    vt = VirtualTime()
    outcomes: list[str] = []

    async def quitter() -> None:
        asyncio.current_task().cancel()  # type: ignore[union-attr]
        try:
            await asyncio.sleep(0)
        except asyncio.CancelledError:
            outcomes.append("cancelled")
            raise

    async def other() -> None:
        await asyncio.sleep(0)
        outcomes.append("other done")

    sched = vt.scheduler()
    sched.add_cyclic(quitter, period_ns=P, name="quitter")
    sched.add_cyclic(other, period_ns=P, name="other")
    await vt.run(sched, 2 * P + P // 2)
    assert outcomes == ["cancelled", "other done"] * 2
    assert sched.stats()["quitter"].faults == 2  # cancelled by someone else: a fault
    assert sched.stats()["other"].faults == 0
