"""Argument checks shared by the package: one place for "a positive finite number", "a non-negative int"; and the
caller's line for a warning."""

from __future__ import annotations

import math
import numbers
import os
import sys

import torch
from torch import Tensor

__all__ = ["bounded_int", "caller_level", "finite_real", "flag", "nonnegative_int", "positive_finite", "positive_int"]

_PACKAGE = os.path.dirname(os.path.abspath(__file__)) + os.sep
_OPTIM = os.path.dirname(os.path.abspath(torch.optim.__file__)) + os.sep  # (an LR scheduler wraps step there)


def finite_real(value: object, what: str) -> float:
    """``value`` as a float if it is a real number (not a bool or a string) and finite.

    A 0-d (or one-element) real tensor counts as a number.

    Raises:
        TypeError: ``value`` is not a real number.
        ValueError: it is NaN or infinite.
    """
    tensor = isinstance(value, Tensor) and value.numel() == 1 and value.dtype.is_floating_point
    if not (tensor or (isinstance(value, numbers.Real) and not isinstance(value, bool))):
        raise TypeError(f"{what} must be a real number, got {type(value).__name__} {value!r:.80}")
    try:
        number = float(value)  # type: ignore[arg-type]
    except OverflowError:  # an int beyond float's range
        number = math.inf
    except (RuntimeError, NotImplementedError) as err:  # a tensor without data (meta)
        raise TypeError(f"{what} must be a real number, got a tensor that has no value ({err})") from None
    if not math.isfinite(number):
        raise ValueError(f"{what} must be finite, got {number!r}")
    return number


def positive_finite(value: object, what: str) -> float:
    """``value`` as a float, checked real, finite and > 0."""
    number = finite_real(value, what)
    if not number > 0:
        raise ValueError(f"{what} must be positive, got {number!r}")
    return number


def flag(value: object, what: str) -> bool:
    """``value`` checked a bool (a string such as ``"no"`` would read as true)."""
    if not isinstance(value, bool):
        raise TypeError(f"{what} must be True or False, got {type(value).__name__} {value!r}")
    return value


def _int(value: object, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{what} must be an int, got {type(value).__name__} {value!r}")
    return int(value)


def nonnegative_int(value: object, what: str) -> int:
    """``value`` as an int, checked integral (not a bool) and >= 0."""
    number = _int(value, what)
    if number < 0:
        raise ValueError(f"{what} must be a non-negative int, got {number}")
    return number


def positive_int(value: object, what: str) -> int:
    """``value`` as an int, checked integral (not a bool) and >= 1."""
    number = _int(value, what)
    if number < 1:
        raise ValueError(f"{what} must be a positive int, got {number}")
    return number


def bounded_int(value: object, what: str, lo: int, hi: int | None = None) -> int:
    """``value`` as an int, checked integral (not a bool) and in ``[lo, hi]`` (``hi=None``: ``>= lo``).

    Raises:
        ValueError: naming ``what`` and the range (a value of another type too: the range is what to give).
    """
    want = f"an int >= {lo}" if hi is None else f"an int in [{lo}, {hi}]"
    if (
        isinstance(value, bool)
        or not isinstance(value, numbers.Integral)
        or not lo <= value <= (value if hi is None else hi)
    ):
        raise ValueError(f"{what} must be {want}, got {value!r}")
    return int(value)


def caller_level() -> int:
    """The ``stacklevel`` that points a warning given by the function calling this one at the first frame outside
    lexalm and ``torch.optim`` (the user's line; an LR scheduler wraps the optimizer's ``step`` in ``torch.optim``),
    however deep inside the package the warning is given."""
    frame, level = sys._getframe(2), 2  # the warning function's caller is level 2 from warnings.warn's view
    while frame is not None and frame.f_code.co_filename.startswith((_PACKAGE, _OPTIM)):
        frame, level = frame.f_back, level + 1
    return level
