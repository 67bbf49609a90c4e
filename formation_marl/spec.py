"""Formation specifications: the paper's admissible general formation ``(R, d, Ω)``.

A formation gives every agent ``i`` (label order, counter-clockwise around the target) a
desired distance ``R[i]`` to the target, a desired counter-clockwise angular gap ``d[i]``
to its ring successor ``i+``, and one desired angular rate ``omega`` shared by all agents.
It is *admissible* when ``R > 0``, ``d > 0`` and ``sum(d) == 2π``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from formation_marl.validation import is_integer

__all__ = [
    "FormationSpec",
    "FORMATION_PRESETS",
    "PAPER_3_POINTS",
    "make_formation",
    "gaps_from_weights",
]

TWO_PI = 2.0 * math.pi
GAP_SUM_TOLERANCE = 1e-9


def _as_vector(name: str, value: object) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise TypeError(f"FormationSpec.{name} must be a sequence of numbers, got {value!r}") from error
    if array.ndim != 1:
        raise ValueError(f"FormationSpec.{name} must be one-dimensional, got shape {array.shape}")
    return array


@dataclass(frozen=True, eq=False)
class FormationSpec:
    """An admissible general formation.

    Attributes:
        R: desired distance of each agent to the target, shape ``(N,)``, every entry > 0.
        d: desired counter-clockwise angular gap from agent ``i`` to agent ``i+1`` (mod N),
            shape ``(N,)``, every entry > 0, summing to 2π within 1e-9.
        omega: desired angular rate about the target (rad per time unit); > 0 is
            counter-clockwise, < 0 clockwise, 0 holds the formation static relative to it.

    Raises:
        ValueError: naming the field and value when the formation is not admissible.
    """

    R: np.ndarray
    d: np.ndarray
    omega: float
    name: str = field(default="custom", compare=False)

    def __post_init__(self) -> None:
        radii = _as_vector("R", self.R)
        gaps = _as_vector("d", self.d)
        try:
            omega = float(self.omega)
        except (TypeError, ValueError) as error:
            raise TypeError(f"FormationSpec.omega must be a number, got {self.omega!r}") from error
        if radii.shape != gaps.shape:
            raise ValueError(
                f"FormationSpec.R and FormationSpec.d must have equal lengths, got {radii.size} and {gaps.size}"
            )
        if radii.size < 2:
            raise ValueError(f"FormationSpec needs N >= 2 agents, got N = {radii.size}")
        for name, array in (("R", radii), ("d", gaps)):
            if not np.all(np.isfinite(array)):
                raise ValueError(f"FormationSpec.{name} must be finite, got {array.tolist()}")
            bad = np.flatnonzero(array <= 0.0)
            if bad.size:
                index = int(bad[0])
                raise ValueError(f"FormationSpec.{name}[{index}] must be > 0, got {float(array[index])!r}")
        if not math.isfinite(omega):
            raise ValueError(f"FormationSpec.omega must be finite, got {omega!r}")
        gap_sum = float(gaps.sum())
        if abs(gap_sum - TWO_PI) > GAP_SUM_TOLERANCE:
            raise ValueError(
                f"FormationSpec.d must sum to 2π = {TWO_PI!r} (tolerance {GAP_SUM_TOLERANCE}), got sum {gap_sum!r}"
            )
        radii.setflags(write=False)
        gaps.setflags(write=False)
        object.__setattr__(self, "R", radii)
        object.__setattr__(self, "d", gaps)
        object.__setattr__(self, "omega", omega)

    @property
    def num_agents(self) -> int:
        return int(self.R.size)

    @property
    def previous_gaps(self) -> np.ndarray:
        """``d[i-]``, the desired gap from the ring predecessor to agent ``i``, shape ``(N,)``."""
        return np.roll(self.d, 1)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, FormationSpec):
            return NotImplemented
        return (
            self.omega == other.omega
            and np.array_equal(self.R, other.R)
            and np.array_equal(self.d, other.d)
        )

    def __hash__(self) -> int:
        return hash((self.omega, self.R.tobytes(), self.d.tobytes()))

    def __repr__(self) -> str:
        return (
            f"FormationSpec(name={self.name!r}, N={self.num_agents}, R={np.round(self.R, 6).tolist()}, "
            f"d={np.round(self.d, 6).tolist()}, omega={self.omega})"
        )

    def desired_points(self, first_angle: float = 0.0) -> np.ndarray:
        """Desired positions relative to the target with agent 0 at ``first_angle``, shape ``(N, 2)``."""
        angles = first_angle + np.concatenate([[0.0], np.cumsum(self.d[:-1])])
        return self.R[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=-1)

    @classmethod
    def regular_polygon(cls, num_agents: int, radius: float = 1.0, omega: float = 0.0) -> FormationSpec:
        """``num_agents`` agents on one circle of ``radius`` with equal gaps 2π/N."""
        num_agents = _check_count(num_agents)
        if isinstance(radius, (bool, np.bool_, str, bytes)):
            raise TypeError(f"FormationSpec.regular_polygon radius must be a number, got {radius!r}")
        try:
            radius = float(radius)
        except (TypeError, ValueError) as error:
            raise TypeError(f"FormationSpec.regular_polygon radius must be a number, got {radius!r}") from error
        return cls(
            R=np.full(num_agents, radius),
            d=np.full(num_agents, TWO_PI / num_agents),
            omega=omega,
            name=f"polygon-{num_agents}",
        )

    @classmethod
    def concentric(
        cls, num_agents: int, radii: Sequence[float] = (0.6, 1.5), omega: float = 0.0
    ) -> FormationSpec:
        """Equal gaps; agent ``i`` gets ``radii[i % len(radii)]`` (alternating circles)."""
        num_agents = _check_count(num_agents)
        ring = _as_vector("R", radii)
        if ring.size == 0:
            raise ValueError("FormationSpec.concentric radii must not be empty")
        return cls(
            R=ring[np.arange(num_agents) % ring.size],
            d=np.full(num_agents, TWO_PI / num_agents),
            omega=omega,
            name=f"concentric-{num_agents}",
        )

    @classmethod
    def from_points(cls, points: Sequence[Sequence[float]], omega: float = 0.0) -> FormationSpec:
        """The formation whose desired positions relative to the target are ``points`` (N, 2).

        Points are labelled counter-clockwise by their angle in ``[0, 2π)``; ``R`` is each
        point's distance to the target and ``d`` the angle to the next point. Two points on
        one ray would need a zero gap, which is not admissible.
        """
        try:
            array = np.array(points, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise TypeError(
                f"FormationSpec.from_points points must be an (N, 2) array of numbers, got {points!r:.200}"
            ) from error
        if array.ndim != 2 or array.shape[1] != 2:
            raise ValueError(f"FormationSpec.from_points points must have shape (N, 2), got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"FormationSpec.from_points points must be finite, got {array.tolist()}")
        angles = np.mod(np.arctan2(array[:, 1], array[:, 0]), TWO_PI)
        order = np.argsort(angles, kind="stable")
        angles = angles[order]
        radii = np.hypot(array[order, 0], array[order, 1])
        gaps = np.diff(np.concatenate([angles, [angles[0] + TWO_PI]]))
        return cls(R=radii, d=gaps, omega=omega, name="from-points")


def gaps_from_weights(weights: np.ndarray) -> np.ndarray:
    """Desired gaps ``d`` proportional to positive ``weights`` ``(N,)``, summing to 2π: the
    last gap takes what rounding leaves, so that the formation is admissible."""
    gaps = TWO_PI * weights / weights.sum()
    gaps[-1] = TWO_PI - gaps[:-1].sum()
    return gaps


def _check_count(num_agents: object) -> int:
    if not is_integer(num_agents):
        raise TypeError(f"num_agents must be an integer, got {num_agents!r}")
    if num_agents < 2:
        raise ValueError(f"num_agents must be >= 2, got {num_agents}")
    return int(num_agents)


# Paper example 3 leaves the triangle's coordinates open. We use the right triangle with
# vertices (-0.8, -0.8), (1.6, -0.8), (-0.8, 1.6) (right angle at the first, centroid on the
# target) with one agent at each vertex and one at each edge midpoint.
PAPER_3_POINTS = np.array(
    [[-0.8, -0.8], [0.4, -0.8], [1.6, -0.8], [0.4, 0.4], [-0.8, 1.6], [-0.8, 0.4]]
)


def _paper_presets() -> dict[str, FormationSpec]:
    paper_1 = FormationSpec.regular_polygon(6, radius=1.0, omega=-0.2)
    paper_2 = FormationSpec.concentric(6, radii=(0.6, 1.5), omega=1.0)
    paper_3 = FormationSpec.from_points(PAPER_3_POINTS, omega=0.0)
    presets = {}
    for name, spec in (("paper-1", paper_1), ("paper-2", paper_2), ("paper-3", paper_3)):
        presets[name] = FormationSpec(R=spec.R, d=spec.d, omega=spec.omega, name=name)
    return presets


FORMATION_PRESETS: dict[str, FormationSpec] = _paper_presets()


def make_formation(formation: FormationSpec | str) -> FormationSpec:
    """A spec from a :class:`FormationSpec` or a preset name (see ``FORMATION_PRESETS``)."""
    if isinstance(formation, FormationSpec):
        return formation
    if isinstance(formation, str):
        if formation not in FORMATION_PRESETS:
            raise ValueError(
                f"formation: unknown preset {formation!r}; known presets: {sorted(FORMATION_PRESETS)}"
            )
        return FORMATION_PRESETS[formation]
    raise TypeError(f"formation must be a FormationSpec or a preset name, got {formation!r}")
