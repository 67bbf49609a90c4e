"""Formation metrics: pure array functions over batches of states.

Shapes: states are ``(..., N, 2)`` with any leading dimensions — typically ``(T, B, N, 2)``
for a rollout of ``T`` recorded steps of ``B`` episodes, or ``(B, N, 2)`` for one step — and
the target is ``(..., 2)`` with the same leading dimensions. ρ, the gaps and the angular
rate come from :func:`formation_marl.geometry.compute_geometry` (the one implementation).

Per agent ``i`` (formation ``R``, ``d``, ``Ω``; ``N`` agents):

====================  ===========================================================
radial error          ``e_ρ,i = ρ_i - R_i``
gap error             ``e_α,i = α̂_i - d_i`` (α̂_i in [0, 2π): no wrapping, so an agent
                      that overtook its neighbour keeps an error of about 2π in one gap)
angular-rate error    ``e_ω,i = dα_i/dt - Ω``
speed error           ``e_v,i = |v̄_i| - |R_i Ω|``
====================  ===========================================================

Headline **formation error** (dimensionless, 0 exactly at the desired formation)::

    E = sqrt( mean_i [ (e_ρ,i / R_i)² + (e_α,i / (2π/N))² + (e_ω,i / w)² + (e_v,i / (R_i w))² ] )
    w = max(|Ω|, 1)

i.e. the RMS over agents of the radial error relative to the desired radius, the gap error
in units of the mean desired gap, and the rate and speed errors relative to the desired
motion (absolute, in rad per unit time, for slow or static formations where |Ω| < 1).
A "wound" ring (one agent overtook its neighbour, gaps summing to 4π) keeps ``E ≈ 1`` for a
regular polygon: one mean gap of error per agent.

Episode summaries (per episode, ``(B,)``): the time-mean of ``E`` over the recorded steps,
the final error (mean over the last tenth), the convergence time (the first time after
which ``E`` stays below a tolerance; NaN if it never does), the minimum inter-agent
distance, whether any pair came closer than a safety radius (a collision), the control
effort ``mean_t mean_i |u_i|²`` and the final winding number ``Σ α̂_i / 2π``.
"""

from __future__ import annotations

import math
from typing import Any, Dict, NamedTuple, Optional

import numpy as np

from formation_marl.formulas import error_components
from formation_marl.geometry import TWO_PI, Geometry, compute_geometry, vector_norm
from formation_marl.spec import FormationSpec

__all__ = [
    "FormationErrors",
    "formation_errors",
    "geometry_errors",
    "formation_error",
    "headline_error",
    "rate_scale",
    "convergence_time",
    "pairwise_distances",
    "pair_distances",
    "minimum_distance",
    "collision_pairs",
    "control_effort",
    "winding_number",
    "episode_metrics",
    "log_scores",
    "SCORE_LOG_RANGE_FLOOR",
]


class FormationErrors(NamedTuple):
    """Per-agent error components, each shape ``(..., N)``; see the module table."""

    radial: np.ndarray
    gap: np.ndarray
    rate: np.ndarray
    speed: np.ndarray
    gap_next: np.ndarray


