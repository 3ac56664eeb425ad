"""Metrics export (SPEC §11): Prometheus and OpenTelemetry, as optional extras.

Importing this package imports neither ``prometheus_client`` nor OpenTelemetry;
each is imported by the class or function that uses it, which raises a clear
``ImportError`` naming the extra to install when it is missing:

* ``PrometheusCollector(sched)``, ``start_http_server(sched, port)`` and
  ``make_asgi_app(sched)`` need ``pip install 'gridtick[prometheus]'``;
* ``instrument_otel(sched)`` needs ``pip install 'gridtick[otel]'``.

Both export from the scheduler's own histograms when they are collected, never
one call into a metrics library per run.
"""

from __future__ import annotations

from ._otel import instrument_otel
from ._prom_serve import make_asgi_app, start_http_server
from ._prometheus import PrometheusCollector

__all__ = ["PrometheusCollector", "instrument_otel", "make_asgi_app", "start_http_server"]
