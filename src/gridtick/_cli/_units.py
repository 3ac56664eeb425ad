"""Command-line values with units, parsed exactly into integer nanoseconds.

``250us``, ``1ms``, ``1.5ms``, ``500ns``, ``2s``, ``2`` (a plain number is
seconds). Decimal text goes through ``Fraction``, never a float, so ``1.1ms``
is exactly 1 100 000 ns. A value that is not a whole number of nanoseconds is
rejected rather than rounded, like a sub-nanosecond period in the library.
"""

from __future__ import annotations

from fractions import Fraction

from .._exceptions import ConfigurationError
from .._units import UNITS_NS, parse_duration_text

__all__ = ["UNITS_NS", "UsageError", "format_ns", "parse_duration_ns", "parse_positive_int"]


class UsageError(ConfigurationError):
    """A command-line value was rejected; the message names the flag, value and rule."""


def parse_duration_ns(text: str, *, flag: str) -> int:
    """``text`` as a positive whole number of nanoseconds; ``UsageError`` naming ``flag``."""
    return parse_duration_text(text, argument=flag, error=UsageError)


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
