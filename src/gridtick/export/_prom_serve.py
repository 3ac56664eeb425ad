"""Serving a ``PrometheusCollector``'s ``render()``: an HTTP server thread, an ASGI app.

Both answer the text format from ``render()`` called off the event loop (the
server's own threads; ``asyncio.to_thread`` for the ASGI app), never
``prometheus_client``'s collection on the loop.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Sequence
from typing import Any

from .._exceptions import ConfigurationError, SignatureError
from .._scheduler import Scheduler
from ._prom_metrics import CONTENT_TYPE
from ._prometheus import PrometheusCollector

__all__ = ["make_asgi_app", "start_http_server"]


def _collector_of(source: object, buckets: Sequence[float] | None) -> PrometheusCollector:
    if isinstance(source, PrometheusCollector):
        if buckets is not None:
            raise ConfigurationError(
                "`buckets` is the collector's own: give it to PrometheusCollector(...), "
                f"not with a collector (got buckets={buckets!r})"
            )
        return source
    if not isinstance(source, Scheduler):
        raise SignatureError(
            "`sched` must be a gridtick.Scheduler or a PrometheusCollector "
            f"(got {type(source).__name__}: {source!r})"
        )
    return PrometheusCollector(source, buckets=buckets)


def start_http_server(
    sched: Scheduler | PrometheusCollector,
    port: int,
    addr: str = "127.0.0.1",
    *,
    buckets: Sequence[float] | None = None,
) -> tuple[Any, threading.Thread]:
    """Serve ``render()`` of ``sched``'s metrics over HTTP from a thread of its own.

    Every ``GET`` (any path, as ``prometheus_client.start_http_server``) answers the
    metrics in the text format; other methods get 405. ``port`` 0 picks a free port
    (``server.server_address[1]``). Loopback by default: pass ``addr="0.0.0.0"`` to
    be scraped from other hosts. Returns the server and its (daemon) thread; stop it
    with ``server.shutdown()`` and ``server.server_close()``.

    ``sched``: a scheduler (a collector is made for it, with ``buckets``) or a
    ``PrometheusCollector``.

    Raises:
        ImportError: ``prometheus_client`` is not installed.
        SignatureError: ``sched`` is neither a scheduler nor a collector.
        ConfigurationError: ``port`` is not an integer from 0 to 65535, or bad ``buckets``.
        OSError: the address cannot be bound (in use, not local).
    """
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigurationError(f"`port` must be an integer from 0 to 65535 (got {port!r})")
    collector = _collector_of(sched, buckets)

    class Metrics(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            body = collector.render()
            self.send_response(200)
            self.send_header("Content-Type", CONTENT_TYPE)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            with contextlib.suppress(ConnectionError):  # the scraper gave up: its loss
                self.wfile.write(body)

        def _refuse(self) -> None:
            self.send_response(405)
            self.send_header("Allow", "GET")
            self.send_header("Content-Length", "0")
            self.end_headers()

        do_POST = do_PUT = do_DELETE = do_PATCH = _refuse

        def log_message(self, format: str, *args: Any) -> None:
            """Quiet: a scrape every few seconds is not news."""

    class Server(ThreadingHTTPServer):
        daemon_threads = True

    server = Server((addr, port), Metrics)
    thread = threading.Thread(
        target=server.serve_forever, name=f"gridtick-metrics:{port}", daemon=True
    )
    thread.start()
    return server, thread


def make_asgi_app(
    sched: Scheduler | PrometheusCollector, *, buckets: Sequence[float] | None = None
) -> Callable[..., Any]:
    """An ASGI app answering ``render()`` of ``sched``'s metrics, rendered in a thread.

    Unlike ``prometheus_client.make_asgi_app``, which collects on the event loop
    (the scheduler's, in a service that shares it), the scrape runs in a worker
    thread (``asyncio.to_thread``) and the loop only awaits it. Mount it or add it
    as a route (Starlette, FastAPI: ``app.mount("/metrics", make_asgi_app(sched))``).
    ``GET`` and ``HEAD`` answer the metrics; other methods get 405.

    Raises:
        ImportError, SignatureError, ConfigurationError: as ``start_http_server``.
    """
    import asyncio

    collector = _collector_of(sched, buckets)

    async def app(scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope.get("type") != "http":
            return
        if scope.get("method", "GET") not in ("GET", "HEAD"):
            headers = [(b"allow", b"GET, HEAD"), (b"content-length", b"0")]
            await send({"type": "http.response.start", "status": 405, "headers": headers})
            await send({"type": "http.response.body", "body": b""})
            return
        body = await asyncio.to_thread(collector.render)
        headers = [
            (b"content-type", CONTENT_TYPE.encode()),
            (b"content-length", str(len(body)).encode()),
        ]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send(
            {"type": "http.response.body", "body": b"" if scope["method"] == "HEAD" else body}
        )

    return app
