"""``gridtick.run``: the synchronous entry point for scripts."""

from __future__ import annotations

import asyncio
import signal
from collections.abc import Callable
from typing import Literal

from ._exceptions import ConfigurationError
from ._record._stats import TaskStats
from ._scheduler import Scheduler

__all__ = ["loop_factory", "run"]

LoopName = Literal["auto", "asyncio", "uvloop"]


def loop_factory(loop: str) -> Callable[[], asyncio.AbstractEventLoop]:
    """The event loop factory for ``loop`` ("auto" = uvloop when installed).

    For services that run their own ``asyncio.Runner(loop_factory=...)``.
    """
    if loop not in ("auto", "asyncio", "uvloop"):
        raise ConfigurationError(f'`loop` must be "auto", "asyncio" or "uvloop" (got {loop!r})')
    if loop in ("auto", "uvloop"):
        try:
            import uvloop
        except ImportError:
            if loop == "uvloop":
                raise ConfigurationError(
                    '`loop` is "uvloop" but uvloop is not installed '
                    "(pip install 'gridtick[uvloop]')"
                ) from None
        else:
            return uvloop.new_event_loop
    return asyncio.new_event_loop


def run(
    scheduler: Scheduler,
    *,
    duration: object = None,
    loop: LoopName = "auto",
) -> dict[str, TaskStats]:
    """Run ``scheduler`` in a new event loop until it stops; return its statistics.

    SIGINT and SIGTERM (Ctrl-C, ``kill``) stop it cleanly: runs in flight are
    finished or cancelled, the master timer is closed and ``scheduler_stopped``
    is logged. ``loop="auto"`` uses uvloop when it is installed.
    """
    factory = loop_factory(loop)

    async def main() -> None:
        running = asyncio.get_running_loop()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                running.add_signal_handler(sig, scheduler.stop)
                installed.append(sig)
            except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
                pass
        try:
            await scheduler.run(duration)
        finally:
            for sig in installed:
                running.remove_signal_handler(sig)

    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(main())
    return scheduler.stats()
