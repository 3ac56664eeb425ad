"""``sched.run_in_thread()``: its own loop and thread, switch interval, stats, stop, signals."""

from __future__ import annotations

import asyncio
import functools
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Literal

import pytest

import gridtick
from gridtick import ConfigurationError, SchedulerStateError, TaskFailedError
from helpers import NullLogger

pytestmark = pytest.mark.realtime

SRC = Path(__file__).resolve().parent.parent / "src"
MS = 1_000_000


def ticking(name: str = "t", **options: object) -> gridtick.Scheduler:
    """A scheduler with one 1 ms task that does nothing."""
    sched = gridtick.Scheduler(logger=NullLogger(), log_window=None, **options)  # type: ignore[arg-type]
    sched.add_cyclic(lambda: None, period_ns=MS, name=name)
    return sched


def run_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("gridtick:")]


@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
def test_runs_on_its_own_loop_and_thread(loop: Literal["asyncio", "uvloop"]) -> None:
    """Tasks run in the run's thread on a loop of its own; join() returns the final stats."""
    seen: set[tuple[int, str]] = set()
    sched = gridtick.Scheduler(logger=NullLogger(), log_window=None)

    def body() -> None:
        seen.add((threading.get_ident(), type(asyncio.get_running_loop()).__module__))

    sched.add_cyclic(body, period_ns=MS, name="t")
    with sched.run_in_thread(loop=loop) as run:
        assert run.running
        assert sched.state is gridtick.SchedulerState.RUNNING
        time.sleep(0.1)
    final = run.join()
    assert len(seen) == 1
    ((ident, module),) = seen
    assert ident != threading.get_ident()
    assert module.split(".")[0] == loop
    assert final["t"].cycles >= 20
    assert final == sched.stats()
    assert not run.running and run_threads() == []
    assert sched.state is gridtick.SchedulerState.CLOSED


def test_switch_interval_shortened_while_running_and_restored() -> None:
    """The process-wide switch interval is the smallest asked for while runs are active."""
    before = sys.getswitchinterval()
    a = ticking("a").run_in_thread()
    assert sys.getswitchinterval() == pytest.approx(200e-6)
    b = ticking("b").run_in_thread(switch_interval=100e-6)
    assert sys.getswitchinterval() == pytest.approx(100e-6)
    b.stop()
    b.join()
    assert sys.getswitchinterval() == pytest.approx(200e-6)
    a.stop()
    a.join()
    assert sys.getswitchinterval() == before
    with ticking().run_in_thread(switch_interval=None):
        assert sys.getswitchinterval() == before


def test_stats_snapshot_is_taken_in_the_loop_thread() -> None:
    """stats() from the service thread is answered by the loop thread, and counts grow."""
    sched = ticking()
    asked_from: list[int] = []
    real = sched.stats

    def recording() -> dict[str, gridtick.TaskStats]:
        asked_from.append(threading.get_ident())
        return real()

    sched.stats = recording  # type: ignore[method-assign]
    with sched.run_in_thread() as run:
        time.sleep(0.05)
        first = run.stats()["t"].cycles
        time.sleep(0.05)
        second = run.stats()["t"].cycles
    assert 0 < first < second
    loop_thread = {i for i in asked_from if i != threading.get_ident()}
    assert len(asked_from) >= 2 and len(loop_thread) == 1
    assert run.stats() == run.join()  # after the end: the final statistics


def test_stats_hammered_from_threads_stay_consistent() -> None:
    """Four threads reading stats() as fast as they can: counts never go back, all accounted."""
    sched = gridtick.Scheduler(logger=NullLogger(), log_window=None)
    runs = [0] * 20

    def body(i: int) -> None:
        runs[i] += 1

    for i in range(20):
        sched.add_cyclic(functools.partial(body, i), period_ns=MS, name=f"t{i}")
    errors: list[BaseException] = []
    stop = threading.Event()
    reads = [0]

    with sched.run_in_thread() as run:

        def reader() -> None:
            last = 0
            try:
                while not stop.is_set():
                    cycles = run.stats()["t0"].cycles
                    assert cycles >= last
                    last = cycles
                    reads[0] += 1
            except BaseException as exc:
                errors.append(exc)

        readers = [threading.Thread(target=reader) for _ in range(4)]
        for r in readers:
            r.start()
        time.sleep(0.5)
        stop.set()
        for r in readers:
            r.join()
    final = run.join()
    assert errors == []
    assert reads[0] > 50
    for i, s in enumerate(final.values()):  # every run accounted once, in every series
        assert s.cycles == runs[i] == s.lateness.count == s.exec_time.count
        assert s.jitter.count == s.cycles - 1


