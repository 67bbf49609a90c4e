"""Theory tools: the paper's closed-form stability results as code, checked numerically.

* :func:`ring_laplacian` — the paper's ``L(d)`` (eq. Laplacian).
* :func:`layout_matrix`, :func:`layout_eigenvalues`, :func:`layout_decay_rate` — the
  reduced gap dynamics ``d/dt [α̂; dα̂/dt] = Φ(d) [α̂; dα̂/dt]`` and its slowest decay rate.
* :func:`single_agent_characteristic_polynomial`, :func:`routh_hurwitz` and
  :func:`single_agent_jacobian` — the single-agent circling equilibrium, in closed form and
  by numerical linearisation of :func:`formation_marl.controller.limit_cycle_frenet_acceleration`.
* :func:`formation_jacobian` — the whole ``N``-agent closed loop linearised about the
  desired formation (in a frame co-rotating at ``Ω``), through the environment's own
  geometry, observation and controller code.
* Equilibrium classes of the paper's propositions as predicates on a state
  (:class:`FormationState`): :func:`is_desired_formation` (Case I), :func:`is_rest_at_target`
  (Case II), :func:`is_partial_collapse` (Case III), and :func:`is_wound_formation`, the
  circling equilibrium whose gaps sum to ``2πk``, ``k > 1``.
* :func:`tune_layout_gains` — ``λ1, λ2`` maximising the decay rate of ``Φ(d)``.
* :func:`steady_radial_error` and :func:`measured_decay_rate` — simulation measurements
  that the docs compare with the predictions.
* :func:`main` — ``formation-marl analyze --formation F``.

The sign convention for rates: a *decay rate* is ``-max Re(eigenvalue)`` over the
eigenvalues that describe errors (the zero ones, which describe the free phase of the
formation, are left out); errors shrink like ``exp(-rate t)``, so shrinking them by a
factor ``F`` takes about ``ln(F) / rate``.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from typing import Any, Callable, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
from scipy import optimize

from formation_marl.controller import ExpertGains, expert_action, limit_cycle_frenet_acceleration
from formation_marl.geometry import compute_geometry, from_frenet, wrap_gap
from formation_marl.observation import ObservationLayout, build_observations
from formation_marl.spec import FORMATION_PRESETS, FormationSpec, make_formation

__all__ = [
    "ring_laplacian",
    "laplacian_eigenvalues",
    "layout_matrix",
    "layout_eigenvalues",
    "layout_eigenvalues_closed_form",
    "layout_decay_rate",
    "single_agent_characteristic_polynomial",
    "routh_hurwitz",
    "RouthHurwitz",
    "single_agent_jacobian",
    "formation_jacobian",
    "decay_rate",
    "convergence_time",
    "FormationState",
    "is_desired_formation",
    "is_wound_formation",
    "is_rest_at_target",
    "is_partial_collapse",
    "rest_radius",
    "winding_number",
    "TunedLayoutGains",
    "tune_layout_gains",
    "SteadyErrorResult",
    "formation_start",
    "steady_radial_error",
    "measured_decay_rate",
    "parse_formation",
    "main",
]

TWO_PI = 2.0 * math.pi
# The paper's simulation gains (λ1 = λ2 = μ = 1, σ = -1); frozen, so safe as a default.
DEFAULT_GAINS = ExpertGains()


# ---------------------------------------------------------------------------- validation
def _gap_vector(d: Any) -> np.ndarray:
    try:
        gaps = np.array(d, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"d must be a sequence of numbers, got {d!r}") from None
    if gaps.ndim != 1 or gaps.size < 2:
        raise ValueError(f"d must be one-dimensional with at least 2 entries, got shape {gaps.shape}")
    if not np.all(np.isfinite(gaps)) or np.any(gaps <= 0.0):
        raise ValueError(f"d must be finite and > 0, got {gaps.tolist()}")
    return gaps


def _number(name: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


# ---------------------------------------------------------------------------- L(d) and Φ(d)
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
    gaps = _gap_vector(d)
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
    gaps = _gap_vector(d)
    scale = 1.0 / np.sqrt(gaps)
    symmetric = scale[:, None] * (ring_laplacian(gaps) * gaps[None, :]) * scale[None, :]
    return np.linalg.eigvalsh(0.5 * (symmetric + symmetric.T))


def layout_matrix(d: Sequence[float], lam1: float = 1.0, lam2: float = 1.0) -> np.ndarray:
    """``Φ(d) = [[0, I], [-λ1 L(d), -λ2 L(d) - I]]``, shape ``(2N, 2N)``."""
    lam1 = _number("lam1", lam1, positive=True)
    lam2 = _number("lam2", lam2, positive=True)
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
    lam1 = _number("lam1", lam1, positive=True)
    lam2 = _number("lam2", lam2, positive=True)
    eta = laplacian_eigenvalues(d)
    damping = lam2 * eta + 1.0
    root = np.sqrt((damping**2 - 4.0 * lam1 * eta).astype(complex))
    values = np.concatenate([(-damping + root) / 2.0, (-damping - root) / 2.0])
    return values[np.argsort(-values.real, kind="stable")]


def _layout_rate_from_eta(eta_nonzero: np.ndarray, lam1: np.ndarray, lam2: np.ndarray) -> np.ndarray:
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
    lam1 = _number("lam1", lam1, positive=True)
    lam2 = _number("lam2", lam2, positive=True)
    eta = laplacian_eigenvalues(d)
    return float(_layout_rate_from_eta(eta[1:], lam1, lam2))


# ---------------------------------------------------------------------------- single agent
def single_agent_characteristic_polynomial(R: float, omega: float, mu: float = 1.0, sigma: float = -1.0) -> np.ndarray:
    """Coefficients (highest power first) of the paper's characteristic polynomial at the
    circling equilibrium ``ρ = R``, ``dα/dt = Ω``:

        λ³ + 2 λ² + [(2Ω - 1)² + 1 + μ R^(σ+1)] λ + μ R^(σ+1),   shape (4,).

    The paper derives it for ``Ω ≠ 0`` in polar coordinates; linearising in Cartesian
    coordinates of a co-rotating frame (:func:`single_agent_jacobian`) gives the same
    polynomial also for ``Ω = 0`` (the paper's ``Ω = 0`` polynomial
    ``(λ+1)(λ²+λ+μR^(σ+1))`` comes from polar coordinates, singular at ``v̄ = 0``).
    """
    R = _number("R", R, positive=True)
    omega = _number("omega", omega)
    mu = _number("mu", mu, positive=True)
    sigma = _number("sigma", sigma)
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


def _rotating_field(
    acceleration: Callable[[np.ndarray, np.ndarray], np.ndarray], omega: float
) -> Callable[[np.ndarray], np.ndarray]:
    """The closed loop in a frame co-rotating at ``Ω`` about a static target.

    With ``q = Rot(-Ω t) p̄`` and ``w = Rot(-Ω t) v̄`` (velocity components in the rotating
    axes), ``dq/dt = w - Ω J q`` and ``dw/dt = u(q, w) - Ω J w``, where the law's
    rotation-equivariance lets ``u`` be evaluated at ``(q, w)`` directly. The circling
    formation is then a fixed point. States are rows ``(M, 4K)``: ``K`` positions, then
    ``K`` velocities.
    """

    def field(states: np.ndarray) -> np.ndarray:
        count = states.shape[-1] // 4
        positions = states[:, : 2 * count].reshape(-1, count, 2)
        velocities = states[:, 2 * count :].reshape(-1, count, 2)

        def turn(vectors: np.ndarray) -> np.ndarray:
            return omega * np.stack([-vectors[..., 1], vectors[..., 0]], axis=-1)

        position_rate = velocities - turn(positions)
        velocity_rate = acceleration(positions, velocities) - turn(velocities)
        return np.concatenate([position_rate.reshape(len(states), -1), velocity_rate.reshape(len(states), -1)], axis=1)

    return field


def _jacobian(field: Callable[[np.ndarray], np.ndarray], point: np.ndarray, step: float) -> np.ndarray:
    """Central-difference Jacobian of a batched field at ``point`` ``(n,)``, shape ``(n, n)``."""
    size = point.size
    offsets = step * np.eye(size)
    values = field(np.concatenate([point + offsets, point - offsets]))
    return ((values[:size] - values[size:]) / (2.0 * step)).T


def single_agent_jacobian(
    R: float, omega: float, gains: ExpertGains = DEFAULT_GAINS, step: float = 1e-6
) -> np.ndarray:
    """Numerical Jacobian ``(4, 4)`` of one agent under the converging part of the law
    (layout term zero), about the circling equilibrium ``p̄ = (R, 0)``, ``v̄ = (0, Ω R)``,
    in Cartesian coordinates of a frame co-rotating at ``Ω`` (see :func:`_rotating_field`).

    The law is :func:`formation_marl.controller.limit_cycle_frenet_acceleration`, evaluated
    in each perturbed state's own Frenet frame and turned back to the rotating frame. Its
    eigenvalues are ``0`` (the phase on the circle) and the roots of
    :func:`single_agent_characteristic_polynomial`.
    """
    R = _number("R", R, positive=True)
    omega = _number("omega", omega)

    def acceleration(positions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        distance = np.hypot(positions[..., 0], positions[..., 1])
        heading = positions / distance[..., None]
        frenet_velocity = np.stack(
            [
                heading[..., 0] * velocities[..., 0] + heading[..., 1] * velocities[..., 1],
                heading[..., 0] * velocities[..., 1] - heading[..., 1] * velocities[..., 0],
            ],
            axis=-1,
        )
        zero = np.zeros_like(distance)
        half_turn = np.full_like(distance, math.pi)
        # Equal gaps on both sides with zero rates make the layout term vanish: one agent
        # under the converging part alone, as in the paper's single-agent theorem.
        frenet = limit_cycle_frenet_acceleration(
            distance=distance,
            relative_velocity=frenet_velocity,
            target_acceleration=np.zeros_like(frenet_velocity),
            desired_radius=np.full_like(distance, R),
            desired_gap_next=half_turn,
            desired_gap_prev=half_turn,
            desired_rate=np.full_like(distance, omega),
            gap_next=half_turn,
            gap_prev=half_turn,
            gap_rate_next=zero,
            gap_rate_prev=zero,
            gains=gains,
        )
        return from_frenet(frenet, heading)

    point = np.array([R, 0.0, 0.0, omega * R])
    return _jacobian(_rotating_field(acceleration, omega), point, step)


def formation_jacobian(spec: FormationSpec, gains: ExpertGains = DEFAULT_GAINS, step: float = 1e-6) -> np.ndarray:
    """Numerical Jacobian ``(4N, 4N)`` of the whole ``N``-agent closed loop about the desired
    formation, in a frame co-rotating at ``Ω`` about a static target (the law cancels the
    target's acceleration exactly, so the relative dynamics are the same for a moving one).

    The closed loop is evaluated by the environment's own code path: geometry
    (:func:`formation_marl.geometry.compute_geometry`), observations
    (:func:`formation_marl.observation.build_observations`) and the law
    (:func:`formation_marl.controller.expert_action`). State order: ``q`` ``(N, 2)``
    flattened, then ``w`` ``(N, 2)`` flattened. One eigenvalue is zero (the formation's
    free phase); the others describe every error, gaps and radii coupled.
    """
    spec = make_formation(spec)
    layout = ObservationLayout.for_action_frame("frenet")
    radii, gaps, omega = spec.R, spec.d, spec.omega

    def acceleration(positions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
        batch = positions.shape[0]
        origin = np.zeros((batch, 2))
        geometry = compute_geometry(positions, velocities, origin, origin)
        observations = np.zeros((batch, spec.num_agents, layout.size))
        build_observations(layout, geometry, origin, radii, gaps, omega, observations)
        return from_frenet(expert_action(observations, layout, gains), geometry.heading)

    points = spec.desired_points(0.0)
    velocities = omega * np.stack([-points[:, 1], points[:, 0]], axis=-1)
    state = np.concatenate([points.ravel(), velocities.ravel()])
    return _jacobian(_rotating_field(acceleration, omega), state, step)


def decay_rate(eigenvalues: np.ndarray, zero_count: int = 1) -> float:
    """``-max Re`` over ``eigenvalues`` after dropping the ``zero_count`` of smallest modulus."""
    values = np.asarray(eigenvalues)
    if zero_count < 0 or zero_count >= values.size:
        raise ValueError(f"zero_count must be in [0, {values.size - 1}], got {zero_count!r}")
    kept = values[np.argsort(np.abs(values), kind="stable")[zero_count:]]
    return float(-np.max(kept.real))


def convergence_time(rate: float, factor: float = 100.0) -> float:
    """Time for errors decaying at ``rate`` to shrink by ``factor``: ``ln(factor) / rate``
    (``inf`` when the rate is not positive)."""
    factor = _number("factor", factor, positive=True)
    if factor <= 1.0:
        raise ValueError(f"factor must be > 1, got {factor!r}")
    return math.log(factor) / rate if rate > 0.0 else math.inf


# ---------------------------------------------------------------------------- equilibria
class FormationState(NamedTuple):
    """A state relative to the target.

    Attributes:
        relative_positions: ``p̄ = p - p0``, shape ``(..., N, 2)``.
        relative_velocities: ``v̄ = v - v0``, shape ``(..., N, 2)``.
    """

    relative_positions: np.ndarray
    relative_velocities: np.ndarray

    @classmethod
    def from_simulator(cls, simulator: Any) -> FormationState:
        """The current state of a :class:`~formation_marl.simulator.FormationSimulator` ``(B, N, 2)``."""
        geometry = simulator.geometry
        if geometry is None:
            raise ValueError("simulator has no state yet: call reset() first")
        return cls(np.array(geometry.relative_position), np.array(geometry.relative_velocity))


StateLike = Union[FormationState, Tuple[np.ndarray, np.ndarray], Any]


class _Polar(NamedTuple):
    distance: np.ndarray  # (..., N)
    radial_speed: np.ndarray  # (..., N)
    speed: np.ndarray  # (..., N)
    angular_rate: np.ndarray  # (..., N)
    gap_next: np.ndarray  # (..., N)


def _as_state(state: StateLike) -> FormationState:
    if hasattr(state, "geometry") and hasattr(state, "config"):
        return FormationState.from_simulator(state)
    if hasattr(getattr(state, "unwrapped", None), "simulator"):
        return FormationState.from_simulator(state.unwrapped.simulator)
    try:
        positions, velocities = state
    except (TypeError, ValueError):
        raise TypeError(
            f"state must be a FormationState, a (relative_positions, relative_velocities) pair or a simulator, got {state!r}"
        ) from None
    positions = np.asarray(positions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    if positions.ndim < 2 or positions.shape[-1] != 2 or positions.shape != velocities.shape:
        raise ValueError(
            f"state positions and velocities must both have shape (..., N, 2), got {positions.shape} and {velocities.shape}"
        )
    return FormationState(positions, velocities)


def _polar(state: FormationState) -> _Polar:
    positions, velocities = state
    distance = np.hypot(positions[..., 0], positions[..., 1])
    safe = np.where(distance == 0.0, 1.0, distance)
    radial_speed = np.where(distance == 0.0, 0.0, (positions * velocities).sum(axis=-1) / safe)
    cross = positions[..., 0] * velocities[..., 1] - positions[..., 1] * velocities[..., 0]
    angular_rate = np.where(distance == 0.0, 0.0, cross / (safe * safe))
    angle = np.arctan2(positions[..., 1], positions[..., 0])
    gap_next = wrap_gap(np.roll(angle, -1, axis=-1) - angle)
    speed = np.hypot(velocities[..., 0], velocities[..., 1])
    return _Polar(distance, radial_speed, speed, angular_rate, gap_next)


def _check_spec(state: FormationState, spec: FormationSpec | str) -> FormationSpec:
    spec = make_formation(spec)
    if state.relative_positions.shape[-2] != spec.num_agents:
        raise ValueError(
            f"state has {state.relative_positions.shape[-2]} agents but the formation has {spec.num_agents}"
        )
    return spec


def _check_tolerance(tol: Any) -> float:
    return _number("tol", tol, positive=True)


def winding_number(state: StateLike) -> np.ndarray:
    """How many times the ring of agents winds around the target: ``Σ α̂ / 2π``, an integer
    array ``(...)`` (``α̂ ∈ [0, 2π)`` so the sum is ``2π k``, ``1 <= k <= N-1`` unless
    agents share a ray)."""
    polar = _polar(_as_state(state))
    return np.rint(polar.gap_next.sum(axis=-1) / TWO_PI).astype(np.int64)


def _circular_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest absolute angle between ``a`` and ``b``, elementwise."""
    return np.abs(np.angle(np.exp(1j * (a - b))))


def is_wound_formation(state: StateLike, spec: FormationSpec | str, tol: float = 1e-2, winding: int = 2) -> np.ndarray:
    """The circling equilibrium with gaps ``α̂ = k d`` summing to ``2π k`` (``k = winding``),
    ``(...)`` bool.

    ``L(d) (k d) = 0``, so the layout term vanishes there exactly as on the desired
    formation: each agent circles at ``R_i`` with rate ``Ω``, but the ring wraps ``k`` times
    around the target. It is admissible only when every ``k d_i < 2π``. Checks, per agent
    within ``tol``: ``ρ = R``, ``ρ̇ = 0``, ``dα/dt = Ω``, ``|v̄| = |R Ω|`` and ``α̂ = k d``.
    """
    current = _as_state(state)
    spec = _check_spec(current, spec)
    tol = _check_tolerance(tol)
    if isinstance(winding, bool) or not isinstance(winding, (int, np.integer)) or winding < 1:
        raise ValueError(f"winding must be an integer >= 1, got {winding!r}")
    polar = _polar(current)
    conditions = (
        np.abs(polar.distance - spec.R) <= tol,
        np.abs(polar.radial_speed) <= tol,
        np.abs(polar.angular_rate - spec.omega) <= tol,
        np.abs(polar.speed - np.abs(spec.R * spec.omega)) <= tol,
        _circular_difference(polar.gap_next, winding * spec.d) <= tol,
    )
    agrees = np.logical_and.reduce(conditions).all(axis=-1)
    return agrees & (winding_number(current) == winding)


def is_desired_formation(state: StateLike, spec: FormationSpec | str, tol: float = 1e-2) -> np.ndarray:
    """Case I of the paper (equilibria Ia for ``Ω ≠ 0``, Ib for ``Ω = 0``): every agent at
    ``ρ = R_i``, ``ρ̇ = 0``, ``dα/dt = Ω``, ``|v̄| = |R_i Ω|`` and ``α̂ = d``, each within
    ``tol``; shape ``(...)`` bool. This is the goal of the General Formation Problem."""
    return is_wound_formation(state, spec, tol, winding=1)


def is_rest_at_target(state: StateLike, tol: float = 1e-2) -> np.ndarray:
    """Case II of the paper: every agent at the target and at rest relative to it
    (``ρ_i ≤ tol``, ``|v̄_i| ≤ tol``), shape ``(...)`` bool.

    The paper finds it unstable for ``σ = 0``; for ``σ = -1`` (its simulations) the law does
    not even vanish there (``E ρ → μ R`` as ``ρ → 0``), so it is not an equilibrium at all.
    """
    tol = _check_tolerance(tol)
    polar = _polar(_as_state(state))
    return ((polar.distance <= tol) & (polar.speed <= tol)).all(axis=-1)


def rest_radius(R: float, omega: float, mu: float = 1.0, sigma: float = -1.0) -> float:
    """The radius where an agent at rest with zero layout term feels no radial force:
    the root of ``E = -μ (ρ - R) ρ^σ - Ω(Ω - 1) = 0`` nearest ``R`` (``R`` itself when
    ``Ω ∈ {0, 1}``), ``nan`` when there is none.

    The paper's Case III lists ``ρ = R_i`` for the agents at rest away from the target; that
    holds only when ``Ω(Ω - 1) = 0`` — otherwise they rest at this radius.
    """
    R = _number("R", R, positive=True)
    omega = _number("omega", omega)
    mu = _number("mu", mu, positive=True)
    sigma = _number("sigma", sigma)
    offset = -omega * (omega - 1.0) / mu
    if offset == 0.0:
        return R

    def balance(rho: float) -> float:
        return (rho - R) * rho**sigma - offset

    grid = R * np.geomspace(1e-6, 1e6, 2001)
    values = np.array([balance(float(rho)) for rho in grid])
    roots = []
    for index in np.flatnonzero(np.sign(values[:-1]) != np.sign(values[1:])):
        roots.append(optimize.brentq(balance, grid[index], grid[index + 1], xtol=1e-14))
    if not roots:
        return math.nan
    return float(min(roots, key=lambda rho: abs(rho - R)))


def is_partial_collapse(
    state: StateLike, spec: FormationSpec | str, tol: float = 1e-2, gains: ExpertGains = DEFAULT_GAINS
) -> np.ndarray:
    """Case III of the paper: ``1 <= k < N`` agents at rest at the target, all the others at
    rest at their :func:`rest_radius`, shape ``(...)`` bool.

    As for Case II, for ``σ = -1`` the agents at the target feel ``E ρ → μ R`` and leave, so
    this class is an equilibrium of the implemented law only for ``σ > -1``.
    """
    current = _as_state(state)
    spec = _check_spec(current, spec)
    tol = _check_tolerance(tol)
    polar = _polar(current)
    radii = np.array([rest_radius(r, spec.omega, gains.mu, gains.sigma) for r in spec.R])
    at_rest = polar.speed <= tol
    at_target = at_rest & (polar.distance <= tol)
    away = at_rest & (np.abs(polar.distance - radii) <= tol)
    collapsed = at_target.sum(axis=-1)
    return (at_target | away).all(axis=-1) & (collapsed >= 1) & (collapsed < spec.num_agents)


# ---------------------------------------------------------------------------- gain tuning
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
    """``λ1, λ2`` within bounds maximising :func:`layout_decay_rate` of ``Φ(d)``.

    The rate grows without limit with the gains (a complex pair's real part is
    ``-(λ2 η + 1)/2``), so the bounds are the real design choice: they stand for the
    acceleration budget and the control period. A log-spaced grid finds the basin and
    Nelder-Mead (on log gains, clipped to the bounds) polishes it.

    This tunes the reduced gap model only; the full closed loop couples gaps with the
    radial dynamics (see :func:`formation_jacobian`), whose rate no layout gain changes.
    """
    for name, bounds in (("lam1_bounds", lam1_bounds), ("lam2_bounds", lam2_bounds)):
        try:
            low, high = (float(value) for value in bounds)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a pair (low, high), got {bounds!r}") from None
        if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low < high):
            raise ValueError(f"{name} must satisfy 0 < low < high (finite), got {bounds!r}")
    if isinstance(grid_size, bool) or not isinstance(grid_size, (int, np.integer)) or grid_size < 2:
        raise ValueError(f"grid_size must be an integer >= 2, got {grid_size!r}")
    eta = laplacian_eigenvalues(d)[1:]
    log_low = np.log([lam1_bounds[0], lam2_bounds[0]])
    log_high = np.log([lam1_bounds[1], lam2_bounds[1]])
    lam1_grid, lam2_grid = np.meshgrid(
        np.geomspace(*lam1_bounds, grid_size), np.geomspace(*lam2_bounds, grid_size), indexing="ij"
    )
    rates = _layout_rate_from_eta(eta, lam1_grid, lam2_grid)
    best = np.unravel_index(np.argmax(rates), rates.shape)
    start = np.log([lam1_grid[best], lam2_grid[best]])

    def negative_rate(log_gains: np.ndarray) -> float:
        lam1, lam2 = np.exp(np.clip(log_gains, log_low, log_high))
        return -float(_layout_rate_from_eta(eta, lam1, lam2))

    result = optimize.minimize(negative_rate, start, method="Nelder-Mead", options={"xatol": 1e-9, "fatol": 1e-12})
    candidates = [start, np.clip(result.x, log_low, log_high)]
    chosen = min(candidates, key=negative_rate)
    lam1, lam2 = np.exp(chosen)
    return TunedLayoutGains(lam1=float(lam1), lam2=float(lam2), decay_rate=-negative_rate(chosen))


