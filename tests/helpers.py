"""Shared test helpers: a logger that drops everything, the event loops to run on, reading
a child process's output."""

from __future__ import annotations

import asyncio
import os
import re
import select
import subprocess
import time
from collections.abc import Callable

import pytest

LoopFactory = Callable[[], asyncio.AbstractEventLoop]


def loop_factories() -> list[object]:
    """asyncio, and uvloop when installed, as pytest params."""
    factories: list[object] = [pytest.param(asyncio.new_event_loop, id="asyncio")]
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is in the dev extra
        return factories
    return [*factories, pytest.param(uvloop.new_event_loop, id="uvloop")]


class NullLogger:
    """A structlog-shaped logger that drops everything (keeps tests fast)."""

    def bind(self, **_: object) -> NullLogger:
        return self

    def _drop(self, *_: object, **__: object) -> None:
        pass

    debug = info = warning = error = exception = _drop


def read_until(proc: subprocess.Popen[bytes], pattern: str, timeout: float) -> re.Match[str]:
    """Read ``proc``'s stdout until ``pattern`` matches, without blocking past ``timeout``."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    seen = ""
    deadline = time.monotonic() + timeout
    while (remaining := deadline - time.monotonic()) > 0:
        ready, _, _ = select.select([fd], [], [], remaining)
        chunk = os.read(fd, 4096) if ready else b""
        if not chunk:
            break
        seen += chunk.decode(errors="replace")
        if match := re.search(pattern, seen):
            return match
    raise AssertionError(f"{pattern!r} not printed within {timeout} s; output so far:\n{seen}")
