"""The web examples refuse a port that is in use in one line, exit 2, leaving nothing behind."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture
def busy_port() -> Iterator[int]:
    """A loopback port another socket listens on."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


@pytest.mark.parametrize("example", ["gateway.py", "service.py", "robot_cell.py"])
def test_a_port_in_use_is_one_line(busy_port: int, example: str, tmp_path: Path) -> None:
    """``--port`` of a listening socket: no traceback, the port named with the way out, and
    (robot_cell) no process image left in /dev/shm."""
    shm_before = set(os.listdir("/dev/shm"))
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / example), "--port", str(busy_port), "--duration", "5"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        f"{example}: error: port {busy_port} on 127.0.0.1 is in use (--port 0 picks a free one)"
    )
    leaked = {n for n in set(os.listdir("/dev/shm")) - shm_before if n.startswith("gridtick")}
    assert not leaked
