"""The equilibrium classes of the paper's propositions as predicates on a state.

A state is a :class:`FormationState` of relative positions and velocities ``(..., N, 2)``,
a ``(positions, velocities)`` pair, a simulator or a PettingZoo env; every predicate
returns a boolean array ``(...)``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Tuple, Union

import numpy as np
from scipy import optimize

from formation_marl.controller import ExpertGains
from formation_marl.geometry import wrap_gap
from formation_marl.spec import FormationSpec, make_formation
from formation_marl.theory._shared import DEFAULT_GAINS, TWO_PI, checked_number
from formation_marl.validation import is_integer

__all__ = [
    "FormationState",
    "StateLike",
    "PolarState",
    "polar_state",
    "circular_difference",
    "state_winding_number",
    "is_wound_formation",
    "is_desired_formation",
    "is_rest_at_target",
    "rest_radius",
    "is_partial_collapse",
]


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


class PolarState(NamedTuple):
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


def polar_state(state: FormationState) -> PolarState:
    positions, velocities = state
    distance = np.hypot(positions[..., 0], positions[..., 1])
    safe = np.where(distance == 0.0, 1.0, distance)
    radial_speed = np.where(distance == 0.0, 0.0, (positions * velocities).sum(axis=-1) / safe)
    cross = positions[..., 0] * velocities[..., 1] - positions[..., 1] * velocities[..., 0]
    angular_rate = np.where(distance == 0.0, 0.0, cross / (safe * safe))
    angle = np.arctan2(positions[..., 1], positions[..., 0])
    gap_next = wrap_gap(np.roll(angle, -1, axis=-1) - angle)
    speed = np.hypot(velocities[..., 0], velocities[..., 1])
    return PolarState(distance, radial_speed, speed, angular_rate, gap_next)


def _check_spec(state: FormationState, spec: FormationSpec | str) -> FormationSpec:
    spec = make_formation(spec)
    if state.relative_positions.shape[-2] != spec.num_agents:
        raise ValueError(
            f"state has {state.relative_positions.shape[-2]} agents but the formation has {spec.num_agents}"
        )
    return spec


def _check_tolerance(tol: Any) -> float:
    return checked_number("tol", tol, positive=True)


def state_winding_number(state: StateLike) -> np.ndarray:
    """How many times the ring of agents winds around the target: ``Σ α̂ / 2π``, an integer
    array ``(...)`` (``α̂ ∈ [0, 2π)`` so the sum is ``2π k``, ``1 <= k <= N-1`` unless
    agents share a ray)."""
    polar = polar_state(_as_state(state))
    return np.rint(polar.gap_next.sum(axis=-1) / TWO_PI).astype(np.int64)


def circular_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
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
    if not is_integer(winding) or winding < 1:
        raise ValueError(f"winding must be an integer >= 1, got {winding!r}")
    polar = polar_state(current)
    conditions = (
        np.abs(polar.distance - spec.R) <= tol,
        np.abs(polar.radial_speed) <= tol,
        np.abs(polar.angular_rate - spec.omega) <= tol,
        np.abs(polar.speed - np.abs(spec.R * spec.omega)) <= tol,
        circular_difference(polar.gap_next, winding * spec.d) <= tol,
    )
    agrees = np.logical_and.reduce(conditions).all(axis=-1)
    return agrees & (state_winding_number(current) == winding)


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
    polar = polar_state(_as_state(state))
    return ((polar.distance <= tol) & (polar.speed <= tol)).all(axis=-1)


def rest_radius(R: float, omega: float, mu: float = 1.0, sigma: float = -1.0) -> float:
    """The radius where an agent at rest with zero layout term feels no radial force:
    the root of ``E = -μ (ρ - R) ρ^σ - Ω(Ω - 1) = 0`` nearest ``R`` (``R`` itself when
    ``Ω ∈ {0, 1}``), ``nan`` when there is none.

    The paper's Case III lists ``ρ = R_i`` for the agents at rest away from the target; that
    holds only when ``Ω(Ω - 1) = 0`` — otherwise they rest at this radius.
    """
    R = checked_number("R", R, positive=True)
    omega = checked_number("omega", omega)
    mu = checked_number("mu", mu, positive=True)
    sigma = checked_number("sigma", sigma)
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
    polar = polar_state(current)
    radii = np.array([rest_radius(r, spec.omega, gains.mu, gains.sigma) for r in spec.R])
    at_rest = polar.speed <= tol
    at_target = at_rest & (polar.distance <= tol)
    away = at_rest & (np.abs(polar.distance - radii) <= tol)
    collapsed = at_target.sum(axis=-1)
    return (at_target | away).all(axis=-1) & (collapsed >= 1) & (collapsed < spec.num_agents)
