"""The bounded observation box of the PettingZoo adapters, derived from the env's own limits.

An episode ends when an agent is farther than ``bound`` from the target, and every action is
clipped to ``±max_acceleration`` per component, so how far and how fast an agent can be while
it is observed follows from the config (:class:`ObservationEnvelope`). Each field of the
observation layout gets its bound from that envelope:

| fields | bound |
|---|---|
| ``target_distance`` | ``[0, distance]`` |
| ``target_velocity`` | ``±speed`` per component |
| ``target_acceleration`` | ``±max(target_acceleration, 1)`` per component |
| ``next_position``, ``prev_position`` | ``±2 distance`` per component |
| ``next_velocity``, ``prev_velocity`` | ``±2 speed`` per component |
| ``desired_radius`` | ``[0, max R]`` |
| ``desired_gap_next``, ``desired_gap_prev``, ``gap_next``, ``gap_prev`` | ``[0, 2π]`` |
| ``desired_rate`` | ``±max(abs(Ω), 1)`` |
| ``angular_rate`` | ``±π/dt`` |
| ``gap_rate_next``, ``gap_rate_prev`` | ``±2π/dt`` |
| ``radial_error`` | ``[-max R, distance]`` |
| ``world_heading`` | ``[-1, 1]`` per component |

The envelope (derivation in ``docs/clients.md``): ``A = √2 max_acceleration + |disturbance| +
max |a0|`` bounds the agent's acceleration relative to the target (gusts counted at 6
standard deviations); a random start moves at most ``v0 = √2 initial_speed`` relative to the
target; an agent that stays within ``bound`` of the target can then move no faster than
``sqrt(v0² + 4 A (bound + A dt²/8))``, and one more step (the one that ends the episode) adds
at most ``A dt`` to that speed (``speed``) and ``speed dt`` to the distance (``distance``).
Angular rates ``(p̄ × v̄) / ρ²`` grow without limit as an agent passes close to the target;
their bound is half a turn per control period, the most the control rate resolves. The
widths of at least 1 keep every component's range non-empty, as normalising wrappers divide
by it.

The PettingZoo adapters clip each observation into the box, so the box holds for every
observation they return. The physical bounds are not reached from the env's random starts;
the clip acts on the angular rates of close passes, on starts given through
``reset(options=...)`` outside the envelope, and on the tails of Gaussian noise and gusts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Tuple

import numpy as np

from formation_marl.observation import ObservationLayout

if TYPE_CHECKING:
    from formation_marl.config import EnvConfig

__all__ = ["ObservationEnvelope", "GUST_STANDARD_DEVIATIONS", "TARGET_SAMPLES"]

# Gaussian gusts have no largest value: the envelope counts them at this many standard
# deviations of each world component (the clip holds the box beyond it).
GUST_STANDARD_DEVIATIONS = 6.0
# The target's acceleration is read at every step time of an episode up to this many steps,
# and at this many evenly spread step times beyond (a callable target is called once each).
TARGET_SAMPLES = 1000


@dataclass(frozen=True)
class ObservationEnvelope:
    """How far from and how fast relative to the target an observed agent can be.

    Attributes:
        distance: the largest observed distance ``ρ`` to the target.
        speed: the largest observed speed ``‖v̄‖`` relative to the target.
        relative_acceleration: ``A``, the bound on ``‖d v̄ / dt‖``.
        target_acceleration: the largest component ``abs(a0)`` over the episode's step times
            (:data:`TARGET_SAMPLES` of them at most, evenly spread).
        max_radius: ``max R``.
        omega: ``Ω``.
        dt: the control period.
    """

    distance: float
    speed: float
    relative_acceleration: float
    target_acceleration: float
    max_radius: float
    omega: float
    dt: float

    @classmethod
    def for_config(cls, config: EnvConfig) -> ObservationEnvelope:
        steps = np.unique(np.linspace(0, config.max_steps, min(config.max_steps, TARGET_SAMPLES) + 1).round())
        times = config.dt * steps
        _, _, target_acceleration = config.target_trajectory.evaluate(times)
        target_acceleration = np.asarray(target_acceleration, dtype=np.float64)
        largest_target_acceleration = float(np.linalg.norm(target_acceleration, axis=-1).max())
        # numpy scalars: an extreme config (dt = 1e200) gives an infinite bound, not an error.
        with np.errstate(over="ignore", invalid="ignore"):
            relative_acceleration = np.sqrt(2.0) * config.max_acceleration_bound + largest_target_acceleration
            relative_acceleration += _largest_disturbance(config)
            start_speed = np.sqrt(2.0) * config.initial_speed
            dt, bound = np.float64(config.dt), np.float64(config.bound)
            reach = bound + relative_acceleration * dt**2 / 8
            speed = np.sqrt(start_speed**2 + 4.0 * relative_acceleration * reach) + relative_acceleration * dt
            distance = bound + speed * dt
        return cls(
            distance=float(distance),
            speed=float(speed),
            relative_acceleration=float(relative_acceleration),
            target_acceleration=float(np.abs(target_acceleration).max()),
            max_radius=float(config.spec.R.max()),
            omega=float(config.spec.omega),
            dt=float(dt),
        )

    def bounds(self, layout: ObservationLayout) -> Tuple[np.ndarray, np.ndarray]:
        """``(low, high)``, each ``(layout.size,)`` float64, in the layout's order."""
        full_turn = 2.0 * math.pi
        rate = math.pi / self.dt
        target_acceleration = max(self.target_acceleration, 1.0)
        desired_rate = max(abs(self.omega), 1.0)
        field_bounds = {
            "target_distance": (0.0, self.distance),
            "target_velocity": (-self.speed, self.speed),
            "target_acceleration": (-target_acceleration, target_acceleration),
            "next_position": (-2.0 * self.distance, 2.0 * self.distance),
            "next_velocity": (-2.0 * self.speed, 2.0 * self.speed),
            "prev_position": (-2.0 * self.distance, 2.0 * self.distance),
            "prev_velocity": (-2.0 * self.speed, 2.0 * self.speed),
            "desired_radius": (0.0, self.max_radius),
            "desired_gap_next": (0.0, full_turn),
            "desired_gap_prev": (0.0, full_turn),
            "desired_rate": (-desired_rate, desired_rate),
            "gap_next": (0.0, full_turn),
            "gap_prev": (0.0, full_turn),
            "gap_rate_next": (-2.0 * rate, 2.0 * rate),
            "gap_rate_prev": (-2.0 * rate, 2.0 * rate),
            "radial_error": (-self.max_radius, self.distance),
            "angular_rate": (-rate, rate),
            "world_heading": (-1.0, 1.0),
        }
        low, high = np.empty(layout.size), np.empty(layout.size)
        for name, _, _ in layout.fields:
            low[layout[name]], high[layout[name]] = field_bounds[name]
        return low, high


def _largest_disturbance(config: EnvConfig) -> float:
    disturbance = config.disturbance
    if disturbance is None:
        return 0.0
    if disturbance.kind == "constant":
        return float(np.linalg.norm(np.asarray(disturbance.acceleration, dtype=np.float64), axis=-1).max())
    return math.sqrt(2.0) * GUST_STANDARD_DEVIATIONS * disturbance.scale
