"""Input checks and defaults that every theory module uses."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from formation_marl.controller import ExpertGains
from formation_marl.validation import is_real_number

TWO_PI = 2.0 * math.pi
# The paper's simulation gains (λ1 = λ2 = μ = 1, σ = -1); frozen, so safe as a default.
DEFAULT_GAINS = ExpertGains()


def gap_vector(d: Any) -> np.ndarray:
    """``d`` as a float array ``(N,)``, ``N >= 2``, every entry finite and > 0."""
    try:
        gaps = np.array(d, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"d must be a sequence of numbers, got {d!r}") from None
    if gaps.ndim != 1 or gaps.size < 2:
        raise ValueError(f"d must be one-dimensional with at least 2 entries, got shape {gaps.shape}")
    if not np.all(np.isfinite(gaps)) or np.any(gaps <= 0.0):
        raise ValueError(f"d must be finite and > 0, got {gaps.tolist()}")
    return gaps


def checked_number(name: str, value: Any, positive: bool = False) -> float:
    """``value`` as a finite ``float`` (``> 0`` when ``positive``); errors name ``name``."""
    if not is_real_number(value):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value
