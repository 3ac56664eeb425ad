"""Fixtures of the replica tests: one etcd and one Redis for the whole session, and fresh
servers for the tests that pause, kill or restart them."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from .servers import EtcdServer, RedisServer, Server


@pytest.fixture(scope="session")
def etcd_server() -> Iterator[EtcdServer]:
    """An etcd shared by the tests that do not disturb it."""
    server = EtcdServer()
    try:
        server.start()
        yield server
    finally:
        server.close()


@pytest.fixture(scope="session")
def redis_server() -> Iterator[RedisServer]:
    """A Redis shared by the tests that do not disturb it."""
    server = RedisServer()
    try:
        server.start()
        yield server
    finally:
        server.close()


@pytest.fixture
def fresh_server() -> Iterator[Callable[[str], Server]]:
    """Starts an etcd or Redis of this test's own (``"etcd"`` / ``"redis"``), stopped after."""
    started: list[Server] = []

    def start(kind: str) -> Server:
        server: Server = EtcdServer() if kind == "etcd" else RedisServer()
        started.append(server)
        server.start()
        return server

    try:
        yield start
    finally:
        for server in started:
            server.close()
