"""``gridtick.Worker``: a scheduler in a child process, supervised, streamed, logged, reaped."""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import os
import pickle
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, ClassVar, Literal

import pytest
import structlog

import gridtick
from gridtick import (
    ConfigurationError,
    SchedulerState,
    SchedulerStateError,
    SignatureError,
    WorkerFailedError,
)
from gridtick.testing import VirtualTime
from helpers import NullLogger

pytestmark = pytest.mark.realtime

TESTS = Path(__file__).resolve().parent
SRC = TESTS.parent / "src"
MS = 1_000_000


class Capture:
    """A structlog-shaped logger that keeps ``(level, event, fields)``."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict[str, Any]]] = []

    def bind(self, **_: object) -> Capture:
        return self

    def _log(self, level: str, event: str, fields: dict[str, Any]) -> None:
        self.events.append((level, event, fields))

    def debug(self, event: str, **fields: Any) -> None:
        self._log("debug", event, fields)

    def info(self, event: str, **fields: Any) -> None:
        self._log("info", event, fields)

    def warning(self, event: str, **fields: Any) -> None:
        self._log("warning", event, fields)

    def error(self, event: str, **fields: Any) -> None:
        self._log("error", event, fields)

    def critical(self, event: str, **fields: Any) -> None:
        self._log("critical", event, fields)

    def named(self, event: str) -> list[dict[str, Any]]:
        return [fields for _, name, fields in self.events if name == event]


def gone(pid: int) -> bool:
    """No such process, or only its zombie left (reaped by whoever its parent is now)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def reaped(pid: int) -> bool:
    """Our child ``pid`` has been waited for (no zombie of ours)."""
    try:
        os.waitpid(pid, os.WNOHANG)
    except ChildProcessError:
        return True
    return False


def nothing_left() -> None:
    """No worker process and no supervisor thread of ours remain."""
    assert multiprocessing.active_children() == []
    assert [t for t in threading.enumerate() if t.name.startswith("gridtick-worker:")] == []


@pytest.mark.asyncio
@pytest.mark.parametrize("loop", ["asyncio", "uvloop"])
async def test_runs_in_a_child_and_streams_fresh_stats(loop: Literal["asyncio", "uvloop"]) -> None:
    """The child dispatches; stats() is a fresh snapshot; stop() ends it cleanly and reaps it."""
    log = Capture()
    worker = gridtick.Worker("worker_targets:ticking", kwargs={"tasks": 2}, logger=log, loop=loop)
    assert worker.stats() == {} and worker.state is SchedulerState.CREATED
    async with worker:
        assert worker.state is SchedulerState.RUNNING
        pid = worker.pid
        assert pid is not None and pid != os.getpid()
        ages, cycles = [], []
        await asyncio.sleep(0.15)
        for _ in range(8):  # about 1 s: several snapshots even when load stretches them
            await asyncio.sleep(0.1)
            ages.append(time.monotonic_ns() - worker.stats_ns)
            cycles.append(worker.stats()["t0"].cycles)
    assert set(worker.stats()) == {"t0", "t1"}
    assert max(ages) < 600 * MS  # every 100 ms, stretched when a snapshot costs more (load)
    assert cycles == sorted(cycles) and cycles[-1] > cycles[0] > 0
    final = worker.stats()["t0"]
    assert final.cycles >= cycles[-1] and isinstance(final, gridtick.TaskStats)
    assert worker.state is SchedulerState.CLOSED and worker.failed is None
    assert reaped(pid) and gone(pid)
    nothing_left()
    stopped = log.named("worker_stopped")
    assert len(stopped) == 1 and stopped[0]["exitcode"] == 0
    assert stopped[0]["reason"] == "stopped" and stopped[0]["worker_pid"] == pid
    assert stopped[0]["stats_snapshots"] >= 2  # ~1.1 s at most 600 ms apart (above)
    started = log.named("scheduler_started")
    assert [s["loop"] for s in started] == [loop]


