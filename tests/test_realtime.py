"""Real timer, real time: GRID holds the grid, LEGACY drifts (few, tolerant bounds)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest

import gridtick
from gridtick import DispatchMode
from helpers import loop_factories

pytestmark = pytest.mark.realtime


@pytest.mark.parametrize("factory", loop_factories())
def test_grid_holds_and_legacy_drifts(factory: Callable[[], asyncio.AbstractEventLoop]) -> None:
    """1 ms, GRID for 2 s then LEGACY for 1 s: GRID's slope ~0, LEGACY's clearly positive.

    Not side by side: in one loop, the GRID timerfd's wakes would also serve
    LEGACY's timer early and hide most of its drift.
    """
    grid = gridtick.Scheduler(name="grid", log_window=None)
    legacy = gridtick.Scheduler(name="legacy", mode=DispatchMode.LEGACY, log_window=None)

    async def noop() -> None:
        pass

    grid.add_cyclic(noop, period=0.001, name="t")
    legacy.add_cyclic(noop, period=0.001, name="t")

    async def main() -> None:
        await grid.run(duration=2.0)
        await legacy.run(duration=1.0)

    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(main())
    g, lg = grid.stats()["t"], legacy.stats()["t"]
    assert 1900 <= g.cycles + g.skipped_slots <= 2000  # slots before a late first run do not count
    assert abs(g.drift_ns_per_cycle) < 5_000  # generous: a host stall late in the run tilts it
    assert g.lateness.p50_ns < 2_000_000
    assert lg.drift_ns_per_cycle > 1_000
    assert lg.last_lateness_ns is not None and lg.last_lateness_ns > 1_000_000  # and keeps it
