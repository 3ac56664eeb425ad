"""A replica in a process of its own: a realtime scheduler with "one" tasks on Etcd or Redis.

``python scheduler_child.py KIND ENDPOINT GROUP MEMBER TASKS PERIOD TTL DURATION``: prints
``start <task> <nominal_ns> <fence> <member>`` at every start of a task and runs for DURATION
seconds (or until killed).
"""

from __future__ import annotations

import asyncio
import logging
import sys

import structlog

import gridtick
from gridtick import replicas


def main(argv: list[str]) -> None:
    kind, endpoint, group, member, tasks, period, ttl, duration = argv
    coordinator = (
        replicas.Etcd(endpoint, ttl=ttl, prefix="test/")
        if kind == "etcd"
        else replicas.Redis(endpoint, ttl=ttl, prefix="test:")
    )
    logger = structlog.wrap_logger(
        structlog.ReturnLogger(),
        wrapper_class=structlog.make_filtering_bound_logger(logging.CRITICAL),
    )
    sched = gridtick.Scheduler(
        name=group,
        timebase="realtime",
        replicas=coordinator,
        replica_id=member,
        logger=logger,
        log_window=None,
    )
    for i in range(int(tasks)):

        def body(cycle: gridtick.Cycle, name: str = f"t{i}") -> None:
            print(f"start {name} {cycle.nominal_ns} {cycle.fence} {member}", flush=True)

        sched.add_cyclic(body, period=period, name=f"t{i}", placement="one")
    asyncio.run(sched.run(duration=float(duration)))


if __name__ == "__main__":
    main(sys.argv[1:9])