@pytest.mark.asyncio
async def test_child_events_are_forwarded_to_the_parent_logger() -> None:
    """Events keep their names, levels and fields, with worker= and the child's pid."""
    log = Capture()
    async with gridtick.Worker("worker_targets:logging", logger=log, name="ctl") as worker:
        pid = worker.pid
        await asyncio.sleep(0.3)
    built = log.named("built")
    assert built == [{"answer": 42, "ratio": 0.5, "tags": ["a", "b"], "pid": pid, "worker": "ctl"}]
    started = log.named("scheduler_started")
    assert len(started) == 1 and started[0]["scheduler"] == "child"
    assert started[0]["pid"] == pid and started[0]["worker"] == "ctl"
    assert isinstance(started[0]["epoch_ns"], int)
    failed = log.named("task_failed")
    assert len(failed) == 1 and failed[0]["task"] == "t" and failed[0]["index"] == 2
    assert "ValueError: third run" in failed[0]["exception"]
    levels = {name: level for level, name, _ in log.events}
    assert levels["task_failed"] == "error" and levels["odd_value"] == "warning"
    assert log.named("odd_value")[0]["thing"].startswith("<function")  # unpicklable: repr
    assert log.named("cycle_window") and all(
        w["worker"] == "ctl" for w in log.named("cycle_window")
    )
    assert log.named("scheduler_stopped")[0]["pid"] == pid
    assert log.named("worker_started")[0]["pid"] == os.getpid()


