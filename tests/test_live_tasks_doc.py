"""The phase rule of docs/howto/live-tasks.md, on virtual time (the page includes this file)."""

from __future__ import annotations

import pytest

import gridtick
from gridtick.testing import VirtualTime

MS = 1_000_000


@pytest.mark.asyncio
async def test_phase_rule(virtual_time: VirtualTime) -> None:
    """Added at 5.3 ms, paused 12.5-16.5 ms, re-timed at 20.5 ms: every run on the epoch's grid."""
    sched = virtual_time.scheduler()
    sched.add_cyclic(lambda: None, period_ns=1 * MS, name="fast")
    starts: list[float] = []  # ms after the epoch

    def poll(cycle: gridtick.Cycle) -> None:
        starts.append((cycle.start_ns - epoch) / MS)

    async with sched:
        epoch = sched.epoch_ns
        assert epoch is not None

        async def at(ms: float) -> None:
            await virtual_time.advance_to(epoch + round(ms * MS))

        await at(5.3)
        sched.add_cyclic(poll, period_ns=2 * MS, name="poll")  # first slot after 5.3: 6
        await at(12.5)
        sched.pause("poll")  # 14 and 16 are not run
        await at(16.5)
        sched.resume("poll")  # re-joins its lattice at 18 (no burst), then 20
        await at(20.5)
        sched.reschedule("poll", period_ns=3 * MS)  # first slot of 3k after 20.5: 21
        await at(27.5)
        final = await sched.remove("poll")  # never submitted again

    assert starts == [6, 8, 10, 12, 18, 20, 21, 24, 27]
    assert (final.cycles, final.paused_slots, final.skipped_slots) == (9, 2, 0)
    assert (final.period_ns, final.segment) == (3 * MS, 1)
    assert "poll" not in sched.stats()
