"""Checks of user input, written once: every argument of the envs, the baselines and the agents goes through
these, so bad input always raises a :class:`ValueError` that names the argument, what it must be and what
was given.

The rules, the same everywhere:

- bools are never numbers (``True`` is not ``1``), and neither are strings, complex numbers or containers;
- numbers are real and finite, numpy scalars included; a ``float32`` is taken at the value it stands for
  (``np.float32(0.01)`` is 0.01 to float32 precision, see :func:`whole_ratio`);
- a vector is a flat sequence or array of the stated length of such numbers.

Gymnasium's ``classic_control.utils.verify_number_and_cast`` and SB3's one-purpose ``_check_*`` functions are
the models.
"""

from __future__ import annotations

import inspect
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any, Iterable

import numpy as np

__all__ = [
    "MAX_WEIGHT",
    "PARAMETER_RANGE",
    "as_float",
    "check_choice",
    "check_ceiling",
    "check_instance",
    "check_nonnegative",
    "check_number",
    "check_parameter",
    "check_positive",
    "check_real_array",
    "check_vector",
    "check_weights",
    "check_whole",
    "is_real_number",
    "whole_ratio",
]

#: The range of every physical parameter of a robot, in SI units (mass [kg], lengths [m], inertia [kg m^2],
#: speed [m/s]): a micrometre to a thousand kilometres covers every wheeled robot, and keeps every bound derived
#: from them a finite float32 (the largest, the observation's turn rate ``10 a / d``, is at most 1e13, and the
#: reward's squared command errors ``R (2 a / d)^2`` at most 4e30 with :data:`MAX_WEIGHT`).
PARAMETER_RANGE = (1e-6, 1e6)
#: The largest cost weight (``P``, ``R``, the terminal weight): with :data:`PARAMETER_RANGE` every reward, and
#: the early-end penalty ``max(P) max_tracking_error^2`` per second, stays a finite float32.
MAX_WEIGHT = 1e6


def is_real_number(value: Any) -> bool:
    """Whether ``value`` is a real number of Python or numpy (not a bool, a string, a complex or an array)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def as_float(value: Any) -> float:
    """A real number as a Python float; a ``float32`` (or ``float16``) at the shortest decimal that it rounds
    from, so ``np.float32(0.01)`` is 0.01 and not 0.009999999776."""
    if isinstance(value, (np.float32, np.float16)):
        return float(np.format_float_positional(value, unique=True, trim="-"))
    return float(value)


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def check_number(
    name: str, value: Any, low: float | None = None, high: float | None = None, what: str = "a finite number"
) -> float:
    """``value`` as a float, if it is a finite real number in ``[low, high]`` (either end may be None).

    :param name: the argument's name, as the user wrote it (``"control_dt"``, ``"MPCConfig.tol"``).
    :param what: how the message describes a valid value.
    :raises ValueError: naming ``name``, the valid range and the value given.
    """
    if not is_real_number(value) or not math.isfinite(value):
        raise ValueError(f"{name} must be {what}, got {_describe(value)}")
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = f"[{low if low is not None else '-inf'}, {high if high is not None else 'inf'}]"
        raise ValueError(f"{name} must be {what} in {bounds}, got {_describe(value)}")
    return as_float(value)


def check_positive(name: str, value: Any, high: float | None = None, unit: str = "") -> float:
    """``value`` as a float, if it is a finite real number > 0 (and <= ``high`` if given).

    :raises ValueError: naming ``name`` otherwise.
    """
    suffix = f" [{unit}]" if unit else ""
    if not is_real_number(value) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite positive number{suffix}, got {_describe(value)}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be at most {high:g}{suffix}, got {_describe(value)}")
    return as_float(value)


def check_nonnegative(name: str, value: Any, high: float | None = None, unit: str = "") -> float:
    """``value`` as a float, if it is a finite real number >= 0 (and <= ``high`` if given).

    :raises ValueError: naming ``name`` otherwise.
    """
    suffix = f" [{unit}]" if unit else ""
    if not is_real_number(value) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0{suffix}, got {_describe(value)}")
    if high is not None and value > high:
        raise ValueError(f"{name} must be at most {high:g}{suffix}, got {_describe(value)}")
    return as_float(value)


def check_whole(name: str, value: Any, low: int = 0, high: int | None = None) -> int:
    """``value`` as an int, if it is a whole number (a Python or numpy integer, not a bool or a float) in
    ``[low, high]``.

    :raises ValueError: naming ``name`` otherwise.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{name} must be a whole number >= {low}, got {_describe(value)}")
    number = int(value)
    if number < low or (high is not None and number > high):
        upper = f" and <= {high}" if high is not None else ""
        raise ValueError(f"{name} must be a whole number >= {low}{upper}, got {_describe(value)}")
    return number


def check_choice(name: str, value: Any, choices: Iterable[Any], extra: str = "") -> Any:
    """``value`` if it is one of ``choices`` (compared only when ``value`` is hashable, so a list never raises
    a ``TypeError``).

    :param extra: what else is accepted, for the message (``"or a wmr_gym.references.Scenario"``).
    :raises ValueError: naming ``name`` and listing the valid choices.
    """
    options = list(choices)
    try:
        known = value in options if isinstance(value, (str, int, type(None))) and not isinstance(value, bool) else False
    except TypeError:
        known = False
    if not known:
        tail = f" {extra}" if extra else ""
        raise ValueError(f"{name}={_describe(value)} is not known; valid choices: {options}{tail}")
    return value


