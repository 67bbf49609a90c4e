"""Validated environment configuration (one frozen dataclass; unknown keys are errors)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Tuple, Union

from formation_marl.spec import FormationSpec, make_formation
from formation_marl.targets import Target, make_target
from formation_marl.validation import is_integer, is_real_number

__all__ = ["EnvConfig", "ACTION_FRAMES", "REWARD_MODES", "RENDER_MODES"]

ACTION_FRAMES = ("frenet", "world")
REWARD_MODES = ("local", "team", "imitation")
RENDER_MODES = (None, "human", "rgb_array")
DTYPES = ("float64", "float32")
BACKENDS = ("auto", "numba", "numpy")


def _positive(name: str, value: Any) -> float:
    if not is_real_number(value):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def _non_negative(name: str, value: Any) -> float:
    if not is_real_number(value):
        raise TypeError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


def _choice(name: str, value: Any, choices: tuple) -> Any:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines a formation task. Every field is a keyword of
    :func:`formation_marl.parallel_env` and :func:`formation_marl.batched_env`.

    Attributes:
        formation: a :class:`FormationSpec` or a preset name (``paper-1``, ``paper-2``, ``paper-3``).
        target: a preset name (``static``, ``constant-velocity``, ``circle``, ``figure-eight``),
            a :class:`~formation_marl.targets.Target`, or a callable ``t -> (p, v, a)``.
        dt: control period; the action is held constant (zero-order hold) over it.
        max_steps: episodes are truncated after this many steps.
        max_acceleration: actions are clipped component-wise to ``[-max, max]``.
        action_frame: ``"frenet"`` (each agent's Frenet-Serret frame) or ``"world"``.
        reward: ``"local"`` (own errors), ``"team"`` (mean of all agents' local rewards) or
            ``"imitation"`` (closeness to the expert's action).
        radial_weight, gap_weight, rate_weight, effort_weight: weights of the reward terms.
        spawn_radius: random starts place agents at a distance in ``[min, max]`` of the
            target (uniform in area); ``min`` is the minimum start distance to the target.
        initial_speed: random starts draw each velocity component relative to the target
            uniformly in ``[-initial_speed, initial_speed]``.
        bound: an episode terminates when an agent is farther than ``bound`` from the target.
        render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
        dtype: ``"float64"`` (default) or ``"float32"`` state and observations.
        backend: ``"auto"`` (numba when it imports, unless ``FORMATION_MARL_BACKEND=numpy``),
            ``"numba"`` (the fused compiled kernel) or ``"numpy"`` (the array fallback); both
            run the same formulas (``docs/performance.md``).
    """

    formation: Union[FormationSpec, str] = "paper-1"
    target: Union[Target, str, Callable] = "static"
    dt: float = 0.05
    max_steps: int = 1000
    max_acceleration: float = 20.0
    action_frame: str = "frenet"
    reward: str = "local"
    radial_weight: float = 1.0
    gap_weight: float = 1.0
    rate_weight: float = 1.0
    effort_weight: float = 0.01
    spawn_radius: Tuple[float, float] = (0.5, 3.0)
    initial_speed: float = 0.5
    bound: float = 50.0
    render_mode: Optional[str] = None
    dtype: str = "float64"
    backend: str = "auto"
    spec: FormationSpec = field(init=False, repr=False, compare=False)
    target_trajectory: Target = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "spec", make_formation(self.formation))
        object.__setattr__(self, "target_trajectory", make_target(self.target))
        for name in ("dt", "max_acceleration", "bound"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("radial_weight", "gap_weight", "rate_weight", "effort_weight", "initial_speed"):
            object.__setattr__(self, name, _non_negative(name, getattr(self, name)))
        if not is_integer(self.max_steps):
            raise TypeError(f"max_steps must be an integer, got {self.max_steps!r}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps!r}")
        _choice("action_frame", self.action_frame, ACTION_FRAMES)
        _choice("reward", self.reward, REWARD_MODES)
        _choice("render_mode", self.render_mode, RENDER_MODES)
        _choice("dtype", self.dtype, DTYPES)
        _choice("backend", self.backend, BACKENDS)
        try:
            low, high = (float(v) for v in self.spawn_radius)
        except (TypeError, ValueError):
            raise ValueError(f"spawn_radius must be a pair (min, max), got {self.spawn_radius!r}") from None
        if not (math.isfinite(low) and math.isfinite(high) and 0.0 < low <= high):
            raise ValueError(f"spawn_radius must satisfy 0 < min <= max (finite), got {self.spawn_radius!r}")
        if high >= self.bound:
            raise ValueError(f"spawn_radius max {high!r} must be smaller than bound {self.bound!r}")
        object.__setattr__(self, "spawn_radius", (low, high))

    @classmethod
    def from_kwargs(cls, config: Mapping[str, Any]) -> EnvConfig:
        """Build from keyword arguments; an unknown key is a ``TypeError`` naming it."""
        known = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(config) - known)
        if unknown:
            raise TypeError(f"unknown config key(s) {unknown}; known keys: {sorted(known)}")
        return cls(**config)

    @property
    def num_agents(self) -> int:
        return self.spec.num_agents

    def to_dict(self) -> dict:
        """The config as plain values (the formation as R/d/omega), e.g. to save with a checkpoint."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        values["formation"] = {
            "name": self.spec.name,
            "R": self.spec.R.tolist(),
            "d": self.spec.d.tolist(),
            "omega": self.spec.omega,
        }
        if not isinstance(self.target, str):
            values["target"] = repr(self.target)
        values["spawn_radius"] = list(self.spawn_radius)
        return values
