"""One node of a fleet: the app that ``gridtick@.service`` runs, one process per instance.

Each instance runs a 1 ms control task and a 10 ms telemetry task on
``timebase="realtime"``, so every instance on every host whose clock is
disciplined by chrony or PTP runs the same slots at the same instants, with no
configuration. It logs structlog JSON lines (``cycle_window`` summaries, and a
``cycle`` event per run with ``--log-cycles``) to ``--log`` or stdout, so
``gridtick audit`` can read the fleet's logs together.

Settings come from the command line, or from the environment the unit's
``EnvironmentFile`` sets (the command line wins):

=========================  ==========================  ==========================
option                     environment                 default
=========================  ==========================  ==========================
``INSTANCE`` (positional)  ``GRIDTICK_INSTANCE``       0
``--cpus 2,3``             ``GRIDTICK_CPUS``           unpinned
``--priority 50``          ``GRIDTICK_PRIORITY``       none (SCHED_OTHER)
``--metrics-port``         ``GRIDTICK_METRICS_PORT``   none (9400 + instance in
                                                       the unit's env file)
``--metrics-addr``         ``GRIDTICK_METRICS_ADDR``   127.0.0.1 (this host only)
``--log FILE``             ``GRIDTICK_LOG``            stdout (the journal)
``--log-cycles``           ``GRIDTICK_LOG_CYCLES=1``   off
``--duration 10``          ``GRIDTICK_DURATION``       until SIGTERM
=========================  ==========================  ==========================

Run::

    python examples/deploy/fleet_node.py 0 --duration 5 --log node0.jsonl
    gridtick audit node0.jsonl
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, TextIO

import structlog

import gridtick


def json_logger(out: TextIO, instance: int) -> Any:
    """structlog JSON lines on ``out``, bound to the instance (no global configuration)."""
    return structlog.wrap_logger(
        structlog.WriteLogger(out),
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso"),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
    ).bind(instance=instance)


def start_metrics(sched: gridtick.Scheduler, port: int, addr: str, log: Any) -> None:
    """Serve Prometheus metrics on ``addr:port`` with gridtick's collector, if installed.

    ``addr`` is 127.0.0.1 unless set: a Prometheus on another host needs the address of
    an interface it can reach (or 0.0.0.0 for all of them).
    """
    try:
        from prometheus_client import start_http_server

        from gridtick.export import PrometheusCollector
    except ImportError as exc:
        log.warning("metrics_unavailable", port=port, reason=repr(exc))
        return
    PrometheusCollector(sched).register()  # into prometheus_client.REGISTRY
    start_http_server(port, addr=addr)
    log.info("metrics_serving", port=port, addr=addr)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    env = os.environ.get
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("instance", nargs="?", type=int, default=int(env("GRIDTICK_INSTANCE", 0)))
    parser.add_argument("--cpus", default=env("GRIDTICK_CPUS", ""), help="e.g. 2,3")
    parser.add_argument("--priority", type=int, default=env("GRIDTICK_PRIORITY") or None)
    parser.add_argument("--metrics-port", type=int, default=env("GRIDTICK_METRICS_PORT") or None)
    parser.add_argument(
        "--metrics-addr",
        default=env("GRIDTICK_METRICS_ADDR") or "127.0.0.1",
        help="address to serve metrics on (default 127.0.0.1: this host only)",
    )
    parser.add_argument("--log", default=env("GRIDTICK_LOG") or None, help="JSON lines file")
    parser.add_argument(
        "--log-cycles", action="store_true", default=env("GRIDTICK_LOG_CYCLES") == "1"
    )
    parser.add_argument("--duration", type=float, default=env("GRIDTICK_DURATION") or None)
    parser.add_argument("--loop", choices=["auto", "asyncio", "uvloop"], default="auto")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    out = open(args.log, "a", buffering=1) if args.log else sys.stdout  # noqa: SIM115
    log = json_logger(out, args.instance)
    cpus = {int(c) for c in args.cpus.split(",") if c.strip()} or None
    sched = gridtick.Scheduler(
        timebase="realtime",  # in phase with every synchronised host
        name=f"node-{args.instance}",
        logger=log,
        cpus=cpus,
        priority=args.priority,
        log_cycles=args.log_cycles,
        log_window=1.0,
        gc="idle",
    )
    setpoint = 0.0

    @sched.cyclic(period="1ms", name="control")
    def control(cycle: gridtick.Cycle) -> None:
        nonlocal setpoint
        setpoint = (cycle.slot % 1000) / 1000  # grid time: the same on every node

    @sched.cyclic(period="10ms", name="telemetry")
    def telemetry() -> None:
        _ = setpoint * 2.0

    if args.metrics_port is not None:
        start_metrics(sched, args.metrics_port, args.metrics_addr, log)
    try:
        gridtick.run(sched, duration=args.duration, loop=args.loop)
    finally:
        if out is not sys.stdout:
            out.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
