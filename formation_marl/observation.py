"""The observation layout: a named table of slices, shared by the simulator, the expert,
learned policies and the docs.

Every vector is expressed in the observing agent's Frenet-Serret frame (origin at the
agent, x-axis along ``p̄_i = p_i - p0``, y-axis 90° counter-clockwise), so the observation
is unchanged when the whole world is rotated or translated.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np

from formation_marl.geometry import Geometry, to_frenet

__all__ = ["ObservationLayout", "OBSERVATION_FIELDS", "WORLD_HEADING_FIELD", "build_observations"]

# (name, size, meaning) in layout order.
OBSERVATION_FIELDS: Tuple[Tuple[str, int, str], ...] = (
    ("target_distance", 1, "ρ_i = ‖p_i - p0‖"),
    ("target_velocity", 2, "v̄_i = v_i - v0 (radial, tangential)"),
    ("target_acceleration", 2, "a0, the target's acceleration"),
    ("next_position", 2, "p_{i+} - p_i, the successor's position relative to the agent"),
    ("next_velocity", 2, "v_{i+} - v_i"),
    ("prev_position", 2, "p_{i-} - p_i, the predecessor's position relative to the agent"),
    ("prev_velocity", 2, "v_{i-} - v_i"),
    ("desired_radius", 1, "R_i"),
    ("desired_gap_next", 1, "d_i, desired counter-clockwise gap to i+"),
    ("desired_gap_prev", 1, "d_{i-}, desired counter-clockwise gap from i-"),
    ("desired_rate", 1, "Ω"),
    ("gap_next", 1, "α̂_i in [0, 2π), counter-clockwise angle from i to i+ about the target"),
    ("gap_prev", 1, "α̂_{i-} in [0, 2π), counter-clockwise angle from i- to i"),
    ("gap_rate_next", 1, "dα̂_i/dt = dα_{i+}/dt - dα_i/dt"),
    ("gap_rate_prev", 1, "dα̂_{i-}/dt = dα_i/dt - dα_{i-}/dt"),
    ("radial_error", 1, "ρ_i - R_i"),
    ("angular_rate", 1, "dα_i/dt = (p̄ × v̄) / ρ²"),
)

# Only with action_frame="world": the Frenet x-axis in world coordinates (cos α_i, sin α_i),
# which a policy needs to turn a Frenet-frame intention into a world-frame acceleration.
WORLD_HEADING_FIELD: Tuple[str, int, str] = (
    "world_heading",
    2,
    "(cos α_i, sin α_i), world-frame direction of the Frenet x-axis (action_frame='world' only)",
)


@dataclass(frozen=True)
class ObservationLayout:
    """Named slices into an observation vector.

    ``layout["gap_next"]`` is a slice; ``layout.size`` the observation length;
    ``layout.get(obs, "target_velocity")`` reads a field from ``obs[..., :]``.
    """

    fields: Tuple[Tuple[str, int, str], ...]

    @classmethod
    def for_action_frame(cls, action_frame: str) -> ObservationLayout:
        fields = OBSERVATION_FIELDS + ((WORLD_HEADING_FIELD,) if action_frame == "world" else ())
        return cls(fields)

    @functools.cached_property
    def slices(self) -> Dict[str, slice]:
        """Field name to slice (computed once: the layout is frozen; treat it as read-only)."""
        slices, start = {}, 0
        for name, size, _ in self.fields:
            slices[name] = slice(start, start + size)
            start += size
        return slices

    @functools.cached_property
    def size(self) -> int:
        return sum(size for _, size, _ in self.fields)

    def __getitem__(self, name: str) -> slice:
        try:
            return self.slices[name]
        except KeyError:
            raise KeyError(f"unknown observation field {name!r}; fields: {list(self.slices)}") from None

    def get(self, observations: np.ndarray, name: str) -> np.ndarray:
        """Field ``name`` of ``observations`` (..., size): shape (...,) for scalars, else (..., k)."""
        part = observations[..., self[name]]
        return part[..., 0] if part.shape[-1] == 1 else part

    def markdown_table(self) -> str:
        rows = ["| index | field | size | meaning |", "|---|---|---|---|"]
        for name, size, meaning in self.fields:
            s = self[name]
            index = str(s.start) if size == 1 else f"{s.start}:{s.stop}"
            rows.append(f"| {index} | `{name}` | {size} | {meaning} |")
        return "\n".join(rows)


def build_observations(
    layout: ObservationLayout,
    geometry: Geometry,
    target_acceleration: np.ndarray,
    radii: np.ndarray,
    gaps: np.ndarray,
    omega: float,
    out: np.ndarray,
) -> np.ndarray:
    """Fill ``out`` (B, N, layout.size) with every agent's local observation.

    Args:
        geometry: from :func:`formation_marl.geometry.compute_geometry`.
        target_acceleration: ``a0``, shape ``(B, 2)``, world frame.
        radii, gaps: the formation's ``R`` and ``d``, shape ``(N,)``.
    """
    heading = geometry.heading
    positions = geometry.relative_position
    velocities = geometry.relative_velocity
    slices = layout.slices

    def put(name: str, value: np.ndarray) -> None:
        out[..., slices[name]] = value if value.ndim == out.ndim else value[..., None]

    put("target_distance", geometry.distance)
    put("target_velocity", to_frenet(velocities, heading))
    put("target_acceleration", to_frenet(np.broadcast_to(target_acceleration[:, None, :], heading.shape), heading))
    for prefix, shift in (("next", -1), ("prev", 1)):
        put(f"{prefix}_position", to_frenet(np.roll(positions, shift, axis=1) - positions, heading))
        put(f"{prefix}_velocity", to_frenet(np.roll(velocities, shift, axis=1) - velocities, heading))
    put("desired_radius", np.broadcast_to(radii, geometry.distance.shape))
    put("desired_gap_next", np.broadcast_to(gaps, geometry.distance.shape))
    put("desired_gap_prev", np.broadcast_to(np.roll(gaps, 1), geometry.distance.shape))
    put("desired_rate", np.full(geometry.distance.shape, omega))
    put("gap_next", geometry.gap_next)
    put("gap_prev", geometry.gap_prev)
    put("gap_rate_next", geometry.gap_rate_next)
    put("gap_rate_prev", geometry.gap_rate_prev)
    put("radial_error", geometry.distance - radii)
    put("angular_rate", geometry.angular_rate)
    if "world_heading" in slices:
        put("world_heading", heading)
    return out