def test_one_log_and_one_audit_cover_parent_and_worker(tmp_path: Path) -> None:
    """A scheduler here and one in a worker write one JSON log; audit sees both, exit 0."""
    path = tmp_path / "both.log"
    code = f"""
import asyncio, sys
sys.path.insert(0, {str(TESTS)!r})
import structlog, gridtick
out = open({str(path)!r}, "w")
log = structlog.wrap_logger(
    structlog.PrintLogger(out),
    processors=[structlog.processors.add_log_level, structlog.processors.JSONRenderer()],
)
async def main():
    sched = gridtick.Scheduler(name="service", logger=log, log_window=0.1)
    sched.add_cyclic(lambda: None, period=0.002, name="api_poll")
    async with sched, gridtick.Worker("worker_targets:ticking", logger=log,
                                      kwargs={{"log_window": 0.1}}):
        await asyncio.sleep(0.6)
if __name__ == "__main__":
    asyncio.run(main())
"""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=60)
    events = [json.loads(line) for line in path.read_text().splitlines()]
    pids = {e["pid"] for e in events if e["event"] == "scheduler_started"}
    assert len(pids) == 2
    result = subprocess.run(
        # timing is not the point here (a short run on a busy host): accounting is
        [
            sys.executable,
            "-m",
            "gridtick",
            "audit",
            str(path),
            "--json",
            "-",
            "--max-drift",
            "1e9",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout)
    tasks = {(t["scheduler"], t["task"]) for t in report["tasks"]}
    assert tasks == {("service", "api_poll"), ("child", "t0")}
    assert {t["pid"] for t in report["tasks"]} == pids
    assert all(t["slot_accounting"]["status"] == "ok" for t in report["tasks"])
    # the worker's windows carry their histograms through the pipe: exact percentiles
    assert all(not t["lateness_ns"]["p99_upper_bound"] for t in report["tasks"])


@pytest.mark.asyncio
async def test_failure_in_the_child_raises_with_its_traceback() -> None:
    """A task's on_fault='stop' failure: wait() raises WorkerFailedError with the traceback."""
    log = Capture()
    worker = gridtick.Worker("worker_targets:fail_after", logger=log)
    await worker.start()
    pid = worker.pid
    with pytest.raises(
        WorkerFailedError,
        match=r"^worker 'worker_targets:fail_after' \(pid \d+\) failed: TaskFailedError",
    ) as info:
        await asyncio.wait_for(worker.wait(), 10)
    error = info.value
    assert error.exitcode == 1 and error.traceback is not None
    assert "RuntimeError: failed on run 20" in error.traceback
    assert "worker_targets.py" in error.traceback
    assert any("Traceback in the worker process" in n for n in error.__notes__)
    assert worker.failed is error and worker.state is SchedulerState.FAILED
    with pytest.raises(WorkerFailedError):  # and again, from stop()
        await worker.stop()
    assert pid is not None and reaped(pid)
    assert log.named("worker_failed")[0]["exitcode"] == 1
    nothing_left()


@pytest.mark.asyncio
async def test_killed_child_is_a_failure_raised_at_exit() -> None:
    """A child killed from outside: the context exit raises WorkerFailedError (SIGKILL)."""
    with pytest.raises(WorkerFailedError, match=r"was killed by SIGKILL$") as info:
        async with gridtick.Worker("worker_targets:ticking", logger=NullLogger()) as worker:
            pid = worker.pid
            assert pid is not None
            os.kill(pid, signal.SIGKILL)
            for _ in range(100):
                if worker.failed is not None:
                    break
                await asyncio.sleep(0.02)
            assert isinstance(worker.failed, WorkerFailedError)
    assert info.value.exitcode == -signal.SIGKILL and info.value.traceback is None
    assert reaped(pid)
    nothing_left()


@pytest.mark.asyncio
async def test_restart_on_failure_then_runs_on(tmp_path: Path) -> None:
    """restart='on-failure': the failed child is replaced, counted and logged."""
    log = Capture()
    worker = gridtick.Worker(
        "worker_targets:fail_after",
        kwargs={"runs": 10, "marker": str(tmp_path / "failed-once")},
        restart="on-failure",
        backoff=0.05,
        logger=log,
    )
    await worker.start()
    first = worker.pid
    for _ in range(300):
        if worker.restarts and worker.pid != first and worker.stats().get("t"):
            break
        await asyncio.sleep(0.02)
    assert worker.restarts == 1 and worker.pid != first
    assert worker.state is SchedulerState.RUNNING
    await asyncio.sleep(0.15)
    assert worker.stats()["t"].cycles > 10  # the new child runs past where the old one failed
    await worker.stop()
    assert worker.failed is None and worker.state is SchedulerState.CLOSED
    restarted = log.named("worker_restarted")
    assert [(r["restarts"], r["backoff_ns"]) for r in restarted] == [(1, 50 * MS)]
    assert restarted[0]["worker_pid"] == worker.pid
    assert first is not None and reaped(first)
    nothing_left()


@pytest.mark.asyncio
async def test_restart_limit_and_exponential_backoff() -> None:
    """A child that always crashes: back-off doubles, and after max_restarts it fails."""
    log = Capture()
    worker = gridtick.Worker(
        "worker_targets:kill_self_after",
        kwargs={"runs": 5},
        restart="on-failure",
        max_restarts=2,
        backoff=0.02,
        logger=log,
    )
    await worker.start()
    with pytest.raises(
        WorkerFailedError, match=r"killed by SIGKILL \(gave up after 2 restarts\)$"
    ):
        await asyncio.wait_for(worker.wait(), 20)
    assert worker.restarts == 2
    assert [r["backoff_ns"] for r in log.named("worker_restarted")] == [20 * MS, 40 * MS]
    assert len(log.named("worker_failed")) == 3
    nothing_left()


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("target", "options", "error", "message"),
    [
        (
            "no_such_module:build",
            {},
            ConfigurationError,
            r"^`target` 'no_such_module:build' could not be imported in the worker process: "
            r"ModuleNotFoundError: No module named 'no_such_module'\n",
        ),
        (
            "worker_targets:no_such_function",
            {},
            ConfigurationError,
            r"^`target` 'worker_targets:no_such_function' could not be imported .*AttributeError",
        ),
        (
            "worker_targets:not_a_scheduler",
            {},
            SignatureError,
            r"^`target` 'worker_targets:not_a_scheduler' must return a gridtick.Scheduler "
            r"\(got dict\)$",
        ),
        (
            "worker_targets:bad_period",
            {},
            ConfigurationError,
            r"^`period` must be positive \(got -1\)\nTraceback in the worker process:\n",
        ),
        (
            "worker_targets:raising",
            {},
            WorkerFailedError,
            r"^worker 'worker_targets:raising' \(pid \d+\) failed: `target` "
            r"'worker_targets:raising' raised RuntimeError\('no controller today'\) while "
            r"building the scheduler\n",
        ),
        (
            "worker_targets:refused_fifo",
            {"priority": 10},
            gridtick.RealtimeError,
            r"^`priority` 10 needs permission for SCHED_FIFO",
        ),
        (
            "worker_targets:slow_build",
            {"start_timeout": 0.5},
            WorkerFailedError,
            r"did not start within 0.5 s and was killed$",
        ),
    ],
)
async def test_failed_start_raises_in_the_parent_with_the_child_gone(
    target: str, options: dict[str, Any], error: type[Exception], message: str
) -> None:
    """A start that fails raises the matching error from start(); no process or thread stays."""
    worker = gridtick.Worker(target, logger=NullLogger(), **options)
    with pytest.raises(error, match=message):
        await worker.start()
    assert worker.state is SchedulerState.FAILED
    assert worker.pid is None  # it never dispatched
    nothing_left()
    with pytest.raises(SchedulerStateError, match=r"^start\(\) needs a worker that has not"):
        await worker.start()