# ---------------------------------------------------------------------------- measurements
@dataclass(frozen=True)
class SteadyErrorResult:
    """Result of :func:`steady_radial_error`.

    Attributes:
        rms: root mean square of ``ρ - R`` over the measurement window, the kept envs and
            all agents.
        max_abs: largest ``|ρ - R|`` there.
        kept: envs that ended on the desired layout (winding number 1, gaps within
            ``converged_tol`` of ``d``, never terminated).
        wound: envs whose ring ended wound (winding number > 1), left out.
        other: envs left out for another reason (terminated, or not converged).
        num_envs: all envs.
    """

    rms: float
    max_abs: float
    kept: int
    wound: int
    other: int
    num_envs: int


def formation_start(simulator: Any, first_angles: np.ndarray) -> dict:
    """Reset options placing every env of a simulator exactly on its desired formation
    (rotated by ``first_angles`` ``(B,)``), moving with the target: ``{"positions", "velocities"}``
    of shape ``(B, N, 2)``."""
    spec = simulator.config.spec
    target_position, target_velocity, _ = simulator.config.target_trajectory.evaluate(np.zeros(1))
    points = np.stack([spec.desired_points(float(angle)) for angle in first_angles])
    velocities = spec.omega * np.stack([-points[..., 1], points[..., 0]], axis=-1)
    return {"positions": points + target_position[0], "velocities": velocities + target_velocity[0]}


