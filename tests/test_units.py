"""Command-line values with units (``gridtick._cli._units``)."""

from __future__ import annotations

import re

import pytest

from gridtick import ConfigurationError
from gridtick._cli._units import UsageError, format_ns, parse_duration_ns, parse_positive_int


@pytest.mark.parametrize(
    ("text", "ns"),
    [
        ("500ns", 500),
        ("250us", 250_000),
        ("250µs", 250_000),  # MICRO SIGN
        ("250μs", 250_000),  # GREEK SMALL LETTER MU
        ("1ms", 1_000_000),
        ("1.5ms", 1_500_000),
        ("1.1ms", 1_100_000),
        ("2s", 2_000_000_000),
        ("2", 2_000_000_000),
        ("0.001", 1_000_000),
        (".5s", 500_000_000),
        ("1e-3s", 1_000_000),
        (" 10 ms ", 10_000_000),
        ("+3us", 3_000),
    ],
)
def test_parse_duration_exact(text: str, ns: int) -> None:
    """Each unit (a bare number is seconds) converts exactly, with no float rounding."""
    assert parse_duration_ns(text, flag="--period") == ns


@pytest.mark.parametrize(
    ("text", "rule"),
    [
        ("0", "must be positive"),
        ("0ms", "must be positive"),
        ("-1ms", "must be positive"),
        ("-0.5", "must be positive"),
        ("nan", "must be finite"),
        ("inf", "must be finite"),
        ("-inf", "must be finite"),
        ("", "must be a number with an optional unit"),
        ("abc", "must be a number with an optional unit"),
        ("1 2ms", "must be a number with an optional unit"),
        ("ms", "must be a number with an optional unit"),
        ("1ks", "has an unknown unit 'ks'"),
        ("1MS", "has an unknown unit 'MS'"),
        ("2m", "has an unknown unit 'm'"),
        ("0.5ns", "must be a whole number of nanoseconds"),
        ("1.0000000001s", "must be a whole number of nanoseconds"),
    ],
)
def test_parse_duration_rejects(text: str, rule: str) -> None:
    """Bad values are rejected with a message naming the flag, the rule and the value."""
    with pytest.raises(UsageError) as info:
        parse_duration_ns(text, flag="--duration")
    message = str(info.value)
    assert re.match(rf"`--duration` {re.escape(rule)}", message)
    assert message.endswith(f"(got {text!r})")


def test_usage_error_is_a_configuration_error() -> None:
    """UsageError is caught by ``except ValueError`` and by gridtick's own hierarchy."""
    assert issubclass(UsageError, ConfigurationError)
    assert issubclass(UsageError, ValueError)


@pytest.mark.parametrize(("text", "value"), [("1", 1), (" 16 ", 16), ("0", 0)])
def test_parse_int_accepts(text: str, value: int) -> None:
    """Integers at or above the minimum are accepted."""
    assert parse_positive_int(text, flag="--cpu", minimum=0) == value


@pytest.mark.parametrize(
    ("text", "kwargs", "message"),
    [
        ("0", {}, "`--tasks` must be >= 1 (got '0')"),
        ("-3", {}, "`--tasks` must be >= 1 (got '-3')"),
        ("1.5", {}, "`--tasks` must be an integer (got '1.5')"),
        ("ten", {}, "`--tasks` must be an integer (got 'ten')"),
        ("100", {"maximum": 99}, "`--tasks` must be in [1, 99] (got '100')"),
    ],
)
def test_parse_int_rejects(text: str, kwargs: dict[str, int], message: str) -> None:
    """Non-integers and out-of-range integers name the flag, the rule and the value."""
    with pytest.raises(UsageError, match=f"^{re.escape(message)}$"):
        parse_positive_int(text, flag="--tasks", **kwargs)


@pytest.mark.parametrize(
    ("ns", "text"),
    [(500, "500ns"), (250_000, "250us"), (1_500_000, "1.5ms"), (2_000_000_000, "2s")],
)
def test_format_ns(ns: int, text: str) -> None:
    """Durations print in the largest unit that keeps them >= 1, and parse back."""
    assert format_ns(ns) == text
    assert parse_duration_ns(text, flag="--period") == ns
