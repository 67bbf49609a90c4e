"""Target trajectories ``t -> (position, velocity, acceleration)``, each exact in closed form.

Every target maps a time array of shape ``(B,)`` to three arrays of shape ``(B, 2)``
(:meth:`Target.evaluate`), and is also callable on a scalar time, returning three arrays of
shape ``(2,)``. Any user callable with that scalar signature is accepted by
:func:`make_target`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Tuple

import numpy as np

__all__ = [
    "Target",
    "StaticTarget",
    "ConstantVelocityTarget",
    "CircleTarget",
    "FigureEightTarget",
    "CallableTarget",
    "TARGET_PRESETS",
    "make_target",
]

TargetState = Tuple[np.ndarray, np.ndarray, np.ndarray]


class Target:
    """Base class: subclasses implement :meth:`evaluate` on a time array."""

    def evaluate(self, times: np.ndarray) -> TargetState:
        """Position, velocity, acceleration at ``times`` (B,), each of shape ``(B, 2)``."""
        raise NotImplementedError

    def __call__(self, time: float) -> TargetState:
        position, velocity, acceleration = self.evaluate(np.array([float(time)]))
        return position[0], velocity[0], acceleration[0]


@dataclass(frozen=True)
class StaticTarget(Target):
    """A target at rest at ``position``."""

    position: Tuple[float, float] = (0.0, 0.0)

    def evaluate(self, times: np.ndarray) -> TargetState:
        count = np.shape(times)[0]
        position = np.broadcast_to(np.asarray(self.position, dtype=np.float64), (count, 2)).copy()
        return position, np.zeros((count, 2)), np.zeros((count, 2))


@dataclass(frozen=True)
class ConstantVelocityTarget(Target):
    """``p(t) = start + velocity * t``."""

    start: Tuple[float, float] = (0.0, 0.0)
    velocity: Tuple[float, float] = (0.2, 0.1)

    def evaluate(self, times: np.ndarray) -> TargetState:
        times = np.asarray(times, dtype=np.float64)[:, None]
        velocity = np.asarray(self.velocity, dtype=np.float64)
        position = np.asarray(self.start, dtype=np.float64) + velocity * times
        return position, np.broadcast_to(velocity, position.shape).copy(), np.zeros_like(position)


@dataclass(frozen=True)
class CircleTarget(Target):
    """Uniform motion on a circle: ``p(t) = center + radius (cos(w t + phase), sin(w t + phase))``."""

    center: Tuple[float, float] = (0.0, 0.0)
    radius: float = 2.0
    angular_rate: float = 0.1
    phase: float = -math.pi / 2

    def evaluate(self, times: np.ndarray) -> TargetState:
        angle = self.angular_rate * np.asarray(times, dtype=np.float64) + self.phase
        unit = np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        tangent = np.stack([-np.sin(angle), np.cos(angle)], axis=-1)
        position = np.asarray(self.center, dtype=np.float64) + self.radius * unit
        velocity = self.radius * self.angular_rate * tangent
        acceleration = -self.radius * self.angular_rate**2 * unit
        return position, velocity, acceleration


@dataclass(frozen=True)
class FigureEightTarget(Target):
    """A Lissajous figure eight: ``p(t) = (a sin(w t), b sin(2 w t) / 2)`` starting at the origin."""

    width: float = 2.0
    height: float = 1.0
    angular_rate: float = 0.1

    def evaluate(self, times: np.ndarray) -> TargetState:
        w = self.angular_rate
        phase = w * np.asarray(times, dtype=np.float64)
        a, b = self.width, self.height
        position = np.stack([a * np.sin(phase), 0.5 * b * np.sin(2 * phase)], axis=-1)
        velocity = np.stack([a * w * np.cos(phase), b * w * np.cos(2 * phase)], axis=-1)
        acceleration = np.stack(
            [-a * w**2 * np.sin(phase), -2.0 * b * w**2 * np.sin(2 * phase)], axis=-1
        )
        return position, velocity, acceleration


class CallableTarget(Target):
    """Wraps a user callable ``t -> (position, velocity, acceleration)``, each shape ``(2,)``."""

    def __init__(self, function: Callable[[float], TargetState]):
        self.function = function

    def _call_checked(self, time: float) -> TargetState:
        result = self.function(float(time))
        if not isinstance(result, (tuple, list)) or len(result) != 3:
            raise ValueError(
                f"target: callable must return (position, velocity, acceleration), got {result!r}"
            )
        arrays = []
        for name, value in zip(("position", "velocity", "acceleration"), result):
            try:
                array = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as error:
                raise ValueError(
                    f"target: {name} must be a pair of numbers, got {value!r:.100} at t={time}"
                ) from error
            if array.shape != (2,):
                raise ValueError(f"target: {name} must have shape (2,), got {array.shape} at t={time}")
            if not np.all(np.isfinite(array)):
                raise ValueError(f"target: {name} must be finite, got {array.tolist()} at t={time}")
            arrays.append(array)
        return arrays[0], arrays[1], arrays[2]

    def evaluate(self, times: np.ndarray) -> TargetState:
        times = np.asarray(times, dtype=np.float64)
        unique_times, inverse = np.unique(times, return_inverse=True)
        states = [self._call_checked(time) for time in unique_times]
        stacked = [np.stack([state[k] for state in states])[inverse] for k in range(3)]
        return stacked[0], stacked[1], stacked[2]

    def __repr__(self) -> str:
        return f"CallableTarget({self.function!r})"


TARGET_PRESETS: dict[str, Callable[[], Target]] = {
    "static": StaticTarget,
    "constant-velocity": ConstantVelocityTarget,
    "circle": CircleTarget,
    "figure-eight": FigureEightTarget,
}


def make_target(target: Target | str | Callable[[float], TargetState]) -> Target:
    """A :class:`Target` from a preset name, a :class:`Target`, or a scalar-time callable."""
    if isinstance(target, Target):
        return target
    if isinstance(target, str):
        if target not in TARGET_PRESETS:
            raise ValueError(f"target: unknown preset {target!r}; known presets: {sorted(TARGET_PRESETS)}")
        return TARGET_PRESETS[target]()
    if callable(target):
        return CallableTarget(target)
    raise TypeError(f"target must be a preset name, a Target or a callable t -> (p, v, a), got {target!r}")