def steady_radial_error(
    make_policy: Callable[[Any], Any],
    dt: float,
    task: Any = "paper-2",
    num_envs: int = 8,
    seed: int = 0,
    warmup_time: float = 40.0,
    measure_time: float = 10.0,
    start: str = "random",
    converged_tol: float = 0.3,
) -> SteadyErrorResult:
    """Steady radial error of a policy on a batched env.

    Runs ``make_policy(simulator)`` (anything with ``act(observations (B, N, obs_dim))``)
    for ``warmup_time`` then measures ``ρ - R`` over ``measure_time``. Envs that terminate,
    end wound around the target (:func:`winding_number` > 1) or with a gap more than
    ``converged_tol`` from ``d`` are left out and counted.

    Args:
        task: a key of :data:`formation_marl.PAPER_TASKS` or a dict of env keywords.
        start: ``"random"`` (seeded random starts) or ``"formation"`` (exactly on the
            desired formation at evenly spread angles, which skips the transient).
    """
    from formation_marl import PAPER_TASKS, batched_env

    dt = _number("dt", dt, positive=True)
    if start not in ("random", "formation"):
        raise ValueError(f"start must be 'random' or 'formation', got {start!r}")
    if isinstance(task, str):
        if task not in PAPER_TASKS:
            raise ValueError(f"task: unknown paper task {task!r}; known: {sorted(PAPER_TASKS)}")
        config = dict(PAPER_TASKS[task])
    else:
        config = dict(task)
    warmup_steps = int(round(warmup_time / dt))
    measure_steps = int(round(measure_time / dt))
    if measure_steps < 1:
        raise ValueError(f"measure_time must cover at least one step of dt={dt}, got {measure_time!r}")
    config.update(dt=dt, max_steps=warmup_steps + measure_steps + 1)
    simulator = batched_env(num_envs, **config)
    options = None
    if start == "formation":
        options = formation_start(simulator, np.linspace(0.0, TWO_PI, num_envs, endpoint=False))
    observations, _ = simulator.reset(seed=seed, options=options)
    policy = make_policy(simulator)
    failed = np.zeros(num_envs, dtype=bool)
    squared = np.zeros(num_envs)
    largest = np.zeros(num_envs)
    for step in range(warmup_steps + measure_steps):
        observations, _, terminated, _, infos = simulator.step(policy.act(observations))
        failed |= terminated
        if step >= warmup_steps:
            error = infos["radial_error"]
            squared += (error**2).sum(axis=-1)
            largest = np.maximum(largest, np.abs(error).max(axis=-1))
    state = FormationState.from_simulator(simulator)
    spec = simulator.config.spec
    winding = winding_number(state)
    wound = (winding > 1) & ~failed
    # Converged means the right ring layout; the radius is what is being measured, and a
    # coarse dt may legitimately leave it (and the speed) far off.
    gap_error = _circular_difference(_polar(state).gap_next, spec.d).max(axis=-1)
    on_formation = (gap_error <= converged_tol) & ~failed
    kept = on_formation & ~wound
    count = int(kept.sum())
    samples = count * measure_steps * spec.num_agents
    return SteadyErrorResult(
        rms=float(np.sqrt(squared[kept].sum() / samples)) if count else math.nan,
        max_abs=float(largest[kept].max()) if count else math.nan,
        kept=count,
        wound=int(wound.sum()),
        other=int(num_envs - count - wound.sum()),
        num_envs=int(num_envs),
    )


