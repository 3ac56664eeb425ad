"""Jitter sources Python adds, and the knobs against them (Linux).

* Timer slack: the kernel may defer a thread's timer wakes by its slack
  (50 µs by default) to batch them. Slack applies to sleep-style waits and to
  the event loop's own epoll timeout; ``prctl(PR_SET_TIMERSLACK)`` sets it per
  thread, so the dispatch thread asks for 1 µs while it runs.
* SCHED_FIFO and CPU affinity: a real-time priority keeps ordinary processes
  from delaying the wake; pinning keeps the loop's caches warm. Both need
  privileges (root, CAP_SYS_NICE or RLIMIT_RTPRIO) and fail with a clear error.
* Idle states: between ticks the CPU may enter a deep idle state whose exit
  latency lands in the next wake. ``cpu_latency_us`` holds a PM QoS request
  while the scheduler runs: per CPU (``pm_qos_resume_latency_us``, written
  ``n/a`` for 0, which means "no idle state with any exit latency") when
  ``cpus=`` pins the loop, else the global ``/dev/cpu_dma_latency`` (a 32-bit
  value written to the device, held for as long as the fd stays open). Where
  the cpuidle driver is ``none`` there are no idle states to govern: a
  ``RuntimeWarning`` says the request does nothing.
* The garbage collector: an automatic collection can start inside a phase.
  ``gc="idle"`` freezes what exists at start, disables automatic collection and
  collects the young generations after phases instead, when the loop is idle.

Everything here acts on the calling thread (pid 0 = this thread for the
scheduling calls) and is undone by ``restore()``.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import struct
import sys
import warnings
from collections.abc import Iterable

from .._exceptions import ConfigurationError, GridtickError

__all__ = ["CpuLatency", "GcIdle", "RealtimeError", "RealtimeSettings"]

_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30


class RealtimeError(GridtickError, PermissionError):
    """A real-time setting was refused by the operating system."""


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


_LIBC = _libc()


def timer_slack_ns() -> int | None:
    """This thread's timer slack, or ``None`` where it cannot be read."""
    if _LIBC is None:
        return None
    value: int = _LIBC.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return value if value >= 0 else None


def set_timer_slack_ns(ns: int) -> None:
    """Set this thread's timer slack (no-op where prctl is missing)."""
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0)


SYS_CPU = "/sys/devices/system/cpu"
"""Where the per-CPU PM QoS files and the cpuidle driver are (a module global, for tests)."""
DMA_LATENCY = "/dev/cpu_dma_latency"
"""The global CPU latency QoS device."""


class CpuLatency:
    """A PM QoS request for ``latency_us`` on ``cpus`` (per CPU) or on all (the device)."""

    __slots__ = ("_cpus", "_fd", "_previous", "latency_us")

    def __init__(self, latency_us: int, cpus: Iterable[int] | None) -> None:
        if type(latency_us) is not int or latency_us < 0:
            raise ConfigurationError(
                f"`cpu_latency_us` must be an int >= 0 (µs) or None (got {latency_us!r})"
            )
        self.latency_us = latency_us
        self._cpus = None if cpus is None else sorted(cpus)
        self._fd = -1
        self._previous: dict[str, str] = {}  # per-CPU file -> its text before

    @property
    def applied(self) -> bool:
        return self._fd >= 0 or bool(self._previous)

    def apply(self) -> None:
        """Hold the request; on refusal undo what was done and raise ``RealtimeError``."""
        try:
            with open(f"{SYS_CPU}/cpuidle/current_driver") as f:
                driver = f.read().strip()
        except OSError:
            driver = ""
        if driver == "none":
            warnings.warn(
                "`cpu_latency_us` has no effect: the cpuidle driver is `none` (no idle "
                "states to govern)",
                RuntimeWarning,
                stacklevel=4,
            )
        try:
            if self._cpus is None:
                self._open_device()
            else:
                text = "n/a" if self.latency_us == 0 else str(self.latency_us)
                for cpu in self._cpus:
                    path = f"{SYS_CPU}/cpu{cpu}/power/pm_qos_resume_latency_us"
                    with open(path) as f:
                        before = f.read().strip()
                    with open(path, "w") as f:
                        f.write(text)
                    self._previous[path] = before
        except OSError as exc:
            self.restore()
            where = "/dev/cpu_dma_latency" if self._cpus is None else "per-CPU PM QoS"
            raise RealtimeError(
                f"`cpu_latency_us` {self.latency_us} could not be applied ({where}: "
                f"{exc.strerror or exc} at {exc.filename or DMA_LATENCY}): it needs root "
                "(write access to the file) and a kernel with PM QoS; or leave "
                "cpu_latency_us=None"
            ) from None

    def _open_device(self) -> None:
        fd = os.open(DMA_LATENCY, os.O_WRONLY | os.O_CLOEXEC)
        try:
            os.write(fd, struct.pack("=i", self.latency_us))
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd  # the request lasts while this stays open

    def restore(self) -> None:
        """Drop the request and put back the per-CPU values (idempotent)."""
        fd, self._fd = self._fd, -1
        previous, self._previous = self._previous, {}
        if fd >= 0:
            os.close(fd)
        for path, text in previous.items():
            with contextlib.suppress(OSError), open(path, "w") as f:
                f.write(text)


