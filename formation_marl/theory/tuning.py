"""Layout gains ``λ1, λ2`` that make the gap subsystem ``Φ(d)`` decay fastest."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np
from scipy import optimize

from formation_marl.theory.laplacian import laplacian_eigenvalues, layout_decay_rate_from_eta
from formation_marl.validation import is_integer

__all__ = ["TunedLayoutGains", "tune_layout_gains"]


@dataclass(frozen=True)
class TunedLayoutGains:
    """Result of :func:`tune_layout_gains`: gains and the decay rate of ``Φ(d)`` they give."""

    lam1: float
    lam2: float
    decay_rate: float


def tune_layout_gains(
    d: Sequence[float],
    lam1_bounds: Tuple[float, float] = (0.05, 5.0),
    lam2_bounds: Tuple[float, float] = (0.05, 5.0),
    grid_size: int = 81,
) -> TunedLayoutGains:
    """``λ1, λ2`` within bounds maximising
    :func:`~formation_marl.theory.laplacian.layout_decay_rate` of ``Φ(d)``.

    The rate grows without limit with the gains (a complex pair's real part is
    ``-(λ2 η + 1)/2``), so the bounds are the real design choice: they stand for the
    acceleration budget and the control period. A log-spaced grid finds the basin and
    Nelder-Mead (on log gains, clipped to the bounds) polishes it.

    This tunes the reduced gap model only; the full closed loop couples gaps with the
    radial dynamics (see :func:`~formation_marl.theory.linearisation.formation_jacobian`),
    whose rate no layout gain changes.
    """
    for name, bounds in (("lam1_bounds", lam1_bounds), ("lam2_bounds", lam2_bounds)):
        try:
            low, high = (float(value) for value in bounds)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a pair (low, high), got {bounds!r}") from None
        if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low < high):
            raise ValueError(f"{name} must satisfy 0 < low < high (finite), got {bounds!r}")
    if not is_integer(grid_size) or grid_size < 2:
        raise ValueError(f"grid_size must be an integer >= 2, got {grid_size!r}")
    eta = laplacian_eigenvalues(d)[1:]
    log_low = np.log([lam1_bounds[0], lam2_bounds[0]])
    log_high = np.log([lam1_bounds[1], lam2_bounds[1]])
    lam1_grid, lam2_grid = np.meshgrid(
        np.geomspace(*lam1_bounds, grid_size), np.geomspace(*lam2_bounds, grid_size), indexing="ij"
    )
    rates = layout_decay_rate_from_eta(eta, lam1_grid, lam2_grid)
    best = np.unravel_index(np.argmax(rates), rates.shape)
    start = np.log([lam1_grid[best], lam2_grid[best]])

    def negative_rate(log_gains: np.ndarray) -> float:
        lam1, lam2 = np.exp(np.clip(log_gains, log_low, log_high))
        return -float(layout_decay_rate_from_eta(eta, lam1, lam2))

    result = optimize.minimize(negative_rate, start, method="Nelder-Mead", options={"xatol": 1e-9, "fatol": 1e-12})
    candidates = [start, np.clip(result.x, log_low, log_high)]
    chosen = min(candidates, key=negative_rate)
    lam1, lam2 = np.exp(chosen)
    return TunedLayoutGains(lam1=float(lam1), lam2=float(lam2), decay_rate=-negative_rate(chosen))