def measured_decay_rate(
    spec: FormationSpec | str,
    gains: ExpertGains = DEFAULT_GAINS,
    dt: float = 0.01,
    perturbation: float = 1e-2,
    duration: float = 50.0,
    seed: int = 0,
    floor: float = 1e-8,
) -> float:
    """Decay rate of a small perturbation of the desired formation, measured in simulation.

    One env with a static target starts on the formation with positions and velocities
    perturbed by ``perturbation`` (standard normal, seeded) and runs the law of
    :func:`formation_marl.prediction.predictive_expert_action` (the sampled-data version,
    so the ``dt`` used here barely moves the rate). The error vector stacks ``ρ - R``,
    ``ρ̇``, ``dα/dt - Ω`` and ``α̂ - d`` of all agents; its final value (the sampled loop's
    small steady offset) is subtracted, and a line is fitted to the log of the norm over
    the second half of the time it stays above ``floor``.

    Returns:
        the fitted rate ``-slope`` (1/time).
    """
    from formation_marl import batched_env
    from formation_marl.prediction import predictive_expert_action

    spec = make_formation(spec)
    dt = _number("dt", dt, positive=True)
    rng = np.random.default_rng(seed)
    steps = int(round(duration / dt))
    simulator = batched_env(1, formation=spec, target="static", dt=dt, max_steps=steps + 1)
    options = formation_start(simulator, np.zeros(1))
    options["positions"] = options["positions"] + perturbation * rng.standard_normal(options["positions"].shape)
    options["velocities"] = options["velocities"] + perturbation * rng.standard_normal(options["velocities"].shape)
    observations, _ = simulator.reset(seed=seed, options=options)
    errors = np.zeros((steps, 4 * spec.num_agents))
    for step in range(steps):
        frenet = predictive_expert_action(observations, simulator.layout, gains, dt)
        if simulator.config.action_frame == "world":
            frenet = from_frenet(frenet, simulator.geometry.heading)
        observations, _, terminated, _, _ = simulator.step(frenet)
        if terminated.any():
            raise RuntimeError(f"measured_decay_rate: the perturbed {spec.name} formation left the bound at step {step}")
        polar = _polar(FormationState.from_simulator(simulator))
        errors[step] = np.concatenate(
            [
                (polar.distance - spec.R).ravel(),
                polar.radial_speed.ravel(),
                (polar.angular_rate - spec.omega).ravel(),
                np.angle(np.exp(1j * (polar.gap_next - spec.d))).ravel(),
            ]
        )
    times = dt * np.arange(1, steps + 1)
    settled = errors[times >= times[-1] - 1.0].mean(axis=0)
    norms = np.linalg.norm(errors - settled, axis=1)
    usable = norms > floor
    if usable.sum() < 10:
        raise RuntimeError(f"measured_decay_rate: the error of {spec.name} fell below floor={floor} at once")
    last_usable = times[usable].max()
    window = usable & (times >= 0.5 * last_usable) & (times <= last_usable)
    slope, _ = np.polyfit(times[window], np.log(norms[window]), 1)
    return float(-slope)