def test_bad_arguments_are_refused_before_anything_starts() -> None:
    """Bad options and arguments that cannot be pickled: ConfigurationError, nothing started."""
    cases: list[tuple[dict[str, Any], str]] = [
        (
            {"target": "worker_targets.ticking"},
            r"^`target` must be an import path 'package.module:callable' "
            r"\(got 'worker_targets.ticking'\)$",
        ),
        ({"target": 42}, r"^`target` must be an import path"),
        ({"restart": "always"}, r'^`restart` must be "never" or "on-failure" \(got \'always\'\)$'),
        ({"max_restarts": -1}, r"^`max_restarts` must be an int >= 0 \(got -1\)$"),
        ({"priority": 1000}, r"^`priority` must be an int in \["),
        ({"cpus": [10_000]}, r"^`cpus` must be a non-empty subset"),
        ({"loop": "trio"}, r'^`loop` must be "auto", "asyncio" or "uvloop"'),
        ({"backoff": 0}, r"^`backoff` must be positive \(got 0\)$"),
        ({"stats_interval": -1}, r"^`stats_interval` must be positive"),
        (
            {"kwargs": {"f": lambda: None}},
            r"^`kwargs` must be picklable to be sent to the worker process",
        ),
        (
            {"image": threading.Lock()},
            r"^`image` must be picklable to be sent to the worker process "
            r"\(TypeError: cannot pickle '_thread.lock' object\) \(got <unlocked _thread.lock",
        ),
    ]
    closed = gridtick.ProcessImage(inputs={"x": float}, outputs={"y": float})
    closed.close()
    with pytest.raises(gridtick.ImageError, match=r"^cannot pickle .*: it is closed$"):
        gridtick.Worker("worker_targets:ticking", image=closed)
    for options, message in cases:
        args = {"target": "worker_targets:ticking", **options}
        target = args.pop("target")
        with pytest.raises(ConfigurationError, match=message):
            gridtick.Worker(target, **args)
    nothing_left()


