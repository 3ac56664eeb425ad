"""How far Prometheus's ``histogram_quantile`` is from the scheduler's own percentiles.

Run: ``python benchmarks/metrics_quantile.py`` (``--seconds``, ``--json``); needs the
``prometheus`` server on the path and ``gridtick[prometheus]``.

One scheduler on the standard asyncio loop: a 1 kHz task and 99 tasks at
10/20/50/100 ms (trivial bodies, as ``metrics_scrape.py``), served with
``gridtick.export.start_http_server`` and the default buckets (1-2-5 from 1 µs to
1 s plus the task's period). A real Prometheus server scrapes it every second.
After ``--seconds`` the scheduler stops; once Prometheus has scraped the final
account, the script asks it for ``histogram_quantile(q, …_bucket)`` of every task
(q = 0.5 and 0.99, lateness and execution time) and compares each with the
scheduler's own figure (``sched.stats()``: the log-linear histogram, within 0.39 %).

Prints, per quantile and series: the median and the range (min..max) over the
tasks of the ratio Prometheus / scheduler, and how many tasks the estimate puts
in another bucket than the scheduler's figure.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from bisect import bisect_left
from pathlib import Path
from typing import Any

import structlog

sys.path.insert(0, str(Path(__file__).resolve().parent))

from metrics_scrape import build

from gridtick.export import start_http_server
from gridtick.export._prometheus import DEFAULT_BUCKETS_NS

NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))
SERIES = {
    "lateness": "gridtick_task_lateness_seconds",
    "exec_time": "gridtick_task_execution_duration_seconds",
}
QUANTILES = {"p50_ns": 0.5, "p99_ns": 0.99}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def query(base: str, promql: str) -> list[dict[str, Any]]:
    url = f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": promql})
    with NO_PROXY.open(url, timeout=10) as response:
        answer = json.load(response)
    assert answer["status"] == "success", answer
    result: list[dict[str, Any]] = answer["data"]["result"]
    return result


def bucket_index(ns: float, period_ns: int) -> int:
    bounds = sorted({*DEFAULT_BUCKETS_NS, period_ns})
    return bisect_left(bounds, round(ns))


async def measure(seconds: float, workdir: Path) -> dict[str, dict[str, list[float]]]:
    binary = shutil.which("prometheus")
    if binary is None:
        raise SystemExit("the prometheus server is not installed (apt-get install prometheus)")
    sched = build("quantile")
    server, _ = start_http_server(sched, 0)
    port = server.server_address[1]
    config = workdir / "prometheus.yml"
    config.write_text(
        "global:\n  scrape_interval: 1s\n"
        "scrape_configs:\n  - job_name: gridtick\n    static_configs:\n"
        f"      - targets: ['127.0.0.1:{port}']\n"
    )
    web = f"127.0.0.1:{free_port()}"
    log = (workdir / "prometheus.log").open("wb")
    prom = subprocess.Popen(
        [
            binary,
            f"--config.file={config}",
            f"--storage.tsdb.path={workdir / 'data'}",
            f"--web.listen-address={web}",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=workdir,
    )
    base = f"http://{web}"
    try:
        async with sched:
            await asyncio.sleep(seconds)
        final = sched.stats()
        cycles = final["fast"].cycles
        # Prometheus has the final account once it scraped after the stop
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                got = query(base, 'gridtick_task_cycles_total{task="fast"}')
            except OSError:
                got = []
            if got and float(got[0]["value"][1]) == cycles:
                break
            await asyncio.sleep(0.5)
        else:
            raise SystemExit("Prometheus never scraped the final account")
        out: dict[str, dict[str, list[float]]] = {}
        for field, metric in SERIES.items():
            for key, q in QUANTILES.items():
                rows = query(base, f"histogram_quantile({q}, {metric}_bucket)")
                ratios, moved = [], 0
                for row in rows:
                    task = row["metric"]["task"]
                    ours = getattr(getattr(final[task], field), key)
                    theirs = float(row["value"][1]) * 1e9
                    if ours <= 0 or theirs != theirs:
                        continue
                    ratios.append(theirs / ours)
                    period = final[task].period_ns
                    moved += bucket_index(theirs, period) != bucket_index(ours, period)
                out[f"{field} {key[:-3]}"] = {"ratios": ratios, "moved": [moved]}
        return out
    finally:
        server.shutdown()
        server.server_close()
        prom.terminate()
        prom.wait(10)
        log.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="how long the grid runs")
    parser.add_argument("--json", action="store_true", help="the ratios as JSON")
    args = parser.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    with tempfile.TemporaryDirectory(prefix="gridtick-quantile-") as tmp:
        found = asyncio.run(measure(args.seconds, Path(tmp)))
    if args.json:
        print(json.dumps(found))
        return
    print(f"histogram_quantile / the scheduler's figure, 100 tasks, {args.seconds:g} s run")
    print(f"{'series':<18} {'tasks':>5} {'median':>8} {'min..max':>14} {'other bucket':>13}")
    for name, row in found.items():
        r = row["ratios"]
        print(
            f"{name:<18} {len(r):>5} {statistics.median(r):>8.3f} "
            f"{min(r):>6.3f}..{max(r):<6.3f} {row['moved'][0]:>13}"
        )


if __name__ == "__main__":
    main()