# ---------------------------------------------------------------------------- command line
def parse_formation(text: str) -> FormationSpec:
    """A preset name (``paper-1``, ``paper-2``, ``paper-3``) or ``polygon:N[:R[:Ω]]``.

    Raises:
        ValueError: naming the text when it is neither.
    """
    if not isinstance(text, str):
        raise TypeError(f"formation must be a string, got {text!r}")
    if text in FORMATION_PRESETS:
        return FORMATION_PRESETS[text]
    if text.startswith("polygon:"):
        parts = text.split(":")[1:]
        if not 1 <= len(parts) <= 3:
            raise ValueError(f"formation {text!r}: expected polygon:N[:R[:omega]]")
        try:
            count = int(parts[0])
            radius = float(parts[1]) if len(parts) > 1 else 1.0
            omega = float(parts[2]) if len(parts) > 2 else 0.0
        except ValueError:
            raise ValueError(f"formation {text!r}: expected polygon:N[:R[:omega]] with numbers") from None
        return FormationSpec.regular_polygon(count, radius=radius, omega=omega)
    raise ValueError(
        f"unknown formation {text!r}; expected one of {sorted(FORMATION_PRESETS)} or polygon:N[:R[:omega]]"
    )


def _format_complex(values: np.ndarray) -> str:
    parts = []
    for value in values:
        if abs(value.imag) < 1e-9:
            # Rounding keeps a numerically zero eigenvalue from printing as -0.0000.
            parts.append(f"{round(value.real, 4) + 0.0:+.4f}")
        else:
            parts.append(f"{value.real:+.4f}{value.imag:+.4f}j")
    return "[" + ", ".join(parts) + "]"