class RealtimeSettings:
    """Timer slack, SCHED_FIFO priority and CPU affinity for the dispatch thread."""

    __slots__ = (
        "_affinity",
        "_cpus",
        "_latency",
        "_policy",
        "_priority",
        "_slack",
        "_slack_ns",
    )

    def __init__(
        self,
        timer_slack_ns: int | None,
        priority: int | None,
        cpus: Iterable[int] | None,
        cpu_latency_us: int | None = None,
    ) -> None:
        if timer_slack_ns is not None and (type(timer_slack_ns) is not int or timer_slack_ns < 1):
            raise ConfigurationError(
                f"`timer_slack_ns` must be a positive int or None (got {timer_slack_ns!r})"
            )
        if priority is not None:
            low, high = (
                os.sched_get_priority_min(os.SCHED_FIFO),
                os.sched_get_priority_max(os.SCHED_FIFO),
            )
            if type(priority) is not int or not low <= priority <= high:
                raise ConfigurationError(
                    f"`priority` must be an int in [{low}, {high}] for SCHED_FIFO "
                    f"(got {priority!r})"
                )
        cpu_set: set[int] | None = None
        if cpus is not None:
            try:
                cpu_set = {int(c) for c in cpus}
            except (TypeError, ValueError):
                raise ConfigurationError(
                    f"`cpus` must be an iterable of ints (got {cpus!r})"
                ) from None
            available = os.sched_getaffinity(0)
            if not cpu_set or not cpu_set <= available:
                raise ConfigurationError(
                    f"`cpus` must be a non-empty subset of the CPUs this process may use "
                    f"{sorted(available)} (got {sorted(cpu_set) if cpu_set else cpus!r})"
                )
        self._latency = None if cpu_latency_us is None else CpuLatency(cpu_latency_us, cpu_set)
        self._slack_ns, self._priority, self._cpus = timer_slack_ns, priority, cpu_set
        self._slack: int | None = None
        self._policy: tuple[int, int] | None = None
        self._affinity: set[int] | None = None

    def apply(self) -> None:
        """Apply to the calling thread; on refusal undo what was done and raise."""
        try:
            if self._slack_ns is not None:
                self._slack = timer_slack_ns()
                set_timer_slack_ns(self._slack_ns)
            if self._cpus is not None:
                self._affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, self._cpus)
            if self._priority is not None:
                self._policy = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
                try:
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self._priority))
                except PermissionError:
                    self._policy = None
                    raise RealtimeError(
                        f"`priority` {self._priority} needs permission for SCHED_FIFO: run as "
                        "root, grant CAP_SYS_NICE (setcap cap_sys_nice+ep) or raise "
                        "RLIMIT_RTPRIO (ulimit -r); or leave priority=None"
                    ) from None
            if self._latency is not None:
                self._latency.apply()
        except BaseException:
            self.restore()
            raise

    def restore(self) -> None:
        """Undo ``apply`` (idempotent)."""
        if self._latency is not None:
            self._latency.restore()
        if self._policy is not None:
            policy, prio = self._policy
            self._policy = None
            with contextlib.suppress(OSError):  # lowering a priority is always allowed
                os.sched_setscheduler(0, policy, os.sched_param(prio))
        if self._affinity is not None:
            affinity, self._affinity = self._affinity, None
            os.sched_setaffinity(0, affinity)
        if self._slack is not None:
            slack, self._slack = self._slack, None
            set_timer_slack_ns(slack)


class GcIdle:
    """``gc="idle"``: no automatic collection in a phase; young generations after phases."""

    __slots__ = ("_active", "_collections", "_enabled", "_threshold")

    def __init__(self) -> None:
        self._active = False
        self._enabled = True
        self._threshold = gc.get_threshold()[0] or 700
        self._collections = 0

    def start(self) -> None:
        self._enabled = gc.isenabled()
        gc.collect()
        gc.freeze()  # what exists now is long-lived: never scanned again
        gc.disable()
        self._active = True

    def due(self) -> bool:
        """Whether enough young objects piled up to be worth a collection."""
        return self._active and gc.get_count()[0] >= self._threshold

    def collect(self) -> None:
        """One young collection, as the automatic collector would, with gen 1 every tenth."""
        self._collections += 1
        gc.collect(1 if self._collections % 10 == 0 else 0)

    def stop(self) -> None:
        if self._active:
            self._active = False
            gc.unfreeze()
            if self._enabled:
                gc.enable()
