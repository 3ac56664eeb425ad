"""Durations written with units, parsed exactly into integer nanoseconds.

``250us``, ``1ms``, ``1.5ms``, ``500ns``, ``2s``, ``2`` (a plain number is
seconds). Decimal text goes through ``Fraction``, never a float, so ``1.1ms``
is exactly 1 100 000 ns. A value that is not a whole number of nanoseconds is
rejected rather than rounded, like a sub-nanosecond period given as a float.
Used by the library (``period="20ms"``) and the command line alike.
"""

from __future__ import annotations

import numbers
import re
from datetime import timedelta
from fractions import Fraction

from ._exceptions import ConfigurationError

__all__ = ["MAX_NS", "UNITS_NS", "exact_ns", "parse_duration_text", "to_ns"]

UNITS_NS: dict[str, int] = {
    "ns": 1,
    "us": 1_000,
    "µs": 1_000,  # U+00B5 MICRO SIGN
    "μs": 1_000,  # U+03BC GREEK SMALL LETTER MU (what many keyboards type)
    "ms": 1_000_000,
    "s": 1_000_000_000,
}

_DURATION = re.compile(
    r"(?P<number>[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)\s*(?P<unit>[a-zµμ]*)",
    re.IGNORECASE,
)
_NON_FINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}
_UNIT_LIST = "ns, us, µs, ms or s"


def parse_duration_text(
    text: str,
    *,
    argument: str,
    allow_zero: bool = False,
    error: type[ConfigurationError] = ConfigurationError,
) -> int:
    """``text`` as a whole number of nanoseconds (positive, or >= 0 with ``allow_zero``).

    Raises ``error`` (a ``ConfigurationError``) naming ``argument``, showing the
    text and stating the rule.
    """
    value = text.strip()
    match = _DURATION.fullmatch(value)
    if match is None:
        if value.lower() in _NON_FINITE:
            raise error(f"`{argument}` must be finite (got {text!r})")
        raise error(
            f"`{argument}` must be a number with an optional unit {_UNIT_LIST}, "
            f"plain numbers are seconds (got {text!r})"
        )
    unit = match["unit"]
    # Units are case-sensitive where it matters (ms vs Ms); only accept the exact spellings.
    scale = UNITS_NS.get(unit) if unit else UNITS_NS["s"]
    if scale is None:
        raise error(f"`{argument}` has an unknown unit {unit!r}; use {_UNIT_LIST} (got {text!r})")
    ns = Fraction(match["number"]) * scale
    if ns < 0 or (ns == 0 and not allow_zero):
        rule = "must not be negative" if allow_zero else "must be positive"
        raise error(f"`{argument}` {rule} (got {text!r})")
    if ns.denominator != 1:
        raise error(f"`{argument}` must be a whole number of nanoseconds (got {text!r})")
    return int(ns)


_NS_PER_S = 1_000_000_000


MAX_NS = 2**63 - 1
"""The largest duration accepted (about 292 years): what a signed 64-bit timer holds."""


def to_ns(value: object, argument: str, *, allow_zero: bool = False) -> int:
    """Seconds (int, float, any Real), a ``timedelta`` or text with a unit (``"20ms"``)
    as exact integer nanoseconds."""
    if isinstance(value, str):
        ns = parse_duration_text(value, argument=argument, allow_zero=allow_zero)
    elif isinstance(value, timedelta):
        ns = ((value.days * 86_400 + value.seconds) * 1_000_000 + value.microseconds) * 1000
    elif isinstance(value, numbers.Integral) and not isinstance(value, bool):
        ns = int(value) * _NS_PER_S  # exact, never through a float
    elif isinstance(value, numbers.Real) and not isinstance(value, bool):
        try:
            exact = Fraction(value)  # type: ignore[call-overload]  # a float: its exact value
        except (ValueError, OverflowError, TypeError):  # nan, inf, or not convertible
            raise ConfigurationError(
                f"`{argument}` must be a finite number (got {value!r})"
            ) from None
        scaled = exact * _NS_PER_S
        ns = round(scaled)
        if ns == 0 and scaled > 0:
            raise ConfigurationError(
                f"`{argument}` must be at least 1 ns (got {value!r} s, sub-nanosecond)"
            )
        if ns == 0 and scaled < 0:
            ns = -1  # a negative value is refused as negative, however small
    else:
        raise ConfigurationError(
            f"`{argument}` must be seconds (int or float), a timedelta or text with a unit "
            f"such as '20ms' (got {value!r})"
        )
    _check_ns_value(ns, argument, value, allow_zero=allow_zero)
    return ns


def _check_ns_value(ns: int, argument: str, shown: object, *, allow_zero: bool) -> None:
    if ns < 0 or (ns == 0 and not allow_zero):
        rule = "must not be negative" if allow_zero else "must be positive"
        raise ConfigurationError(f"`{argument}` {rule} (got {shown!r})")
    if ns > MAX_NS:
        raise ConfigurationError(f"`{argument}` must be at most 2**63 - 1 ns (got {shown!r})")


def exact_ns(value: object, argument: str, *, allow_zero: bool) -> int:
    if type(value) is not int:
        raise ConfigurationError(f"`{argument}` must be an int of nanoseconds (got {value!r})")
    _check_ns_value(value, argument, value, allow_zero=allow_zero)
    return value
