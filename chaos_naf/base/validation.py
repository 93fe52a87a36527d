"""Checks of user-supplied values, shared by every module: one message format, ``ValueError``.

Each check returns the value in its canonical type (``int``, ``float``, a float array) or raises a
``ValueError`` of one line that names the value and says what is allowed. Booleans are never
numbers here (``True`` is not a count of 1), and numpy scalars are accepted and converted.
"""
from __future__ import annotations

import math
import numbers
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

if TYPE_CHECKING:
    import torch
    from numpy.typing import ArrayLike

__all__ = ["check_integer", "check_number", "check_positive", "check_vector", "check_states", "as_batch",
           "check_finite", "check_real_vector", "check_seeds", "resolve_device"]


def check_integer(name: str, value: Any, minimum: int | None = 1) -> int:
    """``value`` as an ``int`` >= ``minimum`` (None: any integer); booleans and floats are refused."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Integral, np.integer)):
        raise ValueError(f"{name} must be an integer{_at_least(minimum)}; got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be an integer{_at_least(minimum)}; got {value!r}")
    return value


def _at_least(minimum) -> str:
    return "" if minimum is None else f" >= {minimum}"


def check_number(name: str, value: Any, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False, allow_inf: bool = False) -> float:
    """``value`` as a finite ``float`` (``allow_inf``: +-inf too) in the interval given by ``low``,
    ``high`` (closed unless ``low_open``/``high_open``); booleans and strings are refused."""
    allowed = _interval(low, high, low_open, high_open)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Real, np.floating, np.integer)):
        raise ValueError(f"{name} must be a {'number' if allow_inf else 'finite number'}{allowed}; got {value!r}")
    number = float(value)
    if math.isnan(number) or (math.isinf(number) and not allow_inf):
        raise ValueError(f"{name} must be a finite number{allowed}; got {value!r}")
    if low is not None and (number < low or (low_open and number == low)):
        raise ValueError(f"{name} must be a number{allowed}; got {value!r}")
    if high is not None and (number > high or (high_open and number == high)):
        raise ValueError(f"{name} must be a number{allowed}; got {value!r}")
    return number


def _interval(low, high, low_open, high_open) -> str:
    if low is None and high is None:
        return ""
    if high is None:
        return f" {'>' if low_open else '>='} {low:g}"
    if low is None:
        return f" {'<' if high_open else '<='} {high:g}"
    return f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def resolve_device(device: "str | torch.device", name: str = "device") -> "torch.device":
    """``device`` (a name such as ``"cpu"``, ``"cuda"`` or ``"cuda:1"``, or a ``torch.device``) as
    the ``torch.device`` the learners' networks are put on, when this machine has it: the CPU
    (``cpu`` or ``cpu:0``) or a CUDA GPU that torch sees. Anything else is a ``ValueError`` of one
    line naming the value and what this machine allows. torch is imported on the first call, so
    the import of this module stays light."""
    import torch

    shown = repr(str(device)) if isinstance(device, torch.device) else repr(device)
    if isinstance(device, torch.device):
        parsed = device
    else:
        parsed = None
        if isinstance(device, str) and device.strip():
            try:
                parsed = torch.device(device)
            except (RuntimeError, TypeError, ValueError):
                pass
        if parsed is None:
            raise ValueError(f"{name} must be a torch device name such as 'cpu' or 'cuda'; got {shown}")
    if parsed.type == "cpu":
        if parsed.index not in (None, 0):
            raise ValueError(f"{name} must be 'cpu' (or 'cpu:0') for the CPU; got {shown}")
        return parsed
    if parsed.type != "cuda":
        raise ValueError(f"{name} must be 'cpu' or 'cuda'; got {shown}")
    if not torch.cuda.is_available():
        raise ValueError(f"{name} must be 'cpu' on this machine (torch sees no CUDA GPU here); got {shown}")
    count = torch.cuda.device_count()
    if parsed.index is not None and parsed.index >= count:
        raise ValueError(f"{name} must be 'cpu', 'cuda' or one of cuda:0..cuda:{count - 1} "
                         f"(torch sees {count} CUDA GPU(s) here); got {shown}")
    return parsed


def check_positive(name: str, value: Any, allow_inf: bool = False) -> float:
    """``value`` as a float > 0 (finite unless ``allow_inf``)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number; got {value!r}") from None
    if isinstance(value, (bool, np.bool_)) or not (number > 0 and (allow_inf or math.isfinite(number))):
        raise ValueError(f"{name} must be a positive{'' if allow_inf else ' finite'} number; got {value!r}")
    return number


def check_vector(name: str, value: ArrayLike, size: int) -> np.ndarray:
    """``value`` as a finite float vector of ``size`` entries (a scalar is a vector of one)."""
    try:
        array = np.asarray(value, dtype=float).reshape(-1) if np.ndim(value) else np.full(1, float(value))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must hold {size} finite number(s); got {value!r}") from None
    if array.shape != (size,):
        raise ValueError(f"{name} must hold {size} number(s); got shape {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite; got {array.tolist()}")
    return array


def check_states(x: ArrayLike, n: int) -> np.ndarray:
    """States as a float array of shape (N, n)."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != n:
        raise ValueError(f"states must have shape (N, {n}); got {x.shape}")
    return x


def as_batch(name: str, value: ArrayLike, width: int) -> np.ndarray:
    """``value`` as a float array of shape (N, width); a single row (width,) is N = 1."""
    array = np.asarray(value, dtype=float)
    if array.ndim == 1 and array.shape[0] == width:
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}); got shape {np.shape(value)}")
    return array


def check_finite(**values: Any) -> None:
    """A ValueError naming the first parameter that is not a finite number."""
    for label, value in values.items():
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (numbers.Real, np.floating, np.integer)) \
                or not np.isfinite(value):
            raise ValueError(f"{label} must be a finite number; got {value!r}")


def _holds_boolean_or_text(value) -> bool:
    if isinstance(value, (bool, np.bool_, str, bytes)):
        return True
    if isinstance(value, (list, tuple)):
        return any(_holds_boolean_or_text(v) for v in value)
    return False


def check_real_vector(name: str, value: Any, size: int) -> np.ndarray:
    """``value`` as a finite float vector of ``size`` entries (any shape holding ``size`` numbers);
    booleans, text and other objects are refused, not read as numbers."""
    problem = f"{name} must be {size} finite number(s); got {value!r}"
    if _holds_boolean_or_text(value):
        raise ValueError(problem)
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(problem) from None
    if array.dtype.kind not in "iuf":
        raise ValueError(problem)
    array = array.astype(float).reshape(-1)
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(problem)
    return array


def check_seeds(seeds: Iterable[int]) -> list[int]:
    """``seeds`` as a non-empty list of distinct integers >= 0 (one per learner); a bare number,
    text, booleans and floats are refused."""
    if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
        raise ValueError(f"seeds must be a sequence of integers >= 0; got {seeds!r}")
    seeds = [check_integer("a seed", s, 0) for s in seeds]
    if not seeds:
        raise ValueError("seeds must hold at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct; got {seeds}")
    return seeds
