"""The gap subsystem: the ring Laplacian ``L(d)`` and the layout matrix ``Φ(d)``.

Near circling, the angular gaps obey ``d/dt [α̂; dα̂/dt] = Φ(d) [α̂; dα̂/dt]`` with
``Φ(d) = [[0, I], [-λ1 L(d), -λ2 L(d) - I]]`` (paper eq. dynamic:hat_alpha_0matrix). A
*decay rate* is ``-max Re(eigenvalue)`` over the eigenvalues that describe errors; errors
shrink like ``exp(-rate t)``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from formation_marl.theory._shared import checked_number, gap_vector

__all__ = [
    "ring_laplacian",
    "laplacian_eigenvalues",
    "layout_matrix",
    "layout_eigenvalues",
    "layout_eigenvalues_closed_form",
    "layout_decay_rate_from_eta",
    "layout_decay_rate",
]


def ring_laplacian(d: Sequence[float]) -> np.ndarray:
    """The paper's ``L(d)`` (eq. Laplacian), shape ``(N, N)``.

    Row ``i`` (``i+ = i+1``, ``i- = i-1`` mod ``N``): diagonal
    ``d_{i+}/(d_{i+}+d_i) + d_{i-}/(d_i+d_{i-})``, entry ``(i, i+) = -d_i/(d_{i+}+d_i)``,
    entry ``(i, i-) = -d_i/(d_i+d_{i-})``. It is the matrix of the layout term:
    ``f_{i+} - f_i = -(L (λ1 α̂ + λ2 dα̂/dt))_i``. Any positive ``d`` is accepted (``L`` is
    invariant under scaling ``d``); for ``N = 2`` the two off-diagonal terms add up.

    Args:
        d: desired gaps ``(N,)``, ``N >= 2``, every entry > 0.
    """
    gaps = gap_vector(d)
    count = gaps.size
    following = np.roll(gaps, -1)
    preceding = np.roll(gaps, 1)
    laplacian = np.zeros((count, count))
    rows = np.arange(count)
    laplacian[rows, rows] = following / (following + gaps) + preceding / (gaps + preceding)
    # np.add.at, not assignment: for N = 2 the successor and predecessor are one agent.
    np.add.at(laplacian, (rows, (rows + 1) % count), -gaps / (following + gaps))
    np.add.at(laplacian, (rows, (rows - 1) % count), -gaps / (gaps + preceding))
    return laplacian


def laplacian_eigenvalues(d: Sequence[float]) -> np.ndarray:
    """Eigenvalues ``η`` of ``L(d)``, ascending, shape ``(N,)``.

    ``L D`` is symmetric (``D = diag(d)``, ``D⁻¹ L D = Lᵀ``), so ``L`` is similar to the
    symmetric ``D^(-1/2) (L D) D^(-1/2)``: the eigenvalues are real and computed by a
    symmetric solver, free of the spurious imaginary parts of a general one.
    """
    gaps = gap_vector(d)
    scale = 1.0 / np.sqrt(gaps)
    symmetric = scale[:, None] * (ring_laplacian(gaps) * gaps[None, :]) * scale[None, :]
    return np.linalg.eigvalsh(0.5 * (symmetric + symmetric.T))


def layout_matrix(d: Sequence[float], lam1: float = 1.0, lam2: float = 1.0) -> np.ndarray:
    """``Φ(d) = [[0, I], [-λ1 L(d), -λ2 L(d) - I]]``, shape ``(2N, 2N)``."""
    lam1 = checked_number("lam1", lam1, positive=True)
    lam2 = checked_number("lam2", lam2, positive=True)
    laplacian = ring_laplacian(d)
    count = laplacian.shape[0]
    identity = np.eye(count)
    return np.block([[np.zeros((count, count)), identity], [-lam1 * laplacian, -lam2 * laplacian - identity]])


def layout_eigenvalues(d: Sequence[float], lam1: float = 1.0, lam2: float = 1.0) -> np.ndarray:
    """Eigenvalues of :func:`layout_matrix` by a general solver, shape ``(2N,)`` complex,
    sorted by decreasing real part."""
    values = np.linalg.eigvals(layout_matrix(d, lam1, lam2))
    return values[np.argsort(-values.real, kind="stable")]


def layout_eigenvalues_closed_form(d: Sequence[float], lam1: float = 1.0, lam2: float = 1.0) -> np.ndarray:
    """The paper's eq. eigenvaluePhi: ``ζ = (-(λ2 η + 1) ± sqrt((λ2 η + 1)² - 4 λ1 η)) / 2``
    for each eigenvalue ``η`` of ``L(d)``; shape ``(2N,)`` complex, sorted by decreasing real part."""
    lam1 = checked_number("lam1", lam1, positive=True)
    lam2 = checked_number("lam2", lam2, positive=True)
    eta = laplacian_eigenvalues(d)
    damping = lam2 * eta + 1.0
    root = np.sqrt((damping**2 - 4.0 * lam1 * eta).astype(complex))
    values = np.concatenate([(-damping + root) / 2.0, (-damping - root) / 2.0])
    return values[np.argsort(-values.real, kind="stable")]


def layout_decay_rate_from_eta(eta_nonzero: np.ndarray, lam1: np.ndarray, lam2: np.ndarray) -> np.ndarray:
    """Decay rate of Φ for the nonzero ``η`` ``(K,)`` and gains broadcast to shape ``(...)``."""
    lam1 = np.asarray(lam1, dtype=np.float64)[..., None]
    lam2 = np.asarray(lam2, dtype=np.float64)[..., None]
    damping = lam2 * eta_nonzero + 1.0
    discriminant = damping**2 - 4.0 * lam1 * eta_nonzero
    # The slower root of each quadratic: real when the discriminant is positive, else
    # a complex pair with real part -damping/2.
    slow = (damping - np.sqrt(np.maximum(discriminant, 0.0))) / 2.0
    return slow.min(axis=-1)


def layout_decay_rate(d: Sequence[float], lam1: float = 1.0, lam2: float = 1.0) -> float:
    """Slowest decay rate of the gap errors, ``-max Re ζ`` over the eigenvalues of ``Φ(d)``
    that gap errors can excite.

    Left out is the pair of ``η = 0``: the single zero ``ζ = 0`` and ``ζ = -1``. Since
    ``1ᵀ L(d) = 0`` they are the modes of ``Σ α̂`` and ``Σ dα̂/dt``, which the geometry pins
    to ``2π`` and ``0``; the subspace ``{1ᵀ α̂ = 0, 1ᵀ dα̂/dt = 0}`` of gap errors is
    invariant and carries exactly the other eigenvalues. (So the rate can exceed 1; the
    rate over every nonzero eigenvalue is ``min(this, 1)``.)
    """
    lam1 = checked_number("lam1", lam1, positive=True)
    lam2 = checked_number("lam2", lam2, positive=True)
    eta = laplacian_eigenvalues(d)
    return float(layout_decay_rate_from_eta(eta[1:], lam1, lam2))