def test_stats_times_out_when_the_loop_thread_is_blocked() -> None:
    """A loop blocked in a task cannot answer: stats() raises TimeoutError, naming it."""
    blocked = threading.Event()

    def body() -> None:
        if not blocked.is_set():
            blocked.set()
            time.sleep(0.5)

    sched = gridtick.Scheduler(logger=NullLogger(), log_window=None)
    sched.add_cyclic(body, period_ns=MS, name="t")
    with sched.run_in_thread() as run:
        assert blocked.wait(2)
        with pytest.raises(TimeoutError, match=r"^scheduler 'scheduler'.s loop thread did not"):
            run.stats(timeout=0.1)
        assert run.stats(timeout=2)["t"].cycles >= 1


def test_realtime_options_apply_to_the_run_thread() -> None:
    """cpus= pins the run's thread and priority= gives it SCHED_FIFO; the caller keeps its own."""
    mine = (os.sched_getaffinity(0), os.sched_getscheduler(0))
    cpu = max(mine[0])
    seen: list[tuple[set[int], int]] = []
    sched = gridtick.Scheduler(logger=NullLogger(), log_window=None, cpus=[cpu], priority=10)
    sched.add_cyclic(
        lambda: seen.append((os.sched_getaffinity(0), os.sched_getscheduler(0))),
        period_ns=MS,
        name="t",
    )
    try:
        run = sched.run_in_thread(duration=0.02)
    except gridtick.RealtimeError:  # not permitted here: refused at start, thread gone
        assert run_threads() == []
    else:
        run.join()
        assert seen and all(s == ({cpu}, os.SCHED_FIFO) for s in seen)
    assert (os.sched_getaffinity(0), os.sched_getscheduler(0)) == mine


