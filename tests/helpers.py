"""Shared test helpers: a logger that drops everything, the event loops to run on."""

from __future__ import annotations

import asyncio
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
