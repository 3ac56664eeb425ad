"""Targets for ``gridtick.Worker`` tests, imported by the worker process (tests/ is on its path).

Each ``build`` takes the image (or None) and returns a scheduler, or fails in a
way a test wants to see.
"""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import structlog

import gridtick

MS = 1_000_000


def ticking(image: object, *, period_ns: int = MS, tasks: int = 1, **options: Any) -> Any:
    """``tasks`` plain tasks of ``period_ns`` that do nothing."""
    sched = gridtick.Scheduler(name="child", **{"log_window": None, **options})
    for i in range(tasks):
        sched.add_cyclic(lambda: None, period_ns=period_ns, name=f"t{i}")
    return sched


def logging(image: object) -> gridtick.Scheduler:
    """Logs from the build, then a task that fails once and logs an unpicklable value."""
    log = structlog.get_logger("user")
    log.info("built", answer=42, ratio=0.5, tags=["a", "b"])
    sched = gridtick.Scheduler(name="child", log_window=0.05)
    runs = [0]

    def body() -> None:
        runs[0] += 1
        if runs[0] == 3:
            log.warning("odd_value", thing=lambda: None)
            raise ValueError("third run")

    sched.add_cyclic(body, period_ns=MS, name="t")
    return sched


def raising(image: object) -> gridtick.Scheduler:
    """The build raises."""
    raise RuntimeError("no controller today")


def not_a_scheduler(image: object) -> object:
    """Returns the wrong thing."""
    return {"not": "a scheduler"}


def bad_period(image: object) -> gridtick.Scheduler:
    """A registration error inside the build."""
    sched = gridtick.Scheduler()
    sched.add_cyclic(lambda: None, period=-1, name="t")
    return sched


def refused_fifo(image: object) -> gridtick.Scheduler:
    """As on a host without permission for SCHED_FIFO: the OS refuses it."""

    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    os.sched_setscheduler = refuse  # type: ignore[assignment]  # this child only
    return ticking(image)


def fail_after(image: object, *, runs: int = 20, marker: str | None = None) -> gridtick.Scheduler:
    """A task with on_fault="stop" that fails on its ``runs``-th run.

    With ``marker`` (a file path), only the first child fails: it creates the file.
    """
    sched = gridtick.Scheduler(name="child", log_window=None)
    count = [0]
    fail = marker is None or not os.path.exists(marker)
    if marker is not None and fail:
        open(marker, "w").close()

    def body() -> None:
        count[0] += 1
        if fail and count[0] == runs:
            raise RuntimeError(f"failed on run {runs}")

    sched.add_cyclic(body, period_ns=MS, name="t", on_fault="stop")
    return sched


def kill_self_after(image: object, *, runs: int = 20) -> gridtick.Scheduler:
    """A task that SIGKILLs its own process on its ``runs``-th run (a hard crash)."""
    sched = gridtick.Scheduler(name="child", log_window=None)
    count = [0]

    def body() -> None:
        count[0] += 1
        if count[0] == runs:
            os.kill(os.getpid(), signal.SIGKILL)

    sched.add_cyclic(body, period_ns=MS, name="t")
    return sched


def slow_build(image: object, *, seconds: float = 60.0) -> gridtick.Scheduler:
    """A build that takes ``seconds``."""
    time.sleep(seconds)
    return ticking(image)


def where(image: object) -> gridtick.Scheduler:
    """A task that logs, once, the policy and CPUs of the thread it runs in."""
    sched = gridtick.Scheduler(name="child", log_window=None)
    log = structlog.get_logger("user")
    seen = [False]

    def body() -> None:
        if not seen[0]:
            seen[0] = True
            log.info(
                "where",
                policy=os.sched_getscheduler(0),
                priority=os.sched_getparam(0).sched_priority,
                cpus=sorted(os.sched_getaffinity(0)),
            )

    sched.add_cyclic(body, period_ns=MS, name="t")
    return sched


def blocking(image: object) -> gridtick.Scheduler:
    """A task whose second run blocks the loop for 30 s (the child cannot hear a stop)."""
    sched = gridtick.Scheduler(name="child", log_window=None)
    runs = [0]

    def body() -> None:
        runs[0] += 1
        if runs[0] == 2:
            time.sleep(30)

    sched.add_cyclic(body, period_ns=MS, name="t")
    return sched


def image_loop(image: Any, *, die_after: int | None = None) -> gridtick.Scheduler:
    """A 1 ms task reading ``setpoint`` from the image and writing ``measured``, ``count``.

    With ``die_after``, the first child SIGKILLs itself on that run (if ``count`` shows
    no earlier child got that far).
    """
    sched = gridtick.Scheduler(name="child", log_window=None)
    runs = [0]
    inputs, outputs = image.inputs, image.outputs
    first = outputs.snapshot().count == 0

    def body() -> None:
        runs[0] += 1
        setpoint = inputs.snapshot().setpoint
        outputs.write(measured=2 * setpoint, count=runs[0], pid=os.getpid())
        if die_after is not None and first and runs[0] == die_after:
            os.kill(os.getpid(), signal.SIGKILL)

    sched.add_cyclic(body, period_ns=MS, name="t")
    return sched


def heap_report(image: Any) -> gridtick.Scheduler:
    """A 1 ms task writing the collector's state into the image: frozen objects, enabled."""
    import gc

    sched = gridtick.Scheduler(name="child", log_window=None)
    outputs = image.outputs

    def body() -> None:
        outputs.write(frozen=gc.get_freeze_count(), enabled=gc.isenabled(), pid=os.getpid())

    sched.add_cyclic(body, period_ns=MS, name="t")
    return sched


def noop() -> None:
    """A task body for ``Worker.add_cyclic`` by import path."""


NOT_CALLABLE = 42
"""An import path to something that is no task body."""


def make_writer(image: Any, *, value: float) -> Any:
    """A task factory: the body writes ``value`` and the run count to the image's outputs."""
    outputs = image.outputs
    runs = [0]

    def writer() -> None:
        runs[0] += 1
        outputs.write(measured=value, count=runs[0], pid=os.getpid())

    return writer


def held(image: Any) -> gridtick.Scheduler:
    """``t`` blocks the child's loop while the input ``go`` is False (output ``holding``)."""
    sched = gridtick.Scheduler(name="child", log_window=None)
    inputs, outputs = image.inputs, image.outputs

    def body() -> None:
        if inputs.snapshot().go:
            return
        outputs.write(holding=True)
        while not inputs.snapshot().go:
            time.sleep(0.001)
        outputs.write(holding=False)

    sched.add_cyclic(body, period_ns=10 * MS, name="t")
    sched.add_cyclic(lambda: None, period_ns=10 * MS, name="u")
    return sched


def replica(image: object, *, path: str, out: str, period_ns: int = 20 * MS) -> Any:
    """A replica of the set "svc" on ``Local(path)``: a "one" task that appends its
    ``slot fence pid`` to ``out`` at each start."""
    from gridtick.replicas import Local

    sched = gridtick.Scheduler(name="svc", replicas=Local(path), align=True, log_window=None)
    sink = open(out, "a", buffering=1)  # noqa: SIM115 - open for the process's life
    pid = os.getpid()

    def poll(cycle: gridtick.Cycle) -> None:
        sink.write(f"{cycle.nominal_ns // period_ns} {cycle.fence} {pid}\n")

    sched.add_cyclic(poll, period_ns=period_ns, name="poll", placement="one")
    return sched
