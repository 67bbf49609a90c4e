"""Pure array geometry of the formation: the one place where ρ, α, dα/dt, gaps and the
Frenet-Serret rotation are computed.

All arrays are batched: agents ``(B, N, ...)``, target ``(B, 2)``. Agent ``i``'s ring
successor ``i+`` is index ``(i + 1) % N`` and its predecessor ``i-`` is ``(i - 1) % N``.

The per-element formulas (:func:`frenet_heading`, :func:`vector_norm`, :func:`angular_rate_of`,
:func:`wrap_angle_difference`, :func:`frenet_components`, :func:`world_components`) use arithmetic only, so the same
function objects run elementwise on numpy arrays here and are compiled on scalars by
numba in :mod:`formation_marl.fused`: one implementation for both paths.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "Geometry",
    "compute_geometry",
    "to_frenet",
    "from_frenet",
    "wrap_gap",
    "wrap_angle_difference",
    "vector_norm",
    "frenet_heading",
    "angular_rate_of",
    "frenet_components",
    "world_components",
    "TWO_PI",
]

TWO_PI = 2.0 * math.pi


class Geometry(NamedTuple):
    """Relative geometry of every agent with respect to the target and its ring neighbours.

    Attributes:
        relative_position: ``p̄ = p - p0``, shape ``(B, N, 2)``, world frame.
        relative_velocity: ``v̄ = v - v0``, shape ``(B, N, 2)``, world frame.
        distance: ``ρ = |p̄|``, shape ``(B, N)``.
        heading: unit x-axis of each agent's Frenet-Serret frame, ``p̄ / ρ`` (``(1, 0)`` where
            ``ρ = 0``, where the frame is undefined), shape ``(B, N, 2)``.
        angle: ``α``, polar angle of ``p̄`` in ``(-π, π]``, shape ``(B, N)``.
        angular_rate: ``dα/dt = (p̄ × v̄) / ρ²`` (0 where ``ρ = 0``), shape ``(B, N)``.
        gap_next: ``α̂_i``, counter-clockwise angle from agent i to i+ in ``[0, 2π)``, ``(B, N)``.
        gap_prev: ``α̂_{i-}``, counter-clockwise angle from i- to i in ``[0, 2π)``, ``(B, N)``.
        gap_rate_next: ``dα̂_i/dt = dα_{i+}/dt - dα_i/dt``, shape ``(B, N)``.
        gap_rate_prev: ``dα̂_{i-}/dt = dα_i/dt - dα_{i-}/dt``, shape ``(B, N)``.
    """

    relative_position: np.ndarray
    relative_velocity: np.ndarray
    distance: np.ndarray
    heading: np.ndarray
    angle: np.ndarray
    angular_rate: np.ndarray
    gap_next: np.ndarray
    gap_prev: np.ndarray
    gap_rate_next: np.ndarray
    gap_rate_prev: np.ndarray


def wrap_gap(angle_difference):
    """Map an angle difference (float or array) to ``[0, 2π)``.

    ``%`` can round up to exactly 2π for tiny negative inputs; the second ``%`` maps that
    2π to 0 and is exact on ``[0, 2π)``. Written with ``%`` only (no ``np.where``) so that
    numba compiles the same function, and the dtype of the input is kept.
    """
    return (angle_difference % TWO_PI) % TWO_PI


def wrap_angle_difference(angle_difference):
    """``[0, 2π)`` for the difference of two angles in ``(-π, π]`` (``|difference| < 2π``),
    equal to :func:`wrap_gap` there but without its two floating-point remainders, which
    cost more than the rest of a geometry update. The dtype of the input is kept."""
    full_turn = angle_difference * 0.0 + TWO_PI  # 2π in the input's dtype
    gap = angle_difference + full_turn * (angle_difference < 0.0)
    # Adding 2π to a tiny negative difference rounds to exactly 2π, which belongs to 0.
    return gap - full_turn * (gap >= full_turn)


def vector_norm(x, y):
    """``sqrt(x² + y²)`` (floats or arrays). Not ``hypot``: its overflow guard costs several
    times the square root, and states leave the arena (``bound``) long before ``x²`` overflows."""
    return np.sqrt(x * x + y * y)


def frenet_heading(x, y, distance):
    """Frenet heading of a relative position ``(x, y)`` at ``distance = vector_norm(x, y)``
    (floats or arrays).

    Returns ``(cos, sin, safe_distance)``: the heading ``(x, y) / distance``, ``(1, 0)`` at
    the target where the frame is undefined, and ``safe_distance`` (``distance``, or 1 at the
    target) to divide by. At the target ``x = y = 0``, so adding the ``at_target`` flag
    gives exactly those values.
    """
    at_target = distance == 0.0
    safe_distance = distance + at_target
    return x / safe_distance + at_target, y / safe_distance, safe_distance


def angular_rate_of(x, y, velocity_x, velocity_y, safe_distance):
    """``dα/dt = (p̄ × v̄) / ρ²`` from components (0 at the target, where the cross product is 0)."""
    return (x * velocity_y - y * velocity_x) / (safe_distance * safe_distance)


def frenet_components(cos, sin, x, y):
    """World-frame components ``(x, y)`` in the Frenet frame with x-axis ``(cos, sin)``."""
    return cos * x + sin * y, cos * y - sin * x


def world_components(cos, sin, x, y):
    """Frenet-frame components ``(x, y)`` in the world frame (inverse of :func:`frenet_components`)."""
    return cos * x - sin * y, sin * x + cos * y


def compute_geometry(
    positions: np.ndarray,
    velocities: np.ndarray,
    target_position: np.ndarray,
    target_velocity: np.ndarray,
) -> Geometry:
    """Geometry of agents ``(B, N, 2)`` about a target ``(B, 2)``; see :class:`Geometry`."""
    relative_position = positions - target_position[:, None, :]
    relative_velocity = velocities - target_velocity[:, None, :]
    x, y = relative_position[..., 0], relative_position[..., 1]
    distance = vector_norm(x, y)
    cos, sin, safe_distance = frenet_heading(x, y, distance)
    heading = np.stack([cos, sin], axis=-1)
    angle = np.arctan2(y, x)
    angular_rate = angular_rate_of(x, y, relative_velocity[..., 0], relative_velocity[..., 1], safe_distance)
    gap_next = wrap_angle_difference(np.roll(angle, -1, axis=-1) - angle)
    gap_rate_next = np.roll(angular_rate, -1, axis=-1) - angular_rate
    return Geometry(
        relative_position=relative_position,
        relative_velocity=relative_velocity,
        distance=distance,
        heading=heading,
        angle=angle,
        angular_rate=angular_rate,
        gap_next=gap_next,
        gap_prev=np.roll(gap_next, 1, axis=-1),
        gap_rate_next=gap_rate_next,
        gap_rate_prev=np.roll(gap_rate_next, 1, axis=-1),
    )


def to_frenet(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """World-frame vectors ``(..., 2)`` expressed in the Frenet frames with x-axis ``heading``."""
    return np.stack(frenet_components(heading[..., 0], heading[..., 1], vectors[..., 0], vectors[..., 1]), axis=-1)


def from_frenet(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Frenet-frame vectors ``(..., 2)`` expressed in the world frame (inverse of :func:`to_frenet`)."""
    return np.stack(world_components(heading[..., 0], heading[..., 1], vectors[..., 0], vectors[..., 1]), axis=-1)
