"""Pure array geometry of the formation: the one place where ρ, α, dα/dt, gaps and the
Frenet-Serret rotation are computed.

All arrays are batched: agents ``(B, N, ...)``, target ``(B, 2)``. Agent ``i``'s ring
successor ``i+`` is index ``(i + 1) % N`` and its predecessor ``i-`` is ``(i - 1) % N``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = ["Geometry", "compute_geometry", "to_frenet", "from_frenet", "wrap_gap", "TWO_PI"]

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


def wrap_gap(angle_difference: np.ndarray) -> np.ndarray:
    """Map an angle difference to ``[0, 2π)`` (``np.mod`` can round up to exactly 2π)."""
    gap = np.mod(angle_difference, TWO_PI)
    return np.where(gap >= TWO_PI, gap - TWO_PI, gap)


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
    distance = np.hypot(x, y)
    at_target = distance == 0.0
    safe_distance = np.where(at_target, 1.0, distance)
    heading = np.stack([np.where(at_target, 1.0, x / safe_distance), y / safe_distance], axis=-1)
    angle = np.arctan2(y, x)
    cross = x * relative_velocity[..., 1] - y * relative_velocity[..., 0]
    angular_rate = np.where(at_target, 0.0, cross / (safe_distance * safe_distance))
    gap_next = wrap_gap(np.roll(angle, -1, axis=-1) - angle)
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
    cos, sin = heading[..., 0], heading[..., 1]
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x + sin * y, cos * y - sin * x], axis=-1)


def from_frenet(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Frenet-frame vectors ``(..., 2)`` expressed in the world frame (inverse of :func:`to_frenet`)."""
    cos, sin = heading[..., 0], heading[..., 1]
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x - sin * y, sin * x + cos * y], axis=-1)