def test_sync_api_from_a_plain_thread_and_duration() -> None:
    """with worker: from plain code; duration= ends the child by itself; wait_sync times out."""
    worker = gridtick.Worker("worker_targets:ticking", duration=0.4, logger=NullLogger())
    with worker:
        with pytest.raises(TimeoutError, match=r"still running after wait_sync\(timeout=0.01\)"):
            worker.wait_sync(timeout=0.01)
        worker.wait_sync(timeout=20)
        assert worker.state is SchedulerState.CLOSED
    stats = worker.stats()["t0"]
    assert 300 <= stats.cycles + stats.skipped_slots <= 401
    nothing_left()


@pytest.mark.asyncio
async def test_stop_kills_a_child_that_does_not_stop(tmp_path: Path) -> None:
    """A child whose loop is blocked is killed after the stop timeout; stop() returns."""
    log = Capture()
    worker = gridtick.Worker("worker_targets:blocking", logger=log)
    await worker.start()
    await asyncio.sleep(0.1)  # its task now blocks the child's loop
    t0 = time.monotonic()
    await worker.stop(timeout=0.3)
    assert 0.25 < time.monotonic() - t0 < 3
    assert worker.state is SchedulerState.CLOSED and worker.failed is None
    assert log.named("worker_stopped")[0]["reason"] == "stop_timeout"
    nothing_left()


@pytest.mark.asyncio
async def test_cancelled_start_leaves_nothing_running() -> None:
    """Cancelling start() while the child builds: the child is killed and reaped."""
    worker = gridtick.Worker("worker_targets:slow_build", logger=NullLogger())
    with pytest.raises(asyncio.TimeoutError):
        await asyncio.wait_for(worker.start(), 0.5)
    for _ in range(100):
        if worker._supervisor.done.done():
            break
        await asyncio.sleep(0.02)
    nothing_left()
    assert worker.state is SchedulerState.CLOSED


@pytest.mark.asyncio
async def test_priority_and_cpus_apply_in_the_child() -> None:
    """priority= and cpus= are applied to the child's loop thread."""
    cpu = max(os.sched_getaffinity(0))
    log = Capture()
    worker = gridtick.Worker("worker_targets:where", priority=10, cpus=[cpu], logger=log)
    try:
        await worker.start()
    except gridtick.RealtimeError:  # not permitted on this host: refused in the parent
        nothing_left()
        return
    await asyncio.sleep(0.1)
    await worker.stop()
    (where,) = log.named("where")
    assert (where["policy"], where["priority"], where["cpus"]) == (os.SCHED_FIFO, 10, [cpu])
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the parent keeps its own


def test_start_twice_and_stop_unstarted() -> None:
    """start twice: SchedulerStateError; a worker never started stops at once, closed."""
    worker = gridtick.Worker("worker_targets:ticking", logger=NullLogger())
    worker.stop_sync()
    assert worker.state is SchedulerState.CLOSED
    with pytest.raises(SchedulerStateError, match=r"\(state is closed\); a worker runs once"):
        worker.start_sync()
    worker = gridtick.Worker("worker_targets:ticking", logger=NullLogger())
    with worker, pytest.raises(SchedulerStateError, match=r"\(state is running\)"):
        worker.start_sync()
    nothing_left()


HARNESS = """
import sys, time
sys.path.insert(0, {tests!r})
import gridtick
class Null:
    def bind(self, **k): return self
    def _drop(self, *a, **k): pass
    debug = info = warning = error = critical = _drop
if __name__ == "__main__":
    worker = gridtick.Worker({target!r}, logger=Null())
    worker._supervisor.death_signal = {death_signal}
    worker.start_sync()
    print(worker.pid, flush=True)
    time.sleep(60)
"""


@pytest.mark.parametrize(
    ("death_signal", "target"),
    [(True, "worker_targets:blocking"), (False, "worker_targets:ticking")],
    ids=["pdeathsig", "pipe-watchdog"],
)
def test_child_never_outlives_its_parent(death_signal: bool, target: str) -> None:
    """SIGKILL the parent: the child goes too.

    PR_SET_PDEATHSIG kills even a child whose loop is blocked (it cannot see the pipe);
    without it, the end of file on the control pipe stops a child that can.
    """
    code = HARNESS.format(tests=str(TESTS), death_signal=death_signal, target=target)
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=env)
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        time.sleep(0.1)  # the blocking target's loop is blocked by now
        assert not gone(child)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 10
        while not gone(child) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert gone(child)
    finally:
        parent.kill()
        parent.wait()
        if parent.stdout is not None:
            parent.stdout.close()


