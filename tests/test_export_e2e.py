"""End to end: a real Prometheus server scrapes examples/service.py's /metrics on loopback."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from bisect import bisect_left
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from gridtick.export._prometheus import DEFAULT_BUCKETS_NS
from helpers import read_until

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback only
DEADLINE_S = 15.0

pytestmark = pytest.mark.realtime


def prometheus_binary() -> str:
    """The prometheus server; under CI (``CI`` set) its absence fails the test."""
    found = shutil.which("prometheus")
    if found is None:
        message = "the prometheus server is not installed (apt-get install prometheus)"
        if os.environ.get("CI"):
            pytest.fail(f"{message}; .ci/run installs it")
        pytest.skip(message)
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def get_json(url: str) -> Any:
    with NO_PROXY.open(url, timeout=5) as response:
        return json.load(response)


def query(base: str, promql: str) -> list[dict[str, Any]]:
    """An instant query of Prometheus's HTTP API: the result vector."""
    answer = get_json(f"{base}/api/v1/query?" + urllib.parse.urlencode({"query": promql}))
    assert answer["status"] == "success", answer
    result: list[dict[str, Any]] = answer["data"]["result"]
    return result


@contextmanager
def running(args: list[str], **kwargs: Any) -> Iterator[subprocess.Popen[bytes]]:
    """A child process, interrupted (then killed) when the block ends."""
    proc = subprocess.Popen(args, **kwargs)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()


def bucket_of(seconds: float) -> int:
    """Index of the default bound a value falls under (len(bounds) for +Inf)."""
    return bisect_left(DEFAULT_BUCKETS_NS, round(seconds * 1e9))


def test_real_prometheus_scrapes_the_service(tmp_path: Path) -> None:
    """Prometheus (1 s scrape interval) returns gridtick_task_cycles_total and a p99 lateness
    from histogram_quantile over the buckets that agrees with stats() within one bucket."""
    binary = prometheus_binary()
    service = [sys.executable, str(EXAMPLES / "service.py"), "--port", "0"]
    with running(service, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL) as svc:
        port = int(read_until(svc, r"listening on http://127\.0\.0\.1:(\d+)/", 10.0)[1])
        config = tmp_path / "prometheus.yml"
        config.write_text(
            "global:\n  scrape_interval: 1s\n  evaluation_interval: 1s\n"
            "scrape_configs:\n  - job_name: gridtick\n    static_configs:\n"
            f"      - targets: ['127.0.0.1:{port}']\n"
        )
        web = f"127.0.0.1:{free_port()}"
        server = [
            binary,
            f"--config.file={config}",
            f"--storage.tsdb.path={tmp_path / 'data'}",
            f"--web.listen-address={web}",
        ]
        with (
            (tmp_path / "prometheus.log").open("wb") as log,
            running(server, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path),
        ):
            base = f"http://{web}"
            deadline = time.monotonic() + DEADLINE_S
            cycles: list[dict[str, Any]] = []
            while time.monotonic() < deadline:
                try:
                    cycles = query(base, 'gridtick_task_cycles_total{task="sensor_filter"}')
                except OSError:
                    cycles = []  # not listening yet
                if cycles:
                    break
                time.sleep(0.25)
            assert cycles, (tmp_path / "prometheus.log").read_text()[-2000:]
            labels = cycles[0]["metric"]
            assert (labels["scheduler"], labels["group"], labels["job"]) == (
                "service",
                "default",
                "gridtick",
            )
            scraped = float(cycles[0]["value"][1])
            p99 = query(
                base,
                "histogram_quantile(0.99, "
                'gridtick_task_lateness_seconds_bucket{task="sensor_filter"})',
            )
            assert p99, "no histogram_quantile result"
            from_prometheus = float(p99[0]["value"][1])
            stats = get_json(f"http://127.0.0.1:{port}/stats")["sensor_filter"]
    assert 0 < scraped <= stats["cycles"]
    from_stats = stats["lateness"]["p99_ns"] / 1e9
    assert abs(bucket_of(from_prometheus) - bucket_of(from_stats)) <= 1, (
        from_prometheus,
        from_stats,
    )


def metric_tasks(text: str, name: str) -> dict[str, float]:
    """``task`` label -> value of each ``name`` sample, read with prometheus_client's parser."""
    from prometheus_client.parser import text_string_to_metric_families

    return {
        s.labels["task"]: s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
        if s.name == name
    }


