"""Factor descriptions and the coded <-> actual transformation.

A factor with a range maps ``low`` to coded -1 and ``high`` to coded +1; a factor without a range is
already coded (actual == coded).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from demcal.errors import DemcalError

# Matched whole (fullmatch). '-' is allowed after the first character so that a study's parameter paths
# (contacts.stalk-stalk.restitution) are factor names as they stand; it never starts a name, so the sign
# of a generator word (x5=-x1*x2) stays unambiguous, and terms are joined by ':', '*' and '^', not '-'.
NAME_PATTERN = r"[A-Za-z_][A-Za-z0-9_.-]*"
_NAME = re.compile(NAME_PATTERN)


@dataclass(frozen=True)
class Factor:
    """One design factor.

    ``low``/``high`` are the actual values coded as -1/+1. Leave both as None for a factor whose
    values are already coded.
    """

    name: str
    low: float | None = None
    high: float | None = None

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.name):
            raise DemcalError(
                f"factor name {self.name!r} is not valid (use letters, digits, '_', '.' or '-', "
                "starting with a letter or '_')"
            )
        if (self.low is None) != (self.high is None):
            raise DemcalError(f"factor {self.name}: give both low and high, or neither")
        if self.low is not None and self.high is not None:
            if not (math.isfinite(self.low) and math.isfinite(self.high)):
                raise DemcalError(f"factor {self.name}: low and high must be finite numbers")
            if self.low >= self.high:
                raise DemcalError(
                    f"factor {self.name}: low ({self.low:g}) must be smaller than high ({self.high:g})"
                )

    @property
    def coded_only(self) -> bool:
        """True when the factor has no range, i.e. its values are already coded."""
        return self.low is None

    @property
    def center(self) -> float:
        """Actual value at coded 0."""
        return 0.0 if self.low is None else (self.low + self.high) / 2.0  # type: ignore[operator]

    @property
    def half_range(self) -> float:
        """Actual distance that corresponds to one coded unit."""
        return 1.0 if self.low is None else (self.high - self.low) / 2.0  # type: ignore[operator]

    def to_coded(self, actual: ArrayLike) -> np.ndarray:
        """Coded value(s) of actual value(s)."""
        return (np.asarray(actual, dtype=float) - self.center) / self.half_range

    def to_actual(self, coded: ArrayLike) -> np.ndarray:
        """Actual value(s) of coded value(s)."""
        return self.center + np.asarray(coded, dtype=float) * self.half_range

    def spec(self) -> str:
        """The ``name=low:high`` text that parses back to this factor."""
        return self.name if self.low is None else f"{self.name}={self.low:g}:{self.high:g}"


def parse_number(text: str, what: str) -> float:
    """A finite number from a command-line text; DemcalError naming `what` for text, nan or inf."""
    try:
        value = float(text)
    except ValueError:
        raise DemcalError(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise DemcalError(f"{what}: {text!r} is not a finite number")
    return value


def parse_factors(spec: str) -> list[Factor]:
    """Parse ``"x1=0.3:0.7,x2=0.5:0.9,x3"`` into factors (``x3`` is already coded)."""
    if not spec or not spec.strip():
        raise DemcalError("--factors is empty: give e.g. x1=0.3:0.7,x2=0.5:0.9")
    factors: list[Factor] = []
    for item in spec.split(","):
        item = item.strip()
        if not item:
            raise DemcalError(f"--factors {spec!r}: empty entry")
        if "=" in item:
            name, rng = (s.strip() for s in item.split("=", 1))
            parts = rng.split(":")
            if len(parts) != 2:
                raise DemcalError(f"factor {name}: range {rng!r} must be low:high")
            low = parse_number(parts[0].strip(), f"factor {name} low")
            high = parse_number(parts[1].strip(), f"factor {name} high")
            factors.append(Factor(name, low, high))
        else:
            factors.append(Factor(item))
    names = [f.name for f in factors]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise DemcalError(f"--factors names a factor more than once: {', '.join(dupes)}")
    return factors


def check_unique(factors: list[Factor]) -> None:
    """Raise DemcalError when factor names repeat or the list is empty."""
    if not factors:
        raise DemcalError("no factors given")
    names = [f.name for f in factors]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise DemcalError(f"factor named more than once: {', '.join(dupes)}")
