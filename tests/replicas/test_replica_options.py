"""Bad options of Etcd and Redis: a ConfigurationError naming the argument, the value and
the rule, before anything connects."""

from __future__ import annotations

from datetime import timedelta

import pytest

from gridtick import ConfigurationError
from gridtick.replicas import Etcd, Redis


def test_ttl_and_guard_take_gridtick_s_units() -> None:
    """ttl and guard accept text with units, seconds and timedelta, as exact ns."""
    etcd = Etcd("127.0.0.1:2379", ttl="1.5s", guard="250us")
    assert (etcd.ttl_ns, etcd.guard_ns) == (1_500_000_000, 250_000)
    redis = Redis("redis://127.0.0.1:6379/0", ttl=timedelta(seconds=3), guard=0)
    assert (redis.ttl_ns, redis.guard_ns) == (3_000_000_000, 0)
    assert Etcd("h:1").ttl_ns == 2_000_000_000 and Etcd("h:1").guard_ns == 1_000_000
    assert Etcd("h:1").requires_realtime and Redis("redis://h").requires_realtime


@pytest.mark.parametrize(
    "make", [lambda **o: Etcd("h:1", **o), lambda **o: Redis("redis://h", **o)]
)
@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"ttl": "fast"}, r"`ttl` must be a number with an optional unit.*'fast'"),
        ({"ttl": "0s"}, r"`ttl` must be positive"),
        ({"ttl": -1}, r"`ttl`"),
        ({"guard": "-1ms"}, r"`guard` must not be negative"),
        ({"ttl": "1s", "guard": "1s"}, r"`ttl` must be longer than `guard`.*'1s'"),
        ({"prefix": ""}, r"`prefix` must be non-empty"),
    ],
)
def test_bad_lease_options(make: object, options: dict[str, object], message: str) -> None:
    """A bad ttl, guard or prefix is refused with the argument, the value and the rule."""
    with pytest.raises(ConfigurationError, match=message):
        make(**options)  # type: ignore[operator]


@pytest.mark.parametrize(
    ("endpoints", "message"),
    [
        ("", "at least one etcd"),
        ("host:notaport", "'host:port'"),
        ("host:99999", "'host:port'"),
        ("https://host:2379", "TLS is not supported"),
        (42, "`endpoints` must be"),
        ([42], "entries must be text"),
    ],
)
def test_bad_etcd_endpoints(endpoints: object, message: str) -> None:
    """Etcd refuses endpoints that are not host:port, naming the value."""
    with pytest.raises(ConfigurationError, match=message):
        Etcd(endpoints)  # type: ignore[arg-type]


def test_etcd_endpoints_forms() -> None:
    """One endpoint, several (comma-separated or a list), http:// allowed, port 2379 by
    default; all named in the endpoint."""
    assert Etcd("10.0.0.5:2379").endpoint == "10.0.0.5:2379"
    assert Etcd("http://a:1, b:2").endpoint == "a:1,b:2"
    assert Etcd(["a", "b:3"]).endpoint == "a:2379,b:3"


@pytest.mark.parametrize("url", ["localhost:6379", "http://h:6379", 6379, "redis://"])
def test_bad_redis_url(url: object) -> None:
    """Redis refuses what is not a redis://, rediss:// or unix:// URL, naming it."""
    with pytest.raises(ConfigurationError, match="`url` must be"):
        Redis(url)  # type: ignore[arg-type]


def test_redis_endpoint_hides_the_password() -> None:
    """The endpoint named in errors and logs shows no password."""
    redis = Redis("redis://user:secret@h:6379/0")
    assert "secret" not in redis.endpoint
    assert redis.endpoint == "redis://user:***@h:6379/0"