def _report(spec: FormationSpec, gains: ExpertGains, factor: float, tune: bool) -> List[str]:
    lines = [
        f"formation {spec.name}: N={spec.num_agents}, Omega={spec.omega:g}",
        f"  R = {np.round(spec.R, 4).tolist()}",
        f"  d = {np.round(spec.d, 4).tolist()}",
        f"gains: lam1={gains.lam1:g} lam2={gains.lam2:g} mu={gains.mu:g} sigma={gains.sigma:g}",
        "",
        "Gap subsystem (paper eq. dynamic:hat_alpha_0matrix):",
        f"  eigenvalues of L(d): {(np.round(laplacian_eigenvalues(spec.d), 4) + 0.0).tolist()}",
        f"  eigenvalues of Phi(d): {_format_complex(layout_eigenvalues_closed_form(spec.d, gains.lam1, gains.lam2))}",
    ]
    gap_rate = layout_decay_rate(spec.d, gains.lam1, gains.lam2)
    lines.append(
        f"  slowest gap decay rate {gap_rate:.4f}; time to shrink gap errors {factor:g}x: "
        f"{convergence_time(gap_rate, factor):.2f}"
    )
    if tune:
        tuned = tune_layout_gains(spec.d)
        lines.append(
            f"  tuned layout gains (bounds [0.05, 5]): lam1={tuned.lam1:.4f} lam2={tuned.lam2:.4f}, "
            f"rate {tuned.decay_rate:.4f}, time {convergence_time(tuned.decay_rate, factor):.2f}"
        )
    lines += ["", "Single agent at its circle (characteristic polynomial, Routh-Hurwitz), per distinct radius:"]
    if spec.omega == 0.0:
        lines.append(
            "  (Omega = 0: the cubic of the Cartesian linearisation; the paper's polar form "
            "(l+1)(l^2+l+mu R^(sigma+1)) is singular at rest)"
        )
    radial_rates = []
    all_stable = True
    for radius in np.unique(np.round(spec.R, 12)):
        coefficients = single_agent_characteristic_polynomial(radius, spec.omega, gains.mu, gains.sigma)
        verdict = routh_hurwitz(coefficients)
        roots = np.roots(coefficients)
        rate = float(-roots.real.max())
        radial_rates.append(rate)
        all_stable &= verdict.stable
        lines.append(
            f"  R={radius:.4f}: coefficients {np.round(coefficients, 4).tolist()}, roots {_format_complex(roots)}, "
            f"Routh first column {np.round(verdict.first_column, 4).tolist()} -> "
            f"{'stable' if verdict.stable else f'UNSTABLE ({verdict.sign_changes} right-half-plane roots)'}; "
            f"decay rate {rate:.4f}, time {convergence_time(rate, factor):.2f}"
        )
    full_rate = decay_rate(np.linalg.eigvals(formation_jacobian(spec, gains)))
    predicted = min([gap_rate] + radial_rates)
    lines += [
        "",
        f"Reduced prediction (min of gap and single-agent rates): rate {predicted:.4f}, "
        f"time to shrink errors {factor:g}x: {convergence_time(predicted, factor):.2f}",
        f"Full linearisation of the N-agent loop (4N states, co-rotating frame): rate {full_rate:.4f}, "
        f"time {convergence_time(full_rate, factor):.2f}",
        f"Verdict: single-agent equilibria {'all locally stable' if all_stable else 'NOT all stable'}; "
        f"full loop {'locally stable' if full_rate > 0 else 'NOT locally stable'}",
    ]
    return lines


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``formation-marl analyze``: eigenvalues, predicted convergence times and stability
    verdicts of a formation under the paper's law. ``argv`` is the argument list after
    ``analyze``; returns the exit code (2 for bad arguments or an unknown formation)."""
    parser = argparse.ArgumentParser(
        prog="formation-marl analyze",
        description="Linear stability and predicted convergence of the paper's law for a formation.",
    )
    parser.add_argument("--formation", required=True, help="preset (paper-1, paper-2, paper-3) or polygon:N[:R[:omega]]")
    parser.add_argument("--lam1", type=float, default=1.0, help="layout gain λ1 (default 1)")
    parser.add_argument("--lam2", type=float, default=1.0, help="layout gain λ2 (default 1)")
    parser.add_argument("--mu", type=float, default=1.0, help="radial gain μ (default 1)")
    parser.add_argument("--sigma", type=float, default=-1.0, help="radial exponent σ (default -1)")
    parser.add_argument("--factor", type=float, default=100.0, help="error shrink factor for convergence times (default 100)")
    parser.add_argument("--tune", action="store_true", help="also tune λ1, λ2 for the fastest gap decay")
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exit_request:
        return int(exit_request.code or 0)
    try:
        spec = parse_formation(args.formation)
        gains = ExpertGains(lam1=args.lam1, lam2=args.lam2, mu=args.mu, sigma=args.sigma)
        convergence_time(1.0, args.factor)
        lines = _report(spec, gains, args.factor, args.tune)
    except (ValueError, TypeError) as error:
        print(f"formation-marl analyze: error: {error}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
