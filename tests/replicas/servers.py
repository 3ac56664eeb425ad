"""Real etcd and Redis servers for the replica tests: free loopback ports, temporary data
directories, readiness checks, and the faults the tests inject (pause, kill, restart)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))  # loopback only
READY_S = 20.0


def binary(name: str, package: str) -> str:
    """The path of ``name``; its absence fails the test (``.ci/run`` installs ``package``)."""
    found = shutil.which(name)
    if found is None:
        pytest.fail(
            f"`{name}` is not installed: apt-get install {package} (.ci/run installs it)",
            pytrace=False,
        )
    return found


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Server:
    """One server process on loopback; ``restart`` keeps its port and data directory."""

    name = "server"

    def __init__(self) -> None:
        self.port = free_port()
        self.data = Path(tempfile.mkdtemp(prefix=f"gridtick-{self.name}-"))
        self.log_path = self.data / "server.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def command(self) -> list[str]:
        raise NotImplementedError

    def ready(self) -> bool:
        raise NotImplementedError

    @property
    def endpoint(self) -> str:
        raise NotImplementedError

    def start(self) -> None:
        with self.log_path.open("ab") as log:
            self.proc = subprocess.Popen(
                self.command(), stdin=subprocess.DEVNULL, stdout=log, stderr=log, cwd=self.data
            )
        deadline = time.monotonic() + READY_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(
                    f"{self.name} exited with {self.proc.returncode} at start:\n{self.log()}"
                )
            if self.ready():
                return
            time.sleep(0.05)
        self.stop()
        raise AssertionError(f"{self.name} not ready within {READY_S} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-3000:]

    def pause(self) -> None:
        """SIGSTOP: the server keeps its sockets but answers nothing."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGCONT)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGCONT)
        proc.send_signal(sig)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)

    def restart(self) -> None:
        self.stop()
        self.start()

    def close(self) -> None:
        self.stop()
        shutil.rmtree(self.data, ignore_errors=True)


class EtcdServer(Server):
    """A one-member etcd with a short heartbeat, so that its minimum lease ttl is 1 s."""

    name = "etcd"

    def __init__(self) -> None:
        super().__init__()
        self.peer_port = free_port()
        self.exe = binary("etcd", "etcd-server")

    @property
    def endpoint(self) -> str:
        return f"127.0.0.1:{self.port}"

    def command(self) -> list[str]:
        client = f"http://127.0.0.1:{self.port}"
        peer = f"http://127.0.0.1:{self.peer_port}"
        return [
            self.exe,
            "--name=test",
            f"--data-dir={self.data / 'etcd'}",
            f"--listen-client-urls={client}",
            f"--advertise-client-urls={client}",
            f"--listen-peer-urls={peer}",
            f"--initial-advertise-peer-urls={peer}",
            f"--initial-cluster=test={peer}",
            "--heartbeat-interval=10",  # ms; minimum lease ttl = ceil(1.5 x election) = 1 s
            "--election-timeout=100",
            "--logger=zap",
            "--log-level=warn",
        ]

    def ready(self) -> bool:
        try:
            with NO_PROXY.open(f"http://127.0.0.1:{self.port}/health", timeout=1) as reply:
                return b'"true"' in reply.read()
        except OSError:
            return False


class RedisServer(Server):
    """A Redis with an append-only file synced at every write (by default), so that a
    restart keeps everything."""

    name = "redis"

    def __init__(self, fsync: str = "always") -> None:
        super().__init__()
        self.exe = binary("redis-server", "redis-server")
        self.fsync = fsync  # "everysec": Redis's default, for benchmarks

    @property
    def endpoint(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def command(self) -> list[str]:
        return [
            self.exe,
            "--port",
            str(self.port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(self.data),
            "--save",
            "",
            "--appendonly",
            "yes",
            "--appendfsync",
            self.fsync,
            "--daemonize",
            "no",
            "--loglevel",
            "warning",
        ]

    def ready(self) -> bool:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=1) as s:
                s.sendall(b"PING\r\n")
                return s.recv(64).startswith(b"+PONG")
        except OSError:
            return False


def kill_quietly(pid: int) -> None:
    """SIGKILL ``pid`` if it still runs."""
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)
