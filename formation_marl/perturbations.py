"""Perturbations of the nominal task: saturation, sensing and actuator noise, observation
delay and unobserved disturbances, as checks of the :class:`~formation_marl.config.EnvConfig`
fields and the per-simulator state that applies them.

Every random draw comes from the simulator's own generator, in a fixed order per step
(action noise, then the disturbance's update, then the key of the measurement noise of
the new state), in numpy, before the backend runs: both backends receive the same draws
and agree to rounding. The measurement draws themselves are a function of their key
(:mod:`formation_marl.normals`), which the compiled kernel evaluates in its own loop.
With every field off nothing here runs, so the nominal environment is unchanged bit for
bit. Failing agents are in :mod:`formation_marl.failures`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Tuple

import numpy as np

from formation_marl.normals import derived_key, standard_normals
from formation_marl.validation import as_real_array, is_integer, is_real_number, positive_number

__all__ = [
    "Disturbance",
    "DISTURBANCE_KINDS",
    "FAILED_AGENT_MODES",
    "MEASUREMENT_SIZE",
    "MeasurementDraws",
    "Perturbations",
    "check_acceleration_limits",
    "check_observation_delay",
    "check_disturbance",
    "check_agent_failures",
]

DISTURBANCE_KINDS = ("constant", "gusts")
FAILED_AGENT_MODES = ("vanish", "drift")
# Per observing agent: its own, its successor's and its predecessor's (p̄_x, p̄_y, v̄_x, v̄_y).
MEASUREMENT_SIZE = 12


class MeasurementDraws(NamedTuple):
    """The sensing noise of one refresh: ``keys`` ``(2,)`` uint64, the step's key and its
    :func:`~formation_marl.normals.derived_key`, and ``values`` ``(B, N, MEASUREMENT_SIZE)``
    float32, where the standard normal draws of element ``(env · N + agent) · 12 + column``
    are written (by whichever backend runs)."""

    keys: np.ndarray
    values: np.ndarray


def check_acceleration_limits(value: Any, num_agents: int) -> Tuple[Any, np.ndarray]:
    """``max_acceleration`` as given (a float, or a tuple of ``N`` floats) and as the
    read-only ``(N,)`` array of per-agent limits."""
    if is_real_number(value):
        limit = positive_number("max_acceleration", value)
        limits = np.full(num_agents, limit)
    else:
        if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__len__"):
            raise TypeError(f"max_acceleration must be a number or a sequence of {num_agents} numbers, got {value!r}")
        array = as_real_array(value, "max_acceleration")
        if array.shape != (num_agents,):
            raise ValueError(
                f"max_acceleration must be a number or one per agent (length {num_agents}), got shape "
                f"{array.shape}: {value!r}"
            )
        for agent, item in enumerate(array.tolist()):
            if not math.isfinite(item) or item <= 0.0:
                raise ValueError(f"max_acceleration[{agent}] (agent_{agent}) must be a finite number > 0, got {item!r}")
        limit = tuple(float(item) for item in array)
        limits = array.astype(np.float64)
    limits.setflags(write=False)
    return limit, limits


def check_observation_delay(value: Any, max_steps: int) -> None:
    if not is_integer(value):
        raise TypeError(f"observation_delay must be an integer number of steps, got {value!r}")
    if not 0 <= value < max_steps:
        raise ValueError(f"observation_delay must be in [0, max_steps={max_steps}), got {value!r}")


@dataclass(frozen=True)
class Disturbance:
    """An acceleration the agents do not observe, added to the executed one (world frame).

    Attributes:
        kind: ``"constant"`` or ``"gusts"``.
        acceleration: ``constant``: ``(ax, ay)`` shared by every agent, or ``N`` pairs, one per agent.
        scale: ``gusts``: stationary standard deviation of each world component.
        correlation_time: ``gusts``: τ of the Ornstein-Uhlenbeck process
            ``dw = -w/τ dt + scale sqrt(2/τ) dW``, sampled exactly at the control period and
            held over it; it starts from its stationary distribution at each reset.
        per_agent: ``gusts``: one process per agent (``True``) or one per environment, felt
            by all its agents alike (``False``, a wind field). A ``constant`` disturbance is
            per agent when ``acceleration`` has ``N`` rows.
    """

    kind: str
    acceleration: Tuple[Tuple[float, float], ...] = ()
    scale: float = 0.0
    correlation_time: float = 1.0
    per_agent: bool = False

    def to_dict(self) -> Dict[str, Any]:
        if self.kind == "constant":
            rows = [list(row) for row in self.acceleration]
            return {"kind": "constant", "acceleration": rows[0] if not self.per_agent else rows}
        return {"kind": "gusts", "scale": self.scale, "correlation_time": self.correlation_time, "per_agent": self.per_agent}


_DISTURBANCE_KEYS = {"constant": {"kind", "acceleration"}, "gusts": {"kind", "scale", "correlation_time", "per_agent"}}


def check_disturbance(value: Any, num_agents: int) -> Optional[Disturbance]:
    """``disturbance`` as a :class:`Disturbance` (or ``None``), every key checked."""
    if value is None:
        return None
    if isinstance(value, Disturbance):
        value = value.to_dict()
    if not isinstance(value, Mapping):
        raise TypeError(f"disturbance must be None or a dict with a 'kind', got {value!r}")
    kind = value.get("kind")
    if kind not in DISTURBANCE_KINDS:
        raise ValueError(f"disturbance['kind'] must be one of {list(DISTURBANCE_KINDS)}, got {kind!r}")
    unknown = sorted(set(value) - _DISTURBANCE_KEYS[kind])
    if unknown:
        raise ValueError(f"disturbance of kind {kind!r}: unknown key(s) {unknown}; known: {sorted(_DISTURBANCE_KEYS[kind])}")
    if kind == "constant":
        if "acceleration" not in value:
            raise ValueError(f"disturbance of kind 'constant' needs 'acceleration' [ax, ay], got {dict(value)!r}")
        array = as_real_array(value["acceleration"], "disturbance['acceleration']")
        if array.shape not in ((2,), (num_agents, 2)):
            raise ValueError(
                f"disturbance['acceleration'] must have shape (2,) or ({num_agents}, 2), got {array.shape}: "
                f"{value['acceleration']!r}"
            )
        if not np.isfinite(array).all():
            raise ValueError(f"disturbance['acceleration'] must be finite, got {value['acceleration']!r}")
        rows = tuple((float(x), float(y)) for x, y in np.atleast_2d(array))
        return Disturbance("constant", acceleration=rows, per_agent=array.ndim == 2)
    for key in ("scale", "correlation_time"):
        if key not in value:
            raise ValueError(f"disturbance of kind 'gusts' needs {key!r}, got {dict(value)!r}")
    scale = value["scale"]
    if not is_real_number(scale):
        raise TypeError(f"disturbance['scale'] must be a number, got {scale!r}")
    if not math.isfinite(float(scale)) or float(scale) < 0.0:
        raise ValueError(f"disturbance['scale'] must be a finite number >= 0, got {scale!r}")
    correlation_time = positive_number("disturbance['correlation_time']", value["correlation_time"])
    per_agent = value.get("per_agent", False)
    if not isinstance(per_agent, (bool, np.bool_)):
        raise TypeError(f"disturbance['per_agent'] must be a bool, got {per_agent!r}")
    return Disturbance("gusts", scale=float(scale), correlation_time=correlation_time, per_agent=bool(per_agent))


def check_agent_failures(value: Any, num_agents: int) -> Tuple[Tuple[float, int], ...]:
    """``agent_failures`` as a tuple of ``(time, agent_index)`` sorted by time; each agent
    fails at most once, and at least one agent never fails."""
    if isinstance(value, (str, bytes, Mapping)) or not hasattr(value, "__iter__"):
        raise TypeError(f"agent_failures must be a list of (time, agent_index) pairs, got {value!r}")
    failures = []
    for item in value:
        if isinstance(item, (str, bytes)) or not hasattr(item, "__len__") or len(item) != 2:
            raise ValueError(f"agent_failures: each entry must be a pair (time, agent_index), got {item!r}")
        time, agent = item
        if not is_real_number(time) or not math.isfinite(float(time)) or float(time) <= 0.0:
            raise ValueError(f"agent_failures: the time of {tuple(item)!r} must be a finite number > 0, got {time!r}")
        if not is_integer(agent):
            raise TypeError(f"agent_failures: the agent of {tuple(item)!r} must be an integer index, got {agent!r}")
        if not 0 <= agent < num_agents:
            raise ValueError(f"agent_failures: unknown agent {agent!r} in {tuple(item)!r}; agents are 0..{num_agents - 1}")
        failures.append((float(time), int(agent)))
    agents = [agent for _, agent in failures]
    repeated = sorted({agent for agent in agents if agents.count(agent) > 1})
    if repeated:
        raise ValueError(f"agent_failures: agent(s) {repeated} fail more than once in {list(value)!r}")
    if failures and len(set(agents)) >= num_agents:
        raise ValueError(f"agent_failures: every agent fails ({list(value)!r}); at least one must remain")
    return tuple(sorted(failures, key=lambda failure: (failure[0], failure[1])))


class Perturbations:
    """The random and stateful part of the perturbation fields for one simulator of ``B``
    environments (shapes ``(B, N, ...)``); the simulator calls it only when a field is on.

    Args:
        config: the :class:`~formation_marl.config.EnvConfig`.
        num_envs: ``B``.
        observation_size: ``obs_dim``.
        dtype: the observations' dtype.
    """

    def __init__(self, config: Any, num_envs: int, observation_size: int, dtype: np.dtype):
        self.num_envs, self.num_agents = num_envs, config.num_agents
        self.dt = config.dt
        self.action_noise = config.action_noise
        self.observation_noise = config.observation_noise
        self.delay = config.observation_delay
        self.disturbance = config.disturbance
        shape = (num_envs, self.num_agents, 2)
        self.wind = np.zeros(shape)
        if self.disturbance is not None and self.disturbance.kind == "constant":
            self.wind[...] = np.array(self.disturbance.acceleration)
        # The ring of the last k+1 observation arrays (see delayed), and one reused buffer
        # for the measurement draws (they are consumed within the call that draws them).
        self.history: Optional[List[Optional[np.ndarray]]] = None
        if self.delay:
            observation_shape = (num_envs, self.num_agents, observation_size)
            self.history = [np.zeros(observation_shape, dtype) for _ in range(self.delay + 1)]
            self.history[1] = None
        self.slot = 0
        self._draws = None
        if self.observation_noise:
            self._draws = np.empty((num_envs, self.num_agents, MEASUREMENT_SIZE), np.float32)

    @property
    def gusts(self) -> bool:
        return self.disturbance is not None and self.disturbance.kind == "gusts"

    def _gust_rows(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Standard normal draws ``(count, N, 2)``: one per agent or one per env, repeated."""
        if self.disturbance.per_agent:
            return rng.standard_normal((count, self.num_agents, 2))
        return np.repeat(rng.standard_normal((count, 1, 2)), self.num_agents, axis=1)

    # ------------------------------------------------------------------ per step
    def noisy_actions(self, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``actions`` ``(B, N, 2)`` plus actuator noise (a new array; the same one when off)."""
        if not self.action_noise:
            return actions
        noise = rng.standard_normal(actions.shape)
        return (actions + self.action_noise * noise).astype(actions.dtype, copy=False)

    def step_disturbance(self, rng: np.random.Generator) -> Optional[np.ndarray]:
        """The disturbance ``(B, N, 2)`` held over this step (``None`` when off); gusts then
        advance one period (exact Ornstein-Uhlenbeck transition)."""
        if self.disturbance is None:
            return None
        held = self.wind.copy()
        if self.gusts:
            decay = math.exp(-self.dt / self.disturbance.correlation_time)
            spread = self.disturbance.scale * math.sqrt(1.0 - decay * decay)
            self.wind = decay * self.wind + spread * self._gust_rows(rng, self.num_envs)
        return held

    def measurement_noise(self, rng: np.random.Generator) -> Optional[MeasurementDraws]:
        """The measurement draws of one refresh (``None`` when off): a key from ``rng``
        and the buffer their values go to, reused by the next call. The compiled kernel
        computes the values of the environments it recomputes; the numpy path all of them
        in :meth:`scaled_noise`."""
        if not self.observation_noise:
            return None
        key = rng.integers(0, 2**64, dtype=np.uint64)
        return MeasurementDraws(np.array([key, derived_key(key)], dtype=np.uint64), self._draws)

    def scaled_noise(self, draws: MeasurementDraws) -> np.ndarray:
        """The noise ``σ · z`` in float64 of every environment, with the float32 draws ``z``
        that the compiled kernel stores and scales (see :mod:`formation_marl.normals`)."""
        values = standard_normals(int(draws.keys[0]), draws.values.size).astype(np.float32)
        draws.values[...] = values.reshape(draws.values.shape)
        return self.observation_noise * draws.values.astype(np.float64)

    def delayed(self, observations: np.ndarray) -> np.ndarray:
        """Keep the current observations ``(B, N, obs_dim)`` and return those of ``k`` steps
        ago (``observations`` itself when there is no delay).

        Index-based, without copies: the ring holds the arrays themselves (each step's is new
        and nobody else holds it), and the one returned leaves the ring, so nothing here
        writes into an array once it is returned. Its place, :attr:`slot` + 1, stays empty
        until the next step's array takes it."""
        if self.history is None:
            return observations
        size = self.delay + 1
        self.slot = (self.slot + 1) % size
        self.history[self.slot] = observations
        oldest = (self.slot + 1) % size
        delayed, self.history[oldest] = self.history[oldest], None
        return delayed

    # ------------------------------------------------------------------ reset
    def reset(self, env_mask: np.ndarray, observations: np.ndarray, rng: Optional[np.random.Generator]) -> None:
        """New episodes where ``env_mask`` ``(B,)``: gusts from their stationary distribution
        (when ``rng`` is given), and every delay slot filled with the start ``observations``."""
        if self.gusts and rng is not None:
            self.wind[env_mask] = self.disturbance.scale * self._gust_rows(rng, int(env_mask.sum()))
        if self.history is not None:
            for stored in self.history:
                if stored is not None:
                    stored[env_mask] = observations[env_mask]

    def get_state(self) -> Dict[str, Any]:
        history = None
        if self.history is not None:
            template = next(stored for stored in self.history if stored is not None)
            history = np.stack([np.zeros_like(template) if stored is None else stored for stored in self.history])
        return {"wind": self.wind.copy(), "slot": self.slot, "history": history}

    def set_state(self, state: Mapping[str, Any]) -> None:
        self.wind = np.array(state["wind"])
        self.slot = int(state["slot"])
        if self.history is not None:
            self.history = [np.array(stored) for stored in state["history"]]
            # The slot the next step writes holds nothing that is read.
            self.history[(self.slot + 1) % (self.delay + 1)] = None