def test_stats_wire_form_round_trips() -> None:
    """The compact form the child sends decodes to equal TaskStats, and is smaller."""
    from gridtick._isolation._worker._child import decode_stats, encode_stats

    vt_stats = {
        "a": gridtick.TaskStats(
            name="a",
            period_ns=MS,
            cycles=3,
            skipped_slots=1,
            overruns=0,
            faults=2,
            lateness=gridtick.Summary(3, -5, 9, 1, 1, 9, 9, 9),
            jitter=gridtick.Summary.empty(),
            exec_time=gridtick.Summary(3, 1, 2, 1, 1, 2, 2, 2),
            drift_ns_per_cycle=0.25,
            last_lateness_ns=9,
            fault_state="faulted",
            consecutive_faults=2,
        )
    }
    wire = encode_stats(vt_stats)
    assert decode_stats(pickle.loads(pickle.dumps(wire))) == vt_stats
    assert len(pickle.dumps(wire)) < len(pickle.dumps(vt_stats))


def test_structlog_untouched_in_the_parent() -> None:
    """Running a worker never configures structlog in the parent."""
    before = structlog.get_config()
    with gridtick.Worker("worker_targets:ticking", logger=NullLogger(), duration=0.05) as worker:
        worker.wait_sync(20)
    assert structlog.get_config() == before


SERVICE = """
import asyncio, signal, sys
# Ctrl-C as in a terminal, even when this test runs where SIGINT is ignored (a background job)
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.path.insert(0, {tests!r})
import structlog
structlog.configure(processors=[structlog.processors.JSONRenderer()])
import gridtick
async def main():
    async with gridtick.Worker("worker_targets:ticking") as worker:
        print("ready=%d" % worker.pid, flush=True)
        await asyncio.sleep(60)
if __name__ == "__main__":
    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        print("interrupted", flush=True)
"""


def test_ctrl_c_to_the_process_group_stops_the_worker_cleanly() -> None:
    """SIGINT to service and child alike (a terminal's Ctrl-C): the parent stops the child."""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    with subprocess.Popen(
        [sys.executable, "-c", SERVICE.format(tests=str(TESTS))],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    ) as service:
        assert service.stdout is not None
        line = service.stdout.readline()
        while line and "ready=" not in line:  # events from the worker share stdout
            line = service.stdout.readline()
        child = int(re.search(r"ready=(\d+)", line).group(1))  # type: ignore[union-attr]
        time.sleep(0.2)
        os.killpg(service.pid, signal.SIGINT)
        out, _ = service.communicate(timeout=20)
    assert service.returncode == 0 and "interrupted" in out
    events = [json.loads(x) for x in out.splitlines() if x.startswith("{") and x.endswith("}")]
    stopped = [e for e in events if e["event"] == "scheduler_stopped"]
    assert stopped and stopped[0]["pid"] == child and stopped[0]["reason"] == "stopped"
    assert [e["exitcode"] for e in events if e["event"] == "worker_stopped"] == [0]
    assert gone(child)


