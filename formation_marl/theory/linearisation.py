"""Numerical linearisation of the closed loop about the circling formation.

The Jacobians are taken in a frame co-rotating at ``Ω``, where the circling formation is a
fixed point, through the package's own controller (and, for the whole formation, its own
geometry and observation code). A *decay rate* is ``-max Re(eigenvalue)`` over the
eigenvalues that describe errors (the zero ones, the formation's free phase, are left
out); shrinking errors by a factor ``F`` takes about ``ln(F) / rate``.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from formation_marl.controller import ExpertGains, expert_action, limit_cycle_frenet_acceleration
from formation_marl.geometry import compute_geometry, from_frenet
from formation_marl.observation import ObservationLayout, build_observations
from formation_marl.spec import FormationSpec, make_formation
from formation_marl.theory._shared import DEFAULT_GAINS, checked_number

__all__ = ["single_agent_jacobian", "formation_jacobian", "decay_rate", "linear_convergence_time"]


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
    :func:`~formation_marl.theory.polynomial.single_agent_characteristic_polynomial`.
    """
    R = checked_number("R", R, positive=True)
    omega = checked_number("omega", omega)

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


def linear_convergence_time(rate: float, factor: float = 100.0) -> float:
    """Time for errors decaying at ``rate`` to shrink by ``factor``: ``ln(factor) / rate``
    (``inf`` when the rate is not positive)."""
    factor = checked_number("factor", factor, positive=True)
    if factor <= 1.0:
        raise ValueError(f"factor must be > 1, got {factor!r}")
    return math.log(factor) / rate if rate > 0.0 else math.inf
