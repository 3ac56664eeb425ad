"""``cpu_latency_us``: a PM QoS request held while running, undone at stop, refused clearly."""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
from pathlib import Path

import pytest

import gridtick
from gridtick import RealtimeError
from gridtick._wake._realtime import CpuLatency
from gridtick.testing import VirtualTime

P = 1_000_000


def _noop() -> None:
    pass


def _fake_sys(tmp_path: Path, cpus: list[int], driver: str = "haltpoll") -> Path:
    root = tmp_path / "cpu"
    (root / "cpuidle").mkdir(parents=True)
    (root / "cpuidle" / "current_driver").write_text(driver + "\n")
    for cpu in cpus:
        power = root / f"cpu{cpu}" / "power"
        power.mkdir(parents=True)
        (power / "pm_qos_resume_latency_us").write_text("0\n")
    return root


def _qos(root: Path, cpu: int) -> str:
    return (root / f"cpu{cpu}" / "power" / "pm_qos_resume_latency_us").read_text().strip()


@pytest.fixture
def fake_sys(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = _fake_sys(tmp_path, [0, 1])
    monkeypatch.setattr("gridtick._wake._realtime.SYS_CPU", str(root))
    return root


@pytest.mark.asyncio
async def test_per_cpu_request_held_while_running_and_restored(fake_sys: Path) -> None:
    """cpus=[0]: cpu0's resume latency is "n/a" (0 µs) while running, "0" again after."""
    vt = VirtualTime()
    seen: list[str] = []
    sched = vt.scheduler(log_window=None, cpus=[0], cpu_latency_us=0)
    sched.add_cyclic(lambda: seen.append(_qos(fake_sys, 0)), period_ns=P, name="t")
    await vt.run(sched, 3 * P)
    assert seen == ["n/a"] * 3
    assert _qos(fake_sys, 0) == "0" and _qos(fake_sys, 1) == "0"


@pytest.mark.asyncio
async def test_per_cpu_value_and_previous_text_restored(fake_sys: Path) -> None:
    """A positive value is written as is; each CPU gets its own previous text back."""
    (fake_sys / "cpu1" / "power" / "pm_qos_resume_latency_us").write_text("n/a\n")
    vt = VirtualTime()
    seen: list[tuple[str, str]] = []
    sched = vt.scheduler(log_window=None, cpus=[0, 1], cpu_latency_us=25)
    sched.add_cyclic(
        lambda: seen.append((_qos(fake_sys, 0), _qos(fake_sys, 1))), period_ns=P, name="t"
    )
    await vt.run(sched, 2 * P)
    assert seen == [("25", "25")] * 2
    assert (_qos(fake_sys, 0), _qos(fake_sys, 1)) == ("0", "n/a")


@pytest.mark.asyncio
async def test_restored_on_cancellation(fake_sys: Path) -> None:
    """A cancelled run puts the per-CPU value back."""
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None, cpus=[1], cpu_latency_us=10)
    sched.add_cyclic(_noop, period_ns=P, name="t")
    run = asyncio.get_running_loop().create_task(sched.run())
    await vt.advance(2 * P)
    assert _qos(fake_sys, 1) == "10"
    run.cancel()
    with pytest.raises(asyncio.CancelledError):
        await run
    assert _qos(fake_sys, 1) == "0"


@pytest.mark.asyncio
async def test_missing_cpu_file_is_refused_with_nothing_left(fake_sys: Path) -> None:
    """cpu1 has no PM QoS file: RealtimeError at start, and cpu0 (already written) is restored."""
    (fake_sys / "cpu1" / "power" / "pm_qos_resume_latency_us").unlink()
    vt = VirtualTime()
    sched = vt.scheduler(log_window=None, cpus=[0, 1], cpu_latency_us=0)
    sched.add_cyclic(_noop, period_ns=P, name="t")
    with pytest.raises(RealtimeError, match=r"^`cpu_latency_us` 0 could not be applied"):
        await sched.run(duration_ns=P)
    assert _qos(fake_sys, 0) == "0"
    assert sched.state is gridtick.SchedulerState.FAILED