@pytest.mark.asyncio
async def test_stats_stream_is_sliced_and_kept_within_its_cpu_budget() -> None:
    """With costly snapshots the stream yields between tasks and stretches its interval."""
    from gridtick._isolation._worker._child import _stream

    order: list[str] = []

    class Costly:
        """Ten tasks whose rows cost 1 ms of CPU each (more than a slice)."""

        task_names: ClassVar[list[str]] = [f"t{i}" for i in range(10)]

    def costly_row(name: str) -> tuple[Any, ...]:
        order.append("stats")
        end = time.thread_time_ns() + MS
        while time.thread_time_ns() < end:
            pass
        return (name,)

    class Sink:
        def __init__(self) -> None:
            self.sent: list[tuple[Any, ...]] = []

        def send(self, message: tuple[Any, ...]) -> None:
            self.sent.append(message)

    async def ticker() -> None:
        while True:
            await asyncio.sleep(0)
            if order and order[-1] == "stats":
                order.append("tick")

    sink, cpu = Sink(), [0, 0, 0]
    stream = asyncio.ensure_future(_stream(Costly(), 0.01, sink, cpu, costly_row))  # type: ignore[arg-type]
    tick = asyncio.ensure_future(ticker())
    await asyncio.sleep(0.6)
    stream.cancel()
    tick.cancel()
    await asyncio.gather(stream, tick, return_exceptions=True)
    assert len(sink.sent) == 1  # ~10 ms of CPU a snapshot: the next one waits ~1 s, not 10 ms
    assert [row[0] for row in sink.sent[0][2]] == Costly.task_names
    assert cpu[1] == 1 and 10 * MS <= cpu[0] < 30 * MS
    assert order == ["stats", "tick"] * 10  # one task per loop pass, the loop runs between


async def wait_until(condition: Any, timeout: float = 10.0) -> None:
    """Poll ``condition()`` on the running loop until true (fail after ``timeout`` s)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "condition not reached in time"
        await asyncio.sleep(0.005)


@pytest.mark.asyncio
async def test_process_image_inputs_to_child_outputs_to_parent() -> None:
    """The parent writes inputs, the child's task reads them and writes outputs back."""
    image = gridtick.ProcessImage(
        inputs={"setpoint": float}, outputs={"measured": float, "count": int, "pid": int}
    )
    image.inputs.write(setpoint=1.5)
    async with gridtick.Worker("worker_targets:image_loop", image=image, logger=NullLogger()) as w:
        await wait_until(lambda: image.outputs.read()["measured"] == 3.0)
        assert image.outputs.read()["pid"] == w.pid
        image.inputs.write(setpoint=-4.25)
        await wait_until(lambda: image.outputs.read()["measured"] == -8.5)
        count = image.outputs.read()["count"]
        await wait_until(lambda: image.outputs.read()["count"] > count)
    assert image.outputs.read()["measured"] == -8.5  # the segment outlives the child
    assert os.path.exists(f"/dev/shm/{image.name}")
    image.close()
    assert not os.path.exists(f"/dev/shm/{image.name}")  # nothing left behind


@pytest.mark.asyncio
async def test_child_start_up_heap_is_frozen_and_collection_stays_on() -> None:
    """Once dispatching, the child's start-up objects are frozen; automatic collection stays."""
    with gridtick.ProcessImage(
        inputs={}, outputs={"frozen": int, "enabled": bool, "pid": int}
    ) as image:
        async with gridtick.Worker(
            "worker_targets:heap_report", image=image, logger=NullLogger()
        ) as w:
            await wait_until(lambda: image.outputs.read()["pid"] == w.pid)
            report = image.outputs.read()
        assert report["frozen"] > 10_000  # the interpreter, the imports, the scheduler
        assert report["enabled"] is True


@pytest.mark.asyncio
async def test_restarted_child_claims_the_image_outputs_again() -> None:
    """A child killed mid-run drops its writer claim; the restarted one writes outputs."""
    with gridtick.ProcessImage(
        inputs={"setpoint": float}, outputs={"measured": float, "count": int, "pid": int}
    ) as image:
        image.inputs.write(setpoint=1.0)
        worker = gridtick.Worker(
            "worker_targets:image_loop",
            image=image,
            kwargs={"die_after": 20},
            restart="on-failure",
            backoff=0.01,
            logger=NullLogger(),
        )
        async with worker:
            first = worker.pid
            await wait_until(lambda: worker.restarts == 1 and worker.pid != first)
            await wait_until(lambda: image.outputs.read()["pid"] == worker.pid)
            assert image.outputs.read()["measured"] == 2.0
        assert worker.failed is None