def formation_errors(
    positions: np.ndarray,
    velocities: np.ndarray,
    target_positions: np.ndarray,
    target_velocities: np.ndarray,
    spec: FormationSpec,
) -> FormationErrors:
    """Error components of agents ``(..., N, 2)`` about targets ``(..., 2)`` (world frame).

    Returns:
        :class:`FormationErrors` with arrays of shape ``(..., N)``.
    """
    positions = np.asarray(positions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    num_agents = spec.num_agents
    if positions.shape[-2:] != (num_agents, 2) or velocities.shape != positions.shape:
        raise ValueError(
            f"positions and velocities must have shape (..., {num_agents}, 2), got {positions.shape} "
            f"and {velocities.shape}"
        )
    leading = positions.shape[:-2]
    target_positions = np.broadcast_to(np.asarray(target_positions, dtype=np.float64), leading + (2,))
    target_velocities = np.broadcast_to(np.asarray(target_velocities, dtype=np.float64), leading + (2,))
    # compute_geometry is written for (B, N, 2); fold every leading dimension into B.
    geometry = compute_geometry(
        positions.reshape(-1, num_agents, 2),
        velocities.reshape(-1, num_agents, 2),
        target_positions.reshape(-1, 2),
        target_velocities.reshape(-1, 2),
    )
    shape = leading + (num_agents,)
    errors = geometry_errors(geometry, spec.R, spec.d, spec.omega)
    return FormationErrors(*(component.reshape(shape) for component in errors))


def geometry_errors(geometry: Geometry, radii: np.ndarray, gaps: np.ndarray, omega: float) -> FormationErrors:
    """Error components of a computed :class:`~formation_marl.geometry.Geometry` ``(B, N)``
    against the formation ``R`` (N,), ``d`` (N,), ``Ω``, by
    :func:`formation_marl.formulas.error_components`, the formula the simulator's infos use."""
    speed = vector_norm(geometry.relative_velocity[..., 0], geometry.relative_velocity[..., 1])
    radial, gap, _, rate, speed_error = error_components(
        geometry.distance, radii, geometry.gap_next, gaps, geometry.gap_prev, np.roll(gaps, 1),
        geometry.angular_rate, omega, speed,
    )  # fmt: skip
    return FormationErrors(radial=radial, gap=gap, rate=rate, speed=speed_error, gap_next=geometry.gap_next)


def rate_scale(spec: FormationSpec) -> float:
    """``w = max(|Ω|, 1)``, the scale of the rate and speed terms of the formation error."""
    return max(abs(spec.omega), 1.0)


def formation_error(errors: FormationErrors, spec: FormationSpec) -> np.ndarray:
    """Headline formation error ``E`` (see module doc), shape ``(...)`` from components ``(..., N)``."""
    return headline_error(errors.radial, errors.gap, errors.rate, errors.speed, spec)


def headline_error(radial: np.ndarray, gap: np.ndarray, rate: np.ndarray, speed: np.ndarray,
                   spec: FormationSpec, xp: Any = np) -> np.ndarray:
    """:func:`formation_error` of the four components it reads, each ``(..., N)`` (the radial,
    gap, angular-rate and speed errors, as the simulator's step infos name them too).

    ``xp`` is the array namespace of the components: numpy, or ``torch`` for the tensors of a
    differentiable rollout (the formation's radii then become a tensor of the components' dtype)."""
    scale = rate_scale(spec)
    mean_gap = TWO_PI / spec.num_agents
    if xp is np:
        radial, gap, rate, speed = (np.asarray(part) for part in (radial, gap, rate, speed))
        radii = spec.R
    else:
        radii = xp.asarray(spec.R, dtype=radial.dtype, copy=True)
    squared = (radial / radii) ** 2 + (gap / mean_gap) ** 2 + (rate / scale) ** 2 + (speed / (radii * scale)) ** 2
    return xp.sqrt(squared.mean(axis=-1))


def convergence_time(errors: np.ndarray, times: np.ndarray, tolerance: float) -> np.ndarray:
    """First time after which the error stays at or below ``tolerance``.

    Args:
        errors: ``(T, ...)`` error per recorded step (e.g. :func:`formation_error`).
        times: ``(T,)`` time of each recorded step, increasing.
        tolerance: threshold (> 0).

    Returns:
        ``(...)``: ``times[k]`` for the smallest ``k`` with ``errors[k:] <= tolerance``; NaN
        where the last error is above the tolerance (never converged within the record).
    """
    errors = np.asarray(errors, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if times.shape != errors.shape[:1]:
        raise ValueError(f"times must have shape ({errors.shape[0]},), got {times.shape}")
    if not tolerance > 0:
        raise ValueError(f"tolerance must be > 0, got {tolerance!r}")
    above = ~(errors <= tolerance)  # NaN counts as above
    # Index of the last step above tolerance, searched from the end.
    reversed_above = above[::-1]
    any_above = reversed_above.any(axis=0)
    last_above = errors.shape[0] - 1 - np.argmax(reversed_above, axis=0)
    first_below = np.where(any_above, last_above + 1, 0)
    result = np.full(errors.shape[1:], np.nan)
    converged = first_below < errors.shape[0]
    result[converged] = times[first_below[converged]]
    return result


def pairwise_distances(positions: np.ndarray) -> np.ndarray:
    """Distances between all pairs of agents: ``(..., N, 2)`` → ``(..., N, N)`` (0 on the diagonal)."""
    positions = np.asarray(positions, dtype=np.float64)
    difference = positions[..., :, None, :] - positions[..., None, :, :]
    return np.hypot(difference[..., 0], difference[..., 1])


def pair_distances(positions: np.ndarray) -> np.ndarray:
    """Distances of the pairs ``i < j``: ``(..., N, 2)`` → ``(..., N(N-1)/2)``, pairs in
    ``numpy.triu_indices(N, k=1)`` order (half the work and memory of :func:`pairwise_distances`)."""
    positions = np.asarray(positions, dtype=np.float64)
    rows, columns = np.triu_indices(positions.shape[-2], k=1)
    # Gathering along a contiguous last axis is about three times faster than along the agent axis.
    x, y = np.ascontiguousarray(positions[..., 0]), np.ascontiguousarray(positions[..., 1])
    return np.hypot(x[..., rows] - x[..., columns], y[..., rows] - y[..., columns])


def _upper_pairs(positions: np.ndarray, chunk_size: int):
    """Yield ``(flat index slice, distances of the pairs i < j (chunk, N(N-1)/2))`` over leading dims."""
    flat = positions.reshape(-1, positions.shape[-2], 2)
    # Chunks bound memory: all pairs of N = 200 agents over a whole rollout would not fit.
    for start in range(0, flat.shape[0], chunk_size):
        block = flat[start : start + chunk_size]
        yield slice(start, start + block.shape[0]), pair_distances(block)


def minimum_distance(positions: np.ndarray, chunk_size: int = 256) -> np.ndarray:
    """Smallest distance between any two agents: ``(..., N, 2)`` → ``(...)``."""
    positions = np.asarray(positions, dtype=np.float64)
    result = np.empty(int(np.prod(positions.shape[:-2], dtype=np.int64)))
    for index, distances in _upper_pairs(positions, chunk_size):
        result[index] = distances.min(axis=-1)
    return result.reshape(positions.shape[:-2])


def collision_pairs(positions: np.ndarray, safety_radius: float, chunk_size: int = 256) -> np.ndarray:
    """Number of agent pairs closer than ``safety_radius``: ``(..., N, 2)`` → ``(...)`` integers."""
    positions = np.asarray(positions, dtype=np.float64)
    result = np.empty(int(np.prod(positions.shape[:-2], dtype=np.int64)), dtype=np.int64)
    for index, distances in _upper_pairs(positions, chunk_size):
        result[index] = (distances < safety_radius).sum(axis=-1)
    return result.reshape(positions.shape[:-2])


def control_effort(actions: np.ndarray) -> np.ndarray:
    """Mean over agents of the squared acceleration ``|u_i|²``: ``(..., N, 2)`` → ``(...)``.

    Frame-free (a rotation keeps the norm), so Frenet and world actions give the same value.
    """
    actions = np.asarray(actions, dtype=np.float64)
    return np.sum(actions**2, axis=-1).mean(axis=-1)


def winding_number(gap_next: np.ndarray) -> np.ndarray:
    """``Σ_i α̂_i / 2π`` rounded: 1 for a correctly ordered ring, 2 when wound once more."""
    return np.rint(np.sum(gap_next, axis=-1) / TWO_PI).astype(np.int64)


def episode_metrics(
    positions: np.ndarray,
    velocities: np.ndarray,
    target_positions: np.ndarray,
    target_velocities: np.ndarray,
    actions: np.ndarray,
    spec: FormationSpec,
    dt: float,
    tolerance: float = 0.05,
    safety_radius: float = 0.05,
    final_fraction: float = 0.1,
    step_errors: Optional[np.ndarray] = None,
) -> Dict[str, np.ndarray]:
    """Per-episode summaries of a rollout.

    Args:
        positions, velocities: ``(T + 1, B, N, 2)`` recorded states, the start included.
        target_positions, target_velocities: ``(T + 1, B, 2)``.
        actions: ``(T, B, N, 2)`` applied accelerations.
        spec: the formation; dt: the control period (recorded step k is at time ``k dt``).
        tolerance: convergence threshold on the formation error ``E``.
        safety_radius: pairs closer than this count as a collision.
        final_fraction: the final error averages the last ``ceil(final_fraction T)`` steps.
        step_errors: ``(T + 1, B)`` precomputed ``E`` (computed here when ``None``).

    Returns:
        ``(B,)`` arrays: ``formation_error`` (mean of ``E`` over steps 1..T), ``final_error``,
        ``convergence_time`` (NaN: never), ``min_distance``, ``collided`` (bool),
        ``control_effort``, ``winding_number`` (final), plus the mean absolute
        ``radial_error``, ``gap_error``, ``rate_error``, ``speed_error`` over steps 1..T.
    """
    num_steps = actions.shape[0]
    if num_steps < 1:
        raise ValueError("episode_metrics needs at least one step")
    errors = formation_errors(positions, velocities, target_positions, target_velocities, spec)
    if step_errors is None:
        step_errors = formation_error(errors, spec)
    final_steps = max(1, math.ceil(final_fraction * num_steps))
    times = np.arange(num_steps + 1) * dt
    distances = minimum_distance(positions)
    return {
        "formation_error": step_errors[1:].mean(axis=0),
        "final_error": step_errors[-final_steps:].mean(axis=0),
        "convergence_time": convergence_time(step_errors, times, tolerance),
        "min_distance": distances.min(axis=0),
        "collided": distances.min(axis=0) < safety_radius,
        "control_effort": control_effort(actions).mean(axis=0),
        "winding_number": winding_number(errors.gap_next[-1]),
        "radial_error": np.abs(errors.radial[1:]).mean(axis=(0, -1)),
        "gap_error": np.abs(errors.gap[1:]).mean(axis=(0, -1)),
        "rate_error": np.abs(errors.rate[1:]).mean(axis=(0, -1)),
        "speed_error": np.abs(errors.speed[1:]).mean(axis=(0, -1)),
    }


# Below this log(Z / X) the expert is no better than the zero policy and a start has no score.
SCORE_LOG_RANGE_FLOOR = 1e-9


def log_scores(policy_error: Any, expert_error: Any, zero_error: Any) -> np.ndarray:
    """Per-start score ``log(Z / P) / log(Z / X)``, shape ``(K,)``.

    Args:
        policy_error, expert_error, zero_error: ``(K,)`` episode formation errors ``P``, ``X``
            and ``Z`` of the policy, the expert and the zero policy from the same starts.

    Returns:
        1 where ``P = X``, 0 where ``P = Z``, above 1 for a policy better than the expert; NaN
        where ``log(Z / X) <= 1e-9`` (the expert not better than the zero policy) or any of
        the three errors is not a positive finite number.
    """
    policy_error, expert_error, zero_error = (np.asarray(error, dtype=np.float64) for error in (policy_error, expert_error, zero_error))
    scores = np.full(np.broadcast(policy_error, expert_error, zero_error).shape, np.nan)
    policy_error, expert_error, zero_error = np.broadcast_arrays(policy_error, expert_error, zero_error)
    positive = np.ones(scores.shape, dtype=bool)
    for error in (policy_error, expert_error, zero_error):
        positive &= np.isfinite(error) & (error > 0)
    log_range = np.full(scores.shape, np.nan)
    log_range[positive] = np.log(zero_error[positive] / expert_error[positive])
    valid = positive & (log_range > SCORE_LOG_RANGE_FLOOR)
    scores[valid] = np.log(zero_error[valid] / policy_error[valid]) / log_range[valid]
    return scores
