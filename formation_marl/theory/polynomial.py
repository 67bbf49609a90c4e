"""One agent at its circle: the paper's characteristic polynomial and the Routh-Hurwitz test."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from formation_marl.theory._shared import checked_number

__all__ = ["single_agent_characteristic_polynomial", "RouthHurwitz", "routh_hurwitz"]


def single_agent_characteristic_polynomial(R: float, omega: float, mu: float = 1.0, sigma: float = -1.0) -> np.ndarray:
    """Coefficients (highest power first) of the paper's characteristic polynomial at the
    circling equilibrium ``ρ = R``, ``dα/dt = Ω``:

        λ³ + 2 λ² + [(2Ω - 1)² + 1 + μ R^(σ+1)] λ + μ R^(σ+1),   shape (4,).

    The paper derives it for ``Ω ≠ 0`` in polar coordinates; linearising in Cartesian
    coordinates of a co-rotating frame
    (:func:`~formation_marl.theory.linearisation.single_agent_jacobian`) gives the same
    polynomial also for ``Ω = 0`` (the paper's ``Ω = 0`` polynomial
    ``(λ+1)(λ²+λ+μR^(σ+1))`` comes from polar coordinates, singular at ``v̄ = 0``).
    """
    R = checked_number("R", R, positive=True)
    omega = checked_number("omega", omega)
    mu = checked_number("mu", mu, positive=True)
    sigma = checked_number("sigma", sigma)
    stiffness = mu * R ** (sigma + 1.0)
    return np.array([1.0, 2.0, (2.0 * omega - 1.0) ** 2 + 1.0 + stiffness, stiffness])


class RouthHurwitz(NamedTuple):
    """Routh-Hurwitz verdict: ``stable`` iff every entry of ``first_column`` is > 0."""

    stable: bool
    first_column: np.ndarray
    sign_changes: int


def routh_hurwitz(coefficients: Sequence[float]) -> RouthHurwitz:
    """Routh array of a real polynomial (coefficients highest power first, leading > 0).

    The polynomial is Hurwitz (all roots in the open left half plane) iff the first column
    is positive; the number of sign changes counts the roots in the right half plane. A
    zero first-column entry (a root on or symmetric about the imaginary axis) is reported
    as not stable, with the row replaced by a small ``ε`` to count sign changes.
    """
    coefficients = np.array(coefficients, dtype=np.float64)
    if coefficients.ndim != 1 or coefficients.size < 2 or not np.all(np.isfinite(coefficients)):
        raise ValueError(f"coefficients must be a finite 1-D sequence of length >= 2, got {coefficients.tolist()}")
    if coefficients[0] <= 0.0:
        raise ValueError(f"coefficients[0] (leading) must be > 0, got {coefficients[0]!r}")
    degree = coefficients.size - 1
    width = degree // 2 + 1
    rows = np.zeros((degree + 1, width))
    rows[0, : len(coefficients[0::2])] = coefficients[0::2]
    rows[1, : len(coefficients[1::2])] = coefficients[1::2]
    epsilon = 1e-12 * float(np.max(np.abs(coefficients)))
    degenerate = False
    for row in range(2, degree + 1):
        pivot = rows[row - 1, 0]
        if pivot == 0.0:
            degenerate = True
            pivot = rows[row - 1, 0] = epsilon
        for column in range(width - 1):
            rows[row, column] = (pivot * rows[row - 2, column + 1] - rows[row - 2, 0] * rows[row - 1, column + 1]) / pivot
    first = rows[:, 0]
    if first[-1] == 0.0:
        degenerate = True
    signs = np.sign(np.where(first == 0.0, epsilon, first))
    changes = int(np.sum(signs[1:] != signs[:-1]))
    return RouthHurwitz(stable=bool(not degenerate and np.all(first > 0.0)), first_column=first, sign_changes=changes)
