"""Input checks shared by every layer: what counts as a number, an integer, a real array.

Each caller writes its own message (it knows the field's name and what it expects); these
predicates decide the one question they all ask. A ``bool`` is never a number here, though
Python treats it as an ``int``: ``dt=True`` is a typo, not a control period of 1.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["is_real_number", "is_integer", "positive_number", "as_real_array"]


def is_real_number(value: Any) -> bool:
    """Whether ``value`` is a real scalar (Python or numpy int or float), not a ``bool``."""
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer, np.floating))


def is_integer(value: Any) -> bool:
    """Whether ``value`` is an integer scalar (Python or numpy), not a ``bool``."""
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def positive_number(name: str, value: Any) -> float:
    """``value`` as a float; ``TypeError`` if it is not a real number, ``ValueError`` naming
    ``name`` unless it is finite and > 0."""
    if not is_real_number(value):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def as_real_array(value: Any, what: str, dtype: Any = np.float64, expected: str = "a numeric array") -> np.ndarray:
    """``value`` as a real array of ``dtype``; ``TypeError`` for complex input (numpy would drop
    the imaginary part silently) and ``ValueError`` for non-numeric input, both naming ``what``."""
    if isinstance(value, (np.ndarray, np.generic)) and np.iscomplexobj(value):
        raise TypeError(f"{what} must be real, got a complex array of shape {np.shape(value)}")
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be {expected}, got {value!r}") from None