def check_instance(name: str, value: Any, kind: type | tuple[type, ...], what: str) -> Any:
    """``value`` if it is an instance of ``kind``.

    :param what: the expected type as a user writes it (``"a wmr_gym.RobotParams"``).
    :raises ValueError: naming ``name`` otherwise.
    """
    if not isinstance(value, kind):
        raise ValueError(f"{name} must be {what}, got {_describe(value)}")
    return value


def check_vector(
    name: str,
    value: Any,
    length: int,
    what: str,
    low: float | None = None,
    high: float | None = None,
    broadcast: bool = False,
) -> np.ndarray:
    """``value`` as a float64 array of shape ``(length,)``, if it is a flat sequence or array of that many
    finite real numbers in ``[low, high]``; with ``broadcast``, one number stands for all ``length``.

    Strings, mappings, sets, generators, complex numbers and nested sequences are refused.

    :param what: the entries as a user reads them (``"(x [m], y [m], theta [rad])"``).
    :raises ValueError: naming ``name``, the expected length and the entries' meaning.
    """
    count = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five"}.get(length, str(length))
    expected = f"{count} finite numbers {what}" + (" or one for all" if broadcast else "")
    if broadcast and is_real_number(value):
        entries: list[Any] = [value] * length
    elif isinstance(value, np.ndarray):
        if value.shape != (length,) or value.dtype.kind not in "iuf":
            raise ValueError(f"{name} must be {expected}, got {_describe(value)}")
        entries = list(value)
    elif isinstance(value, Sequence) and not isinstance(value, (str, bytes)) and not isinstance(value, Mapping):
        entries = list(value)
    else:
        raise ValueError(f"{name} must be {expected}, got {_describe(value)}")
    if len(entries) != length or not all(is_real_number(e) and math.isfinite(e) for e in entries):
        raise ValueError(f"{name} must be {expected}, got {_describe(value)}")
    array = np.array([as_float(e) for e in entries])
    if (low is not None and np.any(array < low)) or (high is not None and np.any(array > high)):
        bounds = f"[{low if low is not None else '-inf'}, {high if high is not None else 'inf'}]"
        raise ValueError(f"{name} must be {expected} in {bounds}, got {_describe(value)}")
    return array


def check_parameter(name: str, value: Any, unit: str) -> float:
    """``value`` as a float, if it is a physical parameter: a finite real number in :data:`PARAMETER_RANGE`.

    :param unit: its unit, for the message (``"kg"``).
    :raises ValueError: naming ``name``, the range and the value given.
    """
    low, high = PARAMETER_RANGE
    return check_number(name, value, low, high, f"a finite positive number [{unit}]")


def check_weights(name: str, value: Any, length: int, what: str) -> np.ndarray:
    """``value`` as a float64 array of ``length`` cost weights in ``[0, MAX_WEIGHT]`` (a sequence or an array of
    that many real numbers; one number for a vector is refused, as are bools and strings).

    :param what: the entries as a user reads them (``"(weights of x_e, y_e)"``).
    :raises ValueError: naming ``name``.
    """
    return check_vector(name, value, length, what, low=0.0, high=MAX_WEIGHT)


def check_real_array(name: str, value: Any, shape_text: str) -> np.ndarray:
    """``value`` as a numpy array of real numbers (integers or floats, any shape), if it is an array or a (nested)
    sequence of them.

    :param shape_text: the expected shape, for the message (``"(2,)"``, ``"(n_envs, 68)"``).
    :raises ValueError: naming ``name``, for strings, bytes, mappings, sets, generators, ragged nesting, and
        entries that are not real numbers (strings, complex numbers, bools, objects).
    """
    if isinstance(value, np.ndarray):
        array = value
    else:
        if isinstance(value, (str, bytes, Mapping, set, frozenset)) or inspect.isgenerator(value) or value is None:
            raise ValueError(
                f"{name} must be an array of real numbers of shape {shape_text}, got "
                f"{type(value).__name__} {_describe(value)}"
            )
        try:
            array = np.asarray(value)
        except (TypeError, ValueError) as error:
            raise ValueError(
                f"{name} must be an array of real numbers of shape {shape_text}, got {_describe(value)} ({error})"
            ) from None
    if array.dtype.kind not in "iuf":
        raise ValueError(
            f"{name} must be an array of real numbers of shape {shape_text}, got {array.dtype} "
            f"entries: {_describe(value)}"
        )
    return array


def check_ceiling(name: str, count: float, limit: int, what: str, cost: str) -> None:
    """Refuse a size or rate argument that would make ``count`` exceed ``limit``.

    :param what: what is counted (``"reference table rows"``).
    :param cost: the memory or time it would have taken, as a user reads it (``"12 GiB"``).
    :raises ValueError: naming ``name``, the limit and the cost.
    """
    if count > limit:
        raise ValueError(
            f"{name} would need {count:.4g} {what}, above the limit of {limit:,} ({cost}); choose a smaller {name}"
        )


def whole_ratio(name: str, value: float, of_name: str, of: float) -> int:
    """``of / value`` as a whole number >= 1, if ``value`` divides ``of`` a whole number of times.

    The tolerance is float32's (about 1e-7 relative), so an argument given as ``np.float32(0.01)`` divides
    0.01-based periods as the 0.01 it stands for.

    :raises ValueError: naming ``name`` and suggesting a value that divides.
    """
    ratio = of / value
    n = round(ratio) if math.isfinite(ratio) else 0
    if n < 1 or abs(ratio - n) > 2e-7 * max(1.0, ratio):
        suggestion = of / max(1, n)
        raise ValueError(
            f"{name}={value:g} must divide {of_name}={of:g} a whole number of times "
            f"(got {of_name}/{name} = {ratio:.6g}); e.g. {name}={suggestion:g}"
        )
    return n