def test_realtime_refused_raises_at_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """SCHED_FIFO refused: run_in_thread() raises RealtimeError, no thread, interval restored."""

    def refuse(*args: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    before = sys.getswitchinterval()
    sched = ticking(priority=10)
    with pytest.raises(gridtick.RealtimeError, match=r"^`priority` 10 needs permission"):
        sched.run_in_thread()
    assert run_threads() == []
    assert sys.getswitchinterval() == before
    assert sched.state is gridtick.SchedulerState.FAILED


def test_bad_options_leave_nothing_behind() -> None:
    """Bad loop, switch interval or duration: ConfigurationError, nothing started or changed."""
    before = sys.getswitchinterval()
    sched = ticking()
    with pytest.raises(ConfigurationError, match=r'^`loop` must be "auto", "asyncio" or "uvloop"'):
        sched.run_in_thread(loop="trio")
    with pytest.raises(
        ConfigurationError, match=r"^`switch_interval` must be positive \(got 0\)$"
    ):
        sched.run_in_thread(switch_interval=0)
    with pytest.raises(
        ConfigurationError, match=r"^`switch_interval` must be at least 1 µs \(got 1e-07\)$"
    ):
        sched.run_in_thread(switch_interval=1e-7)
    with pytest.raises(ConfigurationError, match=r"^`duration` must be positive \(got -1\)$"):
        sched.run_in_thread(duration=-1)
    with pytest.raises(TypeError):
        sched.run_in_thread(bogus=1)
    assert run_threads() == [] and sys.getswitchinterval() == before
    assert sched.state is gridtick.SchedulerState.CREATED
    sched.run_in_thread(duration=0.01).join()  # still runnable


def test_starting_twice_is_a_state_error() -> None:
    """A second run_in_thread() (or entering the ThreadRun twice) raises SchedulerStateError."""
    sched = ticking()
    with sched.run_in_thread() as run:
        with pytest.raises(
            SchedulerStateError, match=r"^run_in_thread\(\) needs a scheduler that has not run yet"
        ):
            sched.run_in_thread()
        with pytest.raises(SchedulerStateError, match=r"single-use context manager"), run:
            pass
        assert run.running
    with pytest.raises(SchedulerStateError, match=r"\(state is closed\)"):
        sched.run_in_thread()


def test_scheduler_error_reraised_by_join_and_exit() -> None:
    """A task with on_fault='stop' fails: join() and the with-exit raise TaskFailedError."""

    def boom() -> None:
        raise RuntimeError("boom")

    for use_with in (False, True):
        sched = gridtick.Scheduler(logger=NullLogger(), log_window=None)
        sched.add_cyclic(boom, period_ns=MS, name="t", on_fault="stop")
        if use_with:
            with pytest.raises(TaskFailedError, match=r"^task 't' failed"), sched.run_in_thread():
                time.sleep(0.2)
        else:
            run = sched.run_in_thread()
            with pytest.raises(TaskFailedError, match=r"^task 't' failed"):
                run.join(timeout=5)
            with pytest.raises(TaskFailedError):  # every time
                run.join()
    assert run_threads() == []


def test_join_timeout_and_duration() -> None:
    """join(timeout) raises TimeoutError while running; duration= ends the run by itself."""
    run = ticking().run_in_thread(duration=0.2)
    with pytest.raises(TimeoutError, match=r"still running after join\(timeout=0.01\)"):
        run.join(timeout=0.01)
    final = run.join(timeout=5)
    assert 100 <= final["t"].cycles + final["t"].skipped_slots <= 201


@pytest.mark.asyncio
async def test_async_context_and_stop_from_the_service_loop() -> None:
    """async with: the service loop keeps running; a signal handler on it stops the run."""
    sched = ticking()
    loop = asyncio.get_running_loop()
    async with sched.run_in_thread() as run:
        loop.add_signal_handler(signal.SIGUSR1, run.stop)
        try:
            await asyncio.sleep(0.05)
            os.kill(os.getpid(), signal.SIGUSR1)
            final = await asyncio.wait_for(run.wait(), 5)
        finally:
            loop.remove_signal_handler(signal.SIGUSR1)
        assert not run.running
    assert final["t"].cycles >= 10


HARNESS = """
import asyncio, os, signal, sys, time
# Ctrl-C as in a terminal, even when this test runs where SIGINT is ignored (a background job)
signal.signal(signal.SIGINT, signal.default_int_handler)
import structlog
structlog.configure(processors=[structlog.processors.JSONRenderer()])
import gridtick
sched = gridtick.Scheduler(log_window=None)
sched.add_cyclic(lambda: None, period=0.001, name="t")
"""


def run_harness(body: str, *, interrupt: bool) -> subprocess.CompletedProcess[str]:
    """Run HARNESS + body in a child Python; SIGINT it once it prints 'ready'."""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    code = HARNESS + textwrap.dedent(body)
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert proc.stdout is not None
    lines: list[str] = []
    if interrupt:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            # the run's thread logs too: "ready" may share its line with an event
            if "ready" in line or not line:
                break
        time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    return subprocess.CompletedProcess(proc.args, proc.returncode, "".join(lines) + out, err)


@pytest.mark.parametrize(
    "body",
    [
        pytest.param(
            """
            try:
                with sched.run_in_thread() as run:
                    print("ready", flush=True)
                    run.join()
            except KeyboardInterrupt:
                print("cycles", run.join()["t"].cycles, flush=True)
            """,
            id="sync",
        ),
        pytest.param(
            """
            async def main():
                async with sched.run_in_thread() as run:
                    print("ready", flush=True)
                    await asyncio.sleep(60)
            try:
                asyncio.run(main())
            except KeyboardInterrupt:
                print("cycles", sched.stats()["t"].cycles, flush=True)
            """,
            id="async",
        ),
    ],
)
def test_sigint_in_the_main_thread_stops_the_run_cleanly(body: str) -> None:
    """Ctrl-C in the main thread leaves the block: the run stops cleanly, stats are final."""
    result = run_harness(body, interrupt=True)
    assert result.returncode == 0, result.stderr
    assert '"reason": "stopped"' in result.stdout and "scheduler_stopped" in result.stdout
    cycles = int(result.stdout.split("cycles ")[1].split()[0])
    assert cycles >= 50


def test_run_left_active_is_stopped_at_interpreter_exit() -> None:
    """A run never stopped by its owner is stopped and joined at exit; the exit does not hang."""
    result = run_harness(
        """
        run = sched.run_in_thread()
        time.sleep(0.1)
        """,
        interrupt=False,
    )
    assert result.returncode == 0, result.stderr
    assert '"reason": "stopped"' in result.stdout
