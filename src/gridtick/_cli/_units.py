"""Command-line values with units, parsed exactly into integer nanoseconds.

``250us``, ``1ms``, ``1.5ms``, ``500ns``, ``2s``, ``2`` (a plain number is
seconds). Decimal text goes through ``Fraction``, never a float, so ``1.1ms``
is exactly 1 100 000 ns. A value that is not a whole number of nanoseconds is
rejected rather than rounded, like a sub-nanosecond period in the library.
"""

from __future__ import annotations

import re
from fractions import Fraction

from .._exceptions import ConfigurationError

__all__ = ["UNITS_NS", "UsageError", "format_ns", "parse_duration_ns", "parse_positive_int"]


class UsageError(ConfigurationError):
    """A command-line value was rejected; the message names the flag, value and rule."""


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


def parse_duration_ns(text: str, *, flag: str) -> int:
    """``text`` as a positive whole number of nanoseconds; ``UsageError`` naming ``flag``."""
    value = text.strip()
    match = _DURATION.fullmatch(value)
    if match is None:
        if value.lower() in _NON_FINITE:
            raise UsageError(f"`{flag}` must be finite (got {text!r})")
        raise UsageError(
            f"`{flag}` must be a number with an optional unit {_UNIT_LIST}, "
            f"plain numbers are seconds (got {text!r})"
        )
    unit = match["unit"]
    # Units are case-sensitive where it matters (ms vs Ms); only accept the exact spellings.
    scale = UNITS_NS.get(unit) if unit else UNITS_NS["s"]
    if scale is None:
        raise UsageError(f"`{flag}` has an unknown unit {unit!r}; use {_UNIT_LIST} (got {text!r})")
    ns = Fraction(match["number"]) * scale
    if ns <= 0:
        raise UsageError(f"`{flag}` must be positive (got {text!r})")
    if ns.denominator != 1:
        raise UsageError(f"`{flag}` must be a whole number of nanoseconds (got {text!r})")
    return int(ns)


def parse_positive_int(
    text: str, *, flag: str, minimum: int = 1, maximum: int | None = None
) -> int:
    """``text`` as an int in ``[minimum, maximum]``; ``UsageError`` naming ``flag``."""
    try:
        value = int(text.strip(), 10)
    except ValueError:
        raise UsageError(f"`{flag}` must be an integer (got {text!r})") from None
    if maximum is None:
        if value < minimum:
            raise UsageError(f"`{flag}` must be >= {minimum} (got {text!r})")
    elif not minimum <= value <= maximum:
        raise UsageError(f"`{flag}` must be in [{minimum}, {maximum}] (got {text!r})")
    return value


def format_ns(ns: int) -> str:
    """A short human form of a duration: ``1ms``, ``250us``, ``1.5ms``, ``2s``."""
    for unit, scale in (("s", 1_000_000_000), ("ms", 1_000_000), ("us", 1_000)):
        if abs(ns) >= scale:
            return f"{float(Fraction(ns, scale)):g}{unit}"
    return f"{ns}ns"
