"""One set of checks for option values: a choice among names, a number in a range, a finite number.

Each check returns the value it accepted and raises one line that names the option, what it must
be and what it got, e.g. ``model.map_source must be one of pred, gt, none, got 'hd'``.

Which error: a registered component's constructor lets the default ``ValueError`` through (the
registry prefixes it with the component's kind and name and reports it as a
:class:`~pipkit.errors.ComponentValueError`); code that checks a top-level config key passes
``error=ConfigError``. Either way the CLI prints one line without a traceback.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from numbers import Real
from typing import TypeVar

T = TypeVar("T")


def check_choice(name: str, value: T, choices: Iterable[T], error: type[Exception] = ValueError) -> T:
    """``value`` if it is one of ``choices``, else ``error("<name> must be one of a, b, got 'x'")``."""
    options = tuple(choices)
    if value not in options:
        raise error(f"{name} must be one of {', '.join(str(c) for c in options)}, got {value!r}")
    return value


def check_finite(name: str, value: object, error: type[Exception] = ValueError) -> float:
    """``float(value)`` if it is a real number that is neither NaN nor infinite (a bool is not a number)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise error(f"{name} must be a number, got {value!r}")
    if not math.isfinite(float(value)):
        raise error(f"{name} must be a finite number, got {value!r}")
    return float(value)


def check_range(
    name: str,
    value: object,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    error: type[Exception] = ValueError,
) -> float:
    """``float(value)`` if it is finite and within ``[low, high]`` (``(low, ...`` with ``low_open``,
    ``..., high)`` with ``high_open``; ``None`` leaves that side unbounded), else one line such as
    ``optim.lr must be in (0, inf), got -1.0``."""
    number = check_finite(name, value, error)
    below = low is not None and (number <= low if low_open else number < low)
    above = high is not None and (number >= high if high_open else number > high)
    if below or above:
        left = "(" if low_open or low is None else "["
        right = ")" if high_open or high is None else "]"
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        raise error(f"{name} must be in {left}{lo}, {hi}{right}, got {value!r}")
    return number


def check_positive(name: str, value: object, error: type[Exception] = ValueError) -> float:
    """``float(value)`` if it is finite and > 0."""
    return check_range(name, value, 0.0, None, low_open=True, error=error)


def check_bool(name: str, value: object, error: type[Exception] = ValueError) -> bool:
    """``value`` if it is a bool (``true`` / ``false`` in a config), else one line naming the option."""
    if not isinstance(value, bool):
        raise error(f"{name} must be true or false, got {value!r}")
    return value


def check_nonnegative_int(name: str, value: object, error: type[Exception] = ValueError) -> int:
    """``value`` if it is an integer >= 0 (a bool or a float with a fraction is not)."""
    if isinstance(value, bool) or not isinstance(value, Real) or int(value) != value or value < 0:
        raise error(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


def check_positive_int(name: str, value: object, error: type[Exception] = ValueError) -> int:
    """``value`` if it is an integer > 0 (a bool or a float with a fraction is not)."""
    if isinstance(value, bool) or not isinstance(value, Real) or int(value) != value or value <= 0:
        raise error(f"{name} must be a positive integer, got {value!r}")
    return int(value)