def test_missing_device_is_refused(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No /dev/cpu_dma_latency (not pinned): RealtimeError naming it, no fd left open."""
    monkeypatch.setattr("gridtick._wake._realtime.SYS_CPU", str(_fake_sys(tmp_path, [])))
    monkeypatch.setattr("gridtick._wake._realtime.DMA_LATENCY", str(tmp_path / "missing"))
    request = CpuLatency(0, None)
    fds = len(os.listdir("/proc/self/fd"))
    with pytest.raises(RealtimeError, match=r"/dev/cpu_dma_latency: .*missing"):
        request.apply()
    assert not request.applied and len(os.listdir("/proc/self/fd")) == fds


def test_device_request_written_as_int32(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Not pinned: the value goes to the device as a native 32-bit int, fd held until restore."""
    monkeypatch.setattr("gridtick._wake._realtime.SYS_CPU", str(_fake_sys(tmp_path, [])))
    device = tmp_path / "dma"
    device.write_bytes(b"")
    monkeypatch.setattr("gridtick._wake._realtime.DMA_LATENCY", str(device))
    request = CpuLatency(7, None)
    request.apply()
    assert request.applied and device.read_bytes() == (7).to_bytes(4, sys.byteorder)
    request.restore()
    assert not request.applied


def test_driver_none_warns(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """cpuidle driver `none`: a RuntimeWarning that the request has no effect."""
    root = _fake_sys(tmp_path, [0], driver="none")
    monkeypatch.setattr("gridtick._wake._realtime.SYS_CPU", str(root))
    request = CpuLatency(0, [0])
    with pytest.warns(RuntimeWarning, match=r"cpuidle driver is `none`"):
        request.apply()
    request.restore()
    assert _qos(root, 0) == "0"


_REAL = os.geteuid() == 0 and os.path.exists("/dev/cpu_dma_latency")


def _real_driver_warning() -> contextlib.AbstractContextManager[object]:
    """The warning a real request gives on this machine: one where its cpuidle driver is
    ``none`` (the request is still made and undone), none elsewhere."""
    driver = Path("/sys/devices/system/cpu/cpuidle/current_driver")
    if driver.exists() and driver.read_text().strip() == "none":
        return pytest.warns(RuntimeWarning, match="cpuidle driver is `none`")
    return contextlib.nullcontext()


@pytest.mark.realtime
@pytest.mark.skipif(not _REAL, reason="needs root and /dev/cpu_dma_latency")
def test_real_device_fd_held_while_running() -> None:
    """As root: /dev/cpu_dma_latency is open while the scheduler runs, closed after."""

    def held() -> bool:
        fds = os.listdir("/proc/self/fd")
        links = []
        for fd in fds:
            with contextlib.suppress(OSError):  # an fd closed meanwhile (listdir's own)
                links.append(os.readlink(f"/proc/self/fd/{fd}"))
        return "/dev/cpu_dma_latency" in links

    seen: list[bool] = []
    sched = gridtick.Scheduler(log_window=None, cpu_latency_us=0)
    sched.add_cyclic(lambda: seen.append(held()), period=0.01, name="t")
    with _real_driver_warning():
        asyncio.run(sched.run(duration=0.05))
    assert seen and all(seen)
    assert not held()


@pytest.mark.realtime
@pytest.mark.skipif(not _REAL, reason="needs root and per-CPU PM QoS")
def test_real_per_cpu_request() -> None:
    """As root, pinned: the CPU's resume latency reads n/a while running, then as before."""
    cpu = max(os.sched_getaffinity(0))
    path = Path(f"/sys/devices/system/cpu/cpu{cpu}/power/pm_qos_resume_latency_us")
    before = path.read_text().strip()
    seen: list[str] = []
    sched = gridtick.Scheduler(log_window=None, cpus=[cpu], cpu_latency_us=0)
    sched.add_cyclic(lambda: seen.append(path.read_text().strip()), period=0.01, name="t")
    with _real_driver_warning():
        asyncio.run(sched.run(duration=0.05))
    assert seen and set(seen) == {"n/a"}
    assert path.read_text().strip() == before