def test_worker_left_running_is_stopped_cleanly_at_exit() -> None:
    """A worker its owner never stopped is stopped (not killed) when the interpreter exits."""
    code = f"""
import sys, time
sys.path.insert(0, {str(TESTS)!r})
import structlog
structlog.configure(processors=[structlog.processors.JSONRenderer()])
import gridtick
if __name__ == "__main__":
    gridtick.Worker("worker_targets:ticking").start_sync()
    time.sleep(0.2)
"""
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    result = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    events = [json.loads(x) for x in result.stdout.splitlines() if x.startswith("{")]
    (stopped,) = [e for e in events if e["event"] == "worker_stopped"]
    assert (stopped["reason"], stopped["exitcode"]) == ("stopped", 0)
    assert gone(stopped["worker_pid"])


@pytest.mark.asyncio
async def test_stream_piece_waits_for_room_after_the_wake(virtual_time: VirtualTime) -> None:
    """A stream piece goes at once if it fits before the next tick, else after a wake with room."""
    from gridtick._isolation._worker import _child as _worker_child

    vt = virtual_time
    late: dict[int, int] = {}  # wake latency by expiry (set once the epoch is known)
    vt.wake_latency_ns = lambda expiry: late.get(expiry, 0)
    sched = vt.scheduler(logger=NullLogger(), log_window=None)
    runs: list[int] = []
    sched.add_cyclic(lambda: runs.append(vt.now_ns()), period_ns=MS, name="t")
    run = asyncio.ensure_future(sched.run(duration_ns=20 * MS))
    await vt.settle()
    epoch = sched.epoch_ns  # ticks at epoch + k ms, k >= 1
    late[epoch + 5 * MS] = 600_000
    late.update({epoch + k * MS: 400_000 for k in range(8, 12)})
    went: list[tuple[int, int]] = []  # (when the piece went, from the epoch; runs so far)

    async def piece(need_ns: int) -> None:
        await _worker_child._clear_of_ticks(sched, need_ns)
        went.append((vt.now_ns() - epoch, len(runs)))

    await vt.advance_to(epoch + MS + 700_000)  # 300 µs before the tick at 2 ms
    await piece(200_000)  # fits: at once
    pending = asyncio.ensure_future(piece(500_000))  # does not: right after the next wake
    await vt.advance_to(epoch + 2 * MS + 500_000)
    assert went == [(MS + 700_000, 1), (2 * MS, 2)]

    vt.consume(700_000)  # the loop held past the tick at 3 ms: it is overdue, not yet served
    pending = asyncio.ensure_future(piece(100_000))
    await vt.settle()
    assert len(went) == 2  # not ahead of the overdue tick, although 100 µs would "fit"
    await vt.advance_to(epoch + 4 * MS + 700_000)
    assert went[2] == (3 * MS + 200_000, 3)  # after that tick's late wake: 800 µs of room

    pending = asyncio.ensure_future(piece(500_000))  # 300 µs left: until a wake with room
    await vt.advance_to(epoch + 7 * MS + 500_000)
    assert went[3] == (6 * MS, 6)  # not after the late wake at 5.6 ms (400 µs of room)

    pending = asyncio.ensure_future(piece(5 * MS))  # wakes leaving 600 µs: 3/4 ms never fits
    await vt.advance_to(epoch + 13 * MS)
    assert went[4] == (11 * MS + 400_000, 11)  # held for four wakes, then right after one
    await pending
    await vt.advance_to(epoch + 25 * MS)
    await run
    await piece(5 * MS)  # the scheduler is not running: nothing to wait for
    assert went[5] == (vt.now_ns() - epoch, len(runs))
