"""The observation layout: a named table of slices, shared by the simulator, the expert,
learned policies and the docs.

Every vector is expressed in the observing agent's Frenet-Serret frame (origin at the
agent, x-axis along ``p̄_i = p_i - p0``, y-axis 90° counter-clockwise), so the observation
is unchanged when the whole world is rotated or translated.
"""

from __future__ import annotations

import collections
import functools
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np

from formation_marl.failures import RingLinks, neighbours
from formation_marl.formulas import local_observation, measured_observation
from formation_marl.geometry import Geometry

__all__ = [
    "ObservationLayout",
    "OBSERVATION_FIELDS",
    "FieldColumns",
    "WORLD_HEADING_FIELD",
    "build_observations",
    "build_measured_observations",
]

# (name, size, meaning) in layout order. A field is this entry and the line of
# formulas.local_observation that writes it: the kernels, the numpy builder and the expert
# find its columns by name (FieldColumns), and docs/environment.md shows markdown_table().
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

# The first column of each field of OBSERVATION_FIELDS, by name, as the formulas index an
# observation (formulas.local_observation writes, formulas.observed_limit_cycle reads).
# A namedtuple of ints: a global one is a compile-time constant in numba.
FieldColumns = collections.namedtuple("FieldColumns", [name for name, _, _ in OBSERVATION_FIELDS])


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

    @functools.cached_property
    def field_columns(self) -> FieldColumns:
        """The first column of each field of :data:`OBSERVATION_FIELDS` in this layout;
        ``KeyError`` naming the field when the layout lacks one."""
        return FieldColumns(*(self[name].start for name in FieldColumns._fields))

    def columns(self, fields: Tuple[Tuple[str, int], ...]) -> np.ndarray:
        """The column of each ``(field, component)`` of ``fields``, ``int64``."""
        return np.array([self[name].start + component for name, component in fields], dtype=np.int64)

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
    links: Optional[RingLinks] = None,
) -> np.ndarray:
    """Fill ``out`` (B, N, layout.size) with every agent's local observation
    (:func:`formation_marl.formulas.local_observation` on the ``(layout.size, B, N)`` planes
    of ``out``, ring neighbours by ``np.roll``).

    Args:
        geometry: from :func:`formation_marl.geometry.compute_geometry`.
        target_acceleration: ``a0``, shape ``(B, 2)``, world frame.
        radii, gaps: the formation's ``R`` and ``d``, shape ``(N,)``.
        links: the ring of the running agents when some have failed
            (:mod:`formation_marl.failures`): neighbours and desired gaps from it (a failed
            agent's row is meaningless: the simulator keeps its last row instead).
    """
    heading = geometry.heading
    cos, sin = heading[..., 0], heading[..., 1]
    positions = geometry.relative_position
    velocities = geometry.relative_velocity
    next_offset = _successors(positions, links) - positions
    next_velocity = _successors(velocities, links) - velocities
    prev_offset = _predecessors(positions, links) - positions
    prev_velocity = _predecessors(velocities, links) - velocities
    local_observation(
        np.moveaxis(out, -1, 0),
        layout.field_columns,
        cos=cos,
        sin=sin,
        distance=geometry.distance,
        velocity_x=velocities[..., 0],
        velocity_y=velocities[..., 1],
        target_acceleration_x=target_acceleration[:, None, 0],
        target_acceleration_y=target_acceleration[:, None, 1],
        next_offset_x=next_offset[..., 0],
        next_offset_y=next_offset[..., 1],
        next_velocity_x=next_velocity[..., 0],
        next_velocity_y=next_velocity[..., 1],
        prev_offset_x=prev_offset[..., 0],
        prev_offset_y=prev_offset[..., 1],
        prev_velocity_x=prev_velocity[..., 0],
        prev_velocity_y=prev_velocity[..., 1],
        radius=radii,
        gap=gaps if links is None else links.gaps,
        previous_gap=np.roll(gaps, 1) if links is None else links.previous_gaps,
        omega=omega,
        gap_next=geometry.gap_next,
        gap_prev=geometry.gap_prev,
        gap_rate_next=geometry.gap_rate_next,
        gap_rate_prev=geometry.gap_rate_prev,
        angular_rate=geometry.angular_rate,
    )
    if WORLD_HEADING_FIELD[0] in layout.slices:
        out[..., layout[WORLD_HEADING_FIELD[0]]] = heading
    return out


def _successors(values: np.ndarray, links: Optional[RingLinks]) -> np.ndarray:
    return np.roll(values, -1, axis=1) if links is None else neighbours(values, links.successor)


def _predecessors(values: np.ndarray, links: Optional[RingLinks]) -> np.ndarray:
    return np.roll(values, 1, axis=1) if links is None else neighbours(values, links.predecessor)


def build_measured_observations(
    layout: ObservationLayout,
    geometry: Geometry,
    noise: np.ndarray,
    target_acceleration: np.ndarray,
    radii: np.ndarray,
    gaps: np.ndarray,
    omega: float,
    out: np.ndarray,
    links: Optional[RingLinks] = None,
) -> np.ndarray:
    """:func:`build_observations` from noisy measurements: agent ``i`` measures its own, its
    successor's and its predecessor's ``(p̄, v̄)`` with the noise ``noise[b, i]`` ``(12,)``
    added in that order (own position, own velocity, next position, next velocity, prev
    position, prev velocity, world frame), through
    :func:`formation_marl.formulas.measured_observation`."""
    positions, velocities = geometry.relative_position, geometry.relative_velocity
    own = np.concatenate([positions, velocities], axis=-1)
    measured = np.concatenate([own, _successors(own, links), _predecessors(own, links)], axis=-1) + noise
    parts = [measured[..., column] for column in range(measured.shape[-1])]
    cos, sin = measured_observation(
        np.moveaxis(out, -1, 0),
        layout.field_columns,
        *parts,
        target_acceleration_x=target_acceleration[:, None, 0],
        target_acceleration_y=target_acceleration[:, None, 1],
        radius=radii,
        gap=gaps if links is None else links.gaps,
        previous_gap=np.roll(gaps, 1) if links is None else links.previous_gaps,
        omega=omega,
    )
    if WORLD_HEADING_FIELD[0] in layout.slices:
        out[..., layout[WORLD_HEADING_FIELD[0]]] = np.stack([cos, sin], axis=-1)
    return out
