"""Compare a computed value with a number as a paper or book prints it, rounded.

A printed "-0.7538" says only that the true value lies in [-0.75385, -0.75375]. When the exact value
is a round number on that boundary (-0.75375 is a sum of two-decimal data over 8), the floating-point
result lands on either side of it depending on the BLAS and library versions. So a value "rounds to"
its print when it lies within half a unit of the last printed digit plus a tiny slack, never more.

The slack is 1e-9 of the printed magnitude, capped at 1 % of that half unit. The rounding error of
the fits behind these numbers grows with the magnitude of the value (in actual units a coefficient of
-1.925 comes out 3.4e-13 off, well over a thousand ulps), so the slack is relative; 1e-9 is thousands
of times that error. The cap keeps it a small fraction of the printed precision even for a value printed
with many digits, so it absorbs floating-point noise on a rounding boundary and can never turn a
misprint into a match. Where our value truly differs from the print, the test asserts our value (as
docs/paper-reproduction.md gives it) and says what is printed.
"""

from __future__ import annotations

import math
from decimal import Decimal

RELATIVE_SLACK = 1e-9
MAX_SLACK_OF_HALF_UNIT = 0.01


def half_unit(printed: str) -> float:
    """Half a unit of the last digit of ``printed`` ("-0.7538" -> 5e-5, "1131" -> 0.5)."""
    exponent = Decimal(printed.strip()).as_tuple().exponent
    if not isinstance(exponent, int):
        raise ValueError(f"not a finite printed number: {printed!r}")
    return 0.5 * 10.0**exponent


def rounding_tolerance(printed: str) -> float:
    """The distance from ``float(printed)`` within which a value rounds to ``printed``."""
    half = half_unit(printed)
    return half + min(RELATIVE_SLACK * abs(float(printed)), MAX_SLACK_OF_HALF_UNIT * half)


def rounds_to(value: float, printed: str) -> bool:
    """True when ``value`` rounds to ``printed``, given as the printed string (e.g. "-0.7538")."""
    if not isinstance(printed, str):
        raise TypeError(f"give the printed value as the string that is printed, not {printed!r}")
    value = float(value)
    return math.isfinite(value) and abs(value - float(printed)) <= rounding_tolerance(printed)


def assert_rounds_to(value: float, printed: str, what: str = "") -> None:
    """Assert that ``value`` rounds to the printed number ``printed``; ``what`` names it in the message."""
    if not rounds_to(value, printed):
        tol = rounding_tolerance(printed)
        label = f"{what}: " if what else ""
        raise AssertionError(
            f"{label}{float(value)!r} does not round to the printed {printed} "
            f"(allowed {float(printed) - tol!r} .. {float(printed) + tol!r})"
        )