def test_gateway_metrics_follow_its_pollers(tmp_path: Path) -> None:
    """gateway.py's /metrics shows a poller added over HTTP, and drops it once removed."""
    gateway = [sys.executable, str(EXAMPLES / "gateway.py"), "--port", "0"]
    with running(gateway, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path) as gw:
        port = int(read_until(gw, r"listening on http://127\.0\.0\.1:(\d+)/", 15.0)[1])
        base = f"http://127.0.0.1:{port}"

        def send(method: str, path: str, body: object = None) -> int:
            data = None if body is None else json.dumps(body).encode()
            request = urllib.request.Request(base + path, data=data, method=method)
            with NO_PROXY.open(request, timeout=5) as response:
                status: int = response.status
                return status

        def metrics() -> dict[str, float]:
            with NO_PROXY.open(base + "/metrics", timeout=5) as response:
                assert response.headers["Content-Type"].startswith("text/plain; version=0.0.4")
                return metric_tasks(response.read().decode(), "gridtick_task_cycles_total")

        assert send("POST", "/pollers", {"name": "pump", "period": "10ms"}) == 201
        deadline = time.monotonic() + DEADLINE_S
        while metrics().get("pump", 0) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        found = metrics()
        assert found["pump"] >= 3
        assert found["control"] > 0
        assert send("DELETE", "/pollers/pump") == 200
        assert "pump" not in metrics()


def test_real_prometheus_reads_both_serving_paths_and_the_final_account(tmp_path: Path) -> None:
    """Prometheus scrapes gridtick.export.start_http_server and prometheus_client's server
    over a registry (OpenMetrics negotiated) of one scheduler: after the stop both jobs
    hold the final cycle counts, and histogram_quantile(0.99) of the lateness agrees
    between them and falls in the bucket of the scheduler's own p99 (or, for a p99 at a
    bound, the next one)."""
    from prometheus_client import CollectorRegistry
    from prometheus_client import start_http_server as registry_server

    import gridtick
    from gridtick.export import PrometheusCollector, start_http_server

    binary = prometheus_binary()
    sched = gridtick.Scheduler(name="both")
    sched.add_cyclic(lambda: None, period=0.002, name="fast")
    sched.add_cyclic(lambda: None, period=0.02, name="slow", group="io")
    own, _ = start_http_server(sched, 0)
    registry = CollectorRegistry()
    PrometheusCollector(sched).register(registry)
    theirs, _ = registry_server(0, addr="127.0.0.1", registry=registry)
    config = tmp_path / "prometheus.yml"
    targets = {"own": own.server_address[1], "registry": theirs.server_address[1]}
    config.write_text(
        "global:\n  scrape_interval: 1s\n"
        "scrape_configs:\n"
        + "".join(
            f"  - job_name: {job}\n    static_configs:\n      - targets: ['127.0.0.1:{port}']\n"
            for job, port in targets.items()
        )
    )
    web = f"127.0.0.1:{free_port()}"
    server = [
        binary,
        f"--config.file={config}",
        f"--storage.tsdb.path={tmp_path / 'data'}",
        f"--web.listen-address={web}",
    ]
    base = f"http://{web}"
    try:
        with (
            (tmp_path / "prometheus.log").open("wb") as log,
            running(server, stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path),
        ):
            with sched.run_in_thread():
                time.sleep(2.5)
            final = sched.stats()
            deadline = time.monotonic() + DEADLINE_S * 2
            cycles: dict[str, float] = {}
            while time.monotonic() < deadline:
                try:
                    rows = query(base, 'gridtick_task_cycles_total{task="fast"}')
                except OSError:
                    rows = []  # not listening yet
                cycles = {r["metric"]["job"]: float(r["value"][1]) for r in rows}
                if cycles == {job: final["fast"].cycles for job in targets}:
                    break
                time.sleep(0.25)
            assert cycles == {job: final["fast"].cycles for job in targets}, (
                cycles,
                (tmp_path / "prometheus.log").read_text()[-2000:],
            )
            p99 = query(
                base,
                'histogram_quantile(0.99, gridtick_task_lateness_seconds_bucket{task="fast"})',
            )
    finally:
        own.shutdown()
        own.server_close()
        theirs.shutdown()
        theirs.server_close()
    by_job = {r["metric"]["job"]: float(r["value"][1]) for r in p99}
    assert set(by_job) == set(targets)
    assert by_job["own"] == by_job["registry"]
    # the same bucket but for a p99 within the histogram's 0.39 % of a bound
    ours = final["fast"].lateness.p99_ns / 1e9
    assert abs(bucket_of(by_job["own"]) - bucket_of(ours)) <= 1, (
        by_job,
        final["fast"].lateness.p99_ns,
    )
