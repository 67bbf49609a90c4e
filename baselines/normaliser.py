"""The observation normaliser of every learned policy: fit in training, stored in the checkpoint, applied at test time.

A policy's network sees ``(observation - mean) / divisor`` with

    divisor = sqrt(variance + floor²)

per observation component, the mean and variance measured on training observations. The
floor (:data:`OBS_STD_FLOOR`, 1 by default, a config field of every trainer) keeps a
component that hardly varies in training (the desired radius of a single task, a static
target's zero acceleration) from being amplified: a formation or target unlike the training
ones then reaches the network at its own scale instead of blown up by ``1 / std``. SB3's
``VecNormalize`` divides by ``sqrt(var + epsilon)``, the same formula with ``epsilon =
floor²``. Checkpoints store ``obs_mean`` and ``obs_std`` (the divisor).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional, Sequence

import numpy as np

__all__ = ["OBS_STD_FLOOR", "MIN_DIVISOR", "ObservationNormaliser"]

OBS_STD_FLOOR = 1.0
# A stored divisor is never used below this, so a zero in a hand-made checkpoint cannot divide by zero.
MIN_DIVISOR = 1e-8


@dataclass(frozen=True)
class ObservationNormaliser:
    """``(obs - mean) / divisor``, both ``(obs_dim,)`` float64."""

    mean: np.ndarray
    divisor: np.ndarray

    @classmethod
    def fit(cls, observations: np.ndarray, floor: float = OBS_STD_FLOOR) -> ObservationNormaliser:
        """Measured on ``observations (M, obs_dim)``."""
        rows = np.asarray(observations, dtype=np.float64).reshape(-1, np.shape(observations)[-1])
        return cls.from_moments(rows.mean(axis=0), rows.var(axis=0), floor)

    @classmethod
    def from_moments(cls, mean: Sequence[float], variance: Sequence[float], floor: float = OBS_STD_FLOOR) -> ObservationNormaliser:
        """From a mean and a variance (running statistics, or sums over episodes)."""
        mean = np.asarray(mean, dtype=np.float64)
        variance = np.maximum(np.asarray(variance, dtype=np.float64), 0.0)
        return cls(mean, np.sqrt(variance + float(floor) ** 2))

    @classmethod
    def from_checkpoint(cls, mean: Optional[Sequence[float]], divisor: Optional[Sequence[float]]) -> Optional[ObservationNormaliser]:
        """The stored statistics (``obs_mean``, ``obs_std``); ``None`` when the checkpoint has none."""
        if mean is None or divisor is None:
            return None
        return cls(np.asarray(mean, dtype=np.float64), np.maximum(np.asarray(divisor, dtype=np.float64), MIN_DIVISOR))

    def apply(self, observations: Any) -> np.ndarray:
        """Normalised observations ``(..., obs_dim)`` (float64)."""
        return (np.asarray(observations, dtype=np.float64) - self.mean) / self.divisor

    def checkpoint_fields(self) -> Dict[str, list]:
        """``{"obs_mean": [...], "obs_std": [...]}`` as checkpoints store them."""
        return {"obs_mean": self.mean.tolist(), "obs_std": self.divisor.tolist()}
