"""Validated environment configuration (one frozen dataclass; unknown keys are errors)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Optional, Tuple, Union

import numpy as np

from formation_marl.perturbations import (
    FAILED_AGENT_MODES,
    Disturbance,
    check_acceleration_limits,
    check_agent_failures,
    check_disturbance,
    check_observation_delay,
)
from formation_marl.reward_shaping import REWARD_TRANSFORMS, TERMINATION_REWARDS
from formation_marl.spec import FormationSpec, make_formation
from formation_marl.targets import Target, make_target
from formation_marl.validation import is_integer, is_real_number, positive_number

__all__ = ["EnvConfig", "ACTION_FRAMES", "REWARD_MODES", "RENDER_MODES"]

ACTION_FRAMES = ("frenet", "world")
REWARD_MODES = ("local", "team", "imitation")
RENDER_MODES = (None, "human", "rgb_array")
DTYPES = ("float64", "float32")
BACKENDS = ("auto", "numba", "numpy")
# PettingZoo's name for the episode length (a keyword of pettingzoo.make): an alias of max_steps.
MAX_CYCLES = "max_cycles"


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
        max_steps: episodes are truncated after this many steps (``max_cycles`` in
            :meth:`from_kwargs`, PettingZoo's name for it).
        max_acceleration: actions are clipped component-wise to ``[-max, max]``: one number
            for every agent, or one per agent (a sequence of length N, heterogeneous
            saturation; :attr:`acceleration_limits` is always the ``(N,)`` array).
        action_frame: ``"frenet"`` (each agent's Frenet-Serret frame) or ``"world"``.
        reward: ``"local"`` (own errors), ``"team"`` (mean of all agents' local rewards) or
            ``"imitation"`` (closeness to the expert's action).
        radial_weight, gap_weight, rate_weight, effort_weight: weights of the reward terms.
        reward_transform: ``"log"`` (default): the reward is ``-log(1 + c / reward_log_floor²)``
            of the mode's cost ``c >= 0`` (minus the untransformed reward: an agent's weighted
            squared errors and excess effort, the team's mean of them, or the squared action
            error), so that halving a large error pays as much as halving a small one, as the
            score's log scale does; ``"none"``: the reward is ``-c`` (the ``-v0`` tasks).
        reward_log_floor: the cost scale ``f > 0`` of the log transform: below ``c = f²`` the
            reward is close to ``-c / f²``.
        termination_reward: ``"frozen"`` (default): the step that ends an episode early (an
            agent beyond ``bound``, or a non-finite state) pays its reward once for itself and
            once for every step left before ``max_steps``, as if the state froze there, which
            is how the score counts an episode that ends early; so leaving the bound never
            shortens a run of negative rewards. ``"step"``: that step pays its own reward
            only (the ``-v0`` tasks).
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
        observation_noise: standard deviation σ >= 0 of the Gaussian noise on every
            measurement an agent makes (its own and its two neighbours' positions and
            velocities relative to the target, each component, independently per observing
            agent); the observation is computed from the noisy measurements. 0: exact.
        action_noise: standard deviation σ >= 0 of the Gaussian actuator noise added to each
            component of the action before it is clipped and executed. 0: exact.
        observation_delay: ``k >= 0`` steps (``< max_steps``): each agent sees the observation
            of ``k`` steps ago; the first ``k`` steps of an episode repeat its start's.
        disturbance: an acceleration the agents do not observe, added to the executed one:
            ``None``, ``{"kind": "constant", "acceleration": [ax, ay]}`` (or ``N`` pairs, one
            per agent) or ``{"kind": "gusts", "scale": s, "correlation_time": tau,
            "per_agent": False}`` (an Ornstein-Uhlenbeck process of stationary standard
            deviation ``s`` per world component; one shared by all agents of an environment,
            or one per agent with ``per_agent=True``); see :class:`Disturbance`.
        agent_failures: ``(time, agent_index)`` pairs: at the first step whose time is
            ``>= time`` the agent stops and leaves the ring (see ``docs/challenges.md``).
        failed_agents: ``"vanish"`` (a failed agent is removed from the world) or ``"drift"``
            (it moves on with zero action, a passive obstacle).
    """

    formation: Union[FormationSpec, str] = "paper-1"
    target: Union[Target, str, Callable] = "static"
    dt: float = 0.05
    max_steps: int = 1000
    max_acceleration: Union[float, Tuple[float, ...]] = 20.0
    action_frame: str = "frenet"
    reward: str = "local"
    radial_weight: float = 1.0
    gap_weight: float = 1.0
    rate_weight: float = 1.0
    effort_weight: float = 0.01
    reward_transform: str = "log"
    reward_log_floor: float = 0.05
    termination_reward: str = "frozen"
    spawn_radius: Tuple[float, float] = (0.5, 3.0)
    initial_speed: float = 0.5
    bound: float = 50.0
    render_mode: Optional[str] = None
    dtype: str = "float64"
    backend: str = "auto"
    observation_noise: float = 0.0
    action_noise: float = 0.0
    observation_delay: int = 0
    disturbance: Optional[Union[Disturbance, Mapping[str, Any]]] = None
    agent_failures: Tuple[Tuple[float, int], ...] = ()
    failed_agents: str = "vanish"
    spec: FormationSpec = field(init=False, repr=False, compare=False)
    target_trajectory: Target = field(init=False, repr=False, compare=False)
    acceleration_limits: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "spec", make_formation(self.formation))
        object.__setattr__(self, "target_trajectory", make_target(self.target))
        for name in ("dt", "bound", "reward_log_floor"):
            object.__setattr__(self, name, positive_number(name, getattr(self, name)))
        num_agents = self.spec.num_agents
        limit, limits = check_acceleration_limits(self.max_acceleration, num_agents)
        object.__setattr__(self, "max_acceleration", limit)
        object.__setattr__(self, "acceleration_limits", limits)
        names = ("radial_weight", "gap_weight", "rate_weight", "effort_weight", "initial_speed")
        for name in names + ("observation_noise", "action_noise"):
            object.__setattr__(self, name, _non_negative(name, getattr(self, name)))
        if not is_integer(self.max_steps):
            raise TypeError(f"max_steps must be an integer, got {self.max_steps!r}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps!r}")
        _choice("action_frame", self.action_frame, ACTION_FRAMES)
        _choice("reward", self.reward, REWARD_MODES)
        _choice("reward_transform", self.reward_transform, REWARD_TRANSFORMS)
        _choice("termination_reward", self.termination_reward, TERMINATION_REWARDS)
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
        check_observation_delay(self.observation_delay, self.max_steps)
        object.__setattr__(self, "observation_delay", int(self.observation_delay))
        object.__setattr__(self, "disturbance", check_disturbance(self.disturbance, num_agents))
        object.__setattr__(self, "agent_failures", check_agent_failures(self.agent_failures, num_agents))
        _choice("failed_agents", self.failed_agents, FAILED_AGENT_MODES)

    @classmethod
    def from_kwargs(cls, config: Mapping[str, Any]) -> EnvConfig:
        """Build from keyword arguments; an unknown key is a ``TypeError`` naming it.

        ``max_cycles`` (PettingZoo's name for the episode length, a keyword of
        ``pettingzoo.make``) is accepted for ``max_steps``; giving both with different values
        is a ``ValueError``."""
        config = dict(config)
        if MAX_CYCLES in config:
            max_cycles = config.pop(MAX_CYCLES)
            if "max_steps" in config and config["max_steps"] != max_cycles:
                raise ValueError(
                    f"max_cycles={max_cycles!r} and max_steps={config['max_steps']!r} disagree: max_cycles is "
                    "PettingZoo's name for max_steps, give one of them"
                )
            config["max_steps"] = max_cycles
        known = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(config) - known)
        if unknown:
            raise TypeError(f"unknown config key(s) {unknown}; known keys: {sorted(known | {MAX_CYCLES})}")
        return cls(**config)

    @property
    def num_agents(self) -> int:
        return self.spec.num_agents

    @property
    def max_acceleration_bound(self) -> float:
        """The largest agent's acceleration limit (the action box every agent shares where an
        adapter has one space for all agents; each agent is then clipped to its own)."""
        return float(self.acceleration_limits.max())

    @property
    def perturbed(self) -> bool:
        """Whether any perturbation field is on (noise, delay, disturbance, failures)."""
        return bool(
            self.observation_noise or self.action_noise or self.observation_delay or self.disturbance
            or self.agent_failures
        )  # fmt: skip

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
        if isinstance(self.max_acceleration, tuple):
            values["max_acceleration"] = list(self.max_acceleration)
        if self.disturbance is not None:
            values["disturbance"] = self.disturbance.to_dict()
        values["agent_failures"] = [list(failure) for failure in self.agent_failures]
        return values
