"""A child process for the replica tests: one scheduler with ``Local`` on a shared directory.

``python tests/replica_children.py PATH OUT PERIOD_MS TASKS``: each start of a "one" task
appends ``task slot fence pid`` to OUT (one line, flushed); prints ``running <member>``
once the scheduler runs. SIGTERM stops it cleanly (``gridtick.run``).
"""

from __future__ import annotations

import os
import sys

import gridtick
from gridtick import Cycle
from gridtick.replicas import Local


class _Quiet:
    def bind(self, **_: object) -> _Quiet:
        return self

    def _drop(self, *_: object, **__: object) -> None:
        pass

    debug = info = warning = error = exception = _drop


def main() -> None:
    path, out, period_ms, tasks = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    period = period_ms * 1_000_000
    sink = open(out, "a", buffering=1)  # noqa: SIM115 - open for the process's life
    pid = os.getpid()
    sched = gridtick.Scheduler(
        replicas=Local(path), align=True, name="svc", log_window=None, logger=_Quiet()
    )
    for i in range(tasks):

        def poll(cycle: Cycle, name: str = f"dev{i}") -> None:
            sink.write(f"{name} {cycle.nominal_ns // period} {cycle.fence} {pid}\n")

        sched.add_cyclic(poll, period_ns=period, name=f"dev{i}", placement="one")

    @sched.cyclic(period_ns=period, name="ready")
    def ready(cycle: Cycle) -> None:
        if cycle.index == 0:
            stats = sched.replica_stats()
            print(f"running {stats.replica if stats else ''}", flush=True)

    gridtick.run(sched, loop="asyncio")


if __name__ == "__main__":
    main()
