"""PettingZoo adapters: the batched simulator at ``B = 1``.

## Agents

``agent_0 .. agent_{N-1}`` in label order (counter-clockwise around the target at the
start); agent ``i``'s ring neighbours are ``agent_{i+1}`` and ``agent_{i-1}`` (mod N).

## Observation Space

``Box(low, high, (obs_dim,), float32)``, the named layout of :mod:`formation_marl.observation`
(``env.unwrapped.layout``), all in the agent's Frenet frame. The bounds are finite and follow
from the config's ``bound``, ``max_acceleration``, ``dt`` and formation
(:mod:`formation_marl.spaces`, ``env.unwrapped.envelope``); every observation is clipped into
the box, which acts only beyond the physical envelope (the angular rates of close passes
included). Observations and ``state()`` are float32 by default, as PettingZoo's own
environments, Gymnasium's ``Box`` and VMAS hand out, so a float32 network reads them as they
come; the simulation itself runs in float64 (``EnvConfig.dtype``) and the values are rounded
once, after the clip. ``parallel_env(space_dtype="float64")`` hands out the simulator's
float64 values unrounded (and float64 spaces).

## Action Space

``Box(-max_acceleration, max_acceleration, (2,), float32)``: the acceleration in the agent's Frenet
frame (radial, tangential), or world ``(x, y)`` with ``action_frame="world"``. Actions
outside the box are clipped component-wise; non-finite actions are a ``ValueError``. With
one ``max_acceleration`` per agent (heterogeneous saturation) each agent's box is its own.
Actions of any real dtype are taken; the simulator clips them at the exact (float64) limit,
which the float32 box's bound approximates to float32 precision.

## Rewards

See ``docs/environment.md``: minus the weighted squares of the agent's radial, gap and
angular-rate errors and of its excess control effort; zero at the desired formation.

## Episode End

All agents are truncated at ``max_steps`` (``max_cycles``, PettingZoo's name, is accepted for
it); all are terminated when any agent is farther
than ``bound`` from the target or the state is not finite (``infos[agent]["termination"]``).
With ``agent_failures``, a failing agent alone is terminated at its failure step (cause
``3``) and leaves ``env.agents``; the others relink their ring around it and go on.

A ``step()`` after the episode's end answers five empty dicts, as PettingZoo's own envs do
(SuperSuit's ``black_death_v3`` makes that step); a ``step()`` before the first ``reset()``
is a ``RuntimeError``. Actions for agents that have failed are ignored (TorchRL's
``PettingZooWrapper`` sends one for every agent); an action for an unknown agent is a
``ValueError``.

## Infos

Every ``reset()`` and ``step()`` returns, for every agent, a dict with the same keys and
the same Python scalar types (so array-based wrappers such as TorchRL's
``PettingZooWrapper`` can build their specs from the infos of ``reset()``):

| key | type | meaning |
|---|---|---|
| ``radial_error`` | float | ρ_i - R_i |
| ``gap_error`` | float | α̂_i - d_i |
| ``prev_gap_error`` | float | α̂_{i-} - d_{i-} |
| ``rate_error`` | float | dα_i/dt - Ω |
| ``speed_error`` | float | ‖v̄_i‖ - abs(R_i Ω) |
| ``out_of_bounds`` | bool | this agent is farther than ``bound`` from the target |
| ``non_finite`` | bool | the state overflowed (the same for every agent) |
| ``termination`` | int | why the episode terminated: :class:`TerminationCause` |

``termination`` codes (:class:`TerminationCause`): ``0`` not terminated (also at
truncation and on every reset), ``1`` some agent is out of bounds, ``2`` the state is not
finite (takes precedence over ``1``), ``3`` this agent failed (``agent_failures``). The AEC
view returns the same dicts.

## Version History

* v0: initial release; observations, ``state()`` and the spaces float32 by default
  (``space_dtype``), the dynamics, rewards and infos unchanged.
"""

from __future__ import annotations

import enum
from typing import Any, Dict, Mapping, Optional

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from formation_marl.config import EnvConfig
from formation_marl.formulas import ERROR_NAMES
from formation_marl.simulator import FormationSimulator
from formation_marl.spaces import ObservationEnvelope
from formation_marl.validation import as_real_array

__all__ = ["FormationParallelEnv", "TerminationCause", "INFO_KEYS", "SPACE_DTYPES", "parallel_env", "env", "raw_env"]

# The dtype of the spaces and of the observations and state handed out: float32 by default, as
# PettingZoo's own environments, Gymnasium's Box and VMAS; the simulation runs in the
# simulator's dtype (EnvConfig.dtype) either way.
SPACE_DTYPES = ("float32", "float64")
# The per-agent error components that the simulator reports, in info order.
ERROR_INFO_KEYS = ERROR_NAMES
# Every per-agent info dict has exactly these keys, on reset and on every step.
INFO_KEYS = ERROR_INFO_KEYS + ("out_of_bounds", "non_finite", "termination")


class TerminationCause(enum.IntEnum):
    """``infos[agent]["termination"]``: why the episode terminated (stored as a plain ``int``)."""

    NOT_TERMINATED = 0
    OUT_OF_BOUNDS = 1
    NON_FINITE = 2
    FAILED = 3


class FormationParallelEnv(ParallelEnv):
    """General formation control, PettingZoo parallel API (see module docstring)."""

    metadata = {
        "name": "formation_v0",
        "render_modes": ["human", "rgb_array"],
        "is_parallelizable": True,
        "render_fps": 20,
    }

    def __init__(self, space_dtype: str = "float32", **config: Any):
        if space_dtype not in SPACE_DTYPES:
            raise ValueError(f"space_dtype must be one of {list(SPACE_DTYPES)}, got {space_dtype!r}")
        self.config = EnvConfig.from_kwargs(config)
        self.render_mode = self.config.render_mode
        self.simulator = FormationSimulator(1, self.config, autoreset=False)
        self.layout = self.simulator.layout
        self.possible_agents = [f"agent_{i}" for i in range(self.config.num_agents)]
        self.agents: list = []
        self._agent_index = {name: i for i, name in enumerate(self.possible_agents)}
        dtype = self.simulator.dtype
        self.space_dtype = np.dtype(space_dtype)
        self.envelope = ObservationEnvelope.for_config(self.config)
        low, high = self.envelope.bounds(self.layout)
        # The clip in the simulator's dtype, before the cast: rounding is monotone, so a value
        # inside the simulator's box stays inside the cast box, and a clipped value is its bound.
        # Bounds past the handed-out dtype's range (a huge bound or max_acceleration) are capped to it.
        largest = float(np.finfo(self.space_dtype).max)
        self._observation_low = np.clip(low, -largest, largest).astype(dtype)
        self._observation_high = np.clip(high, -largest, largest).astype(dtype)
        self._observation_space = gymnasium.spaces.Box(
            self._observation_low.astype(self.space_dtype), self._observation_high.astype(self.space_dtype),
            dtype=self.space_dtype)
        self._action_spaces = {
            agent: gymnasium.spaces.Box(-min(limit, largest), min(limit, largest), (2,), self.space_dtype)
            for agent, limit in zip(self.possible_agents, self.config.acceleration_limits.tolist())
        }
        # The dicts that older PettingZoo client code reads (the AEC view has them too).
        self.observation_spaces = dict.fromkeys(self.possible_agents, self._observation_space)
        self.action_spaces = dict(self._action_spaces)
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (self.simulator.state_size,), self.space_dtype)
        self._renderer = None
        self._has_reset = False

    # ----------------------------------------------------------------- spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        self._check_agent(agent)
        return self._action_spaces[agent]

    def _check_agent(self, agent: str) -> None:
        if agent not in self._agent_index:
            raise ValueError(f"unknown agent {agent!r}; agents: {self.possible_agents}")

    # ----------------------------------------------------------------- views of the state
    @property
    def positions(self) -> np.ndarray:
        """World-frame agent positions ``(N, 2)`` (a copy)."""
        return self.simulator.positions[0].copy()

    @property
    def velocities(self) -> np.ndarray:
        """World-frame agent velocities ``(N, 2)`` (a copy)."""
        return self.simulator.velocities[0].copy()

    @property
    def time(self) -> float:
        return float(self.simulator.time[0])

    @property
    def np_random(self) -> np.random.Generator:
        """The simulator's generator (reseeded by ``reset(seed=...)``), which wrappers that
        draw at random (SuperSuit's ``frame_skip_v0``) share, as Gymnasium envs share theirs."""
        return self.simulator.rng

    @property
    def target_state(self):
        """Target position, velocity and acceleration, each ``(2,)``, at the current time."""
        return tuple(part[0].copy() for part in self.simulator.target_state)

    def state(self) -> np.ndarray:
        """The centralised state ``(6N + 3,)`` of :meth:`FormationSimulator.global_state`."""
        if not self._has_reset:
            raise RuntimeError("state() was called before reset(): call reset() first")
        return self.simulator.global_state()[0].astype(self.space_dtype, copy=False)

    # ----------------------------------------------------------------- API
    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        observations, infos = self.simulator.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        self._has_reset = True
        if self._renderer is not None:
            self._renderer.clear_trails()
        self._record_frame()
        return self._per_agent(observations[0]), self._agent_infos(infos)

    def step(self, actions: Dict[str, Any]):
        if not self._has_reset:
            raise RuntimeError("step() was called before reset(): call reset() first")
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions must be a dict {{agent: action of shape (2,)}}, got {type(actions).__name__}")
        if not self.agents:
            return self._after_the_end(actions)
        if actions.keys() != set(self.agents):  # one set comparison on the common path
            missing = [agent for agent in self.agents if agent not in actions]
            if missing:
                raise ValueError(f"actions are missing for agent(s) {missing}")
            unknown = [agent for agent in actions if agent not in self._agent_index]
            if unknown:
                raise ValueError(f"actions given for unknown agent(s) {unknown}; agents: {self.possible_agents}")
            # Actions for agents that have left (failed) are ignored, as PettingZoo's envs do:
            # TorchRL's PettingZooWrapper sends one for every agent of its groups.
            actions = {agent: actions[agent] for agent in self.agents}
        # One conversion for the common case; the per-agent checks below name the bad agent.
        # (The simulator executes no action for a failed agent, whatever its row holds.)
        batch = self._fast_batch(actions)
        if batch is None:
            # Failed agents take no action: their rows stay zero.
            batch = np.zeros((1, len(self.possible_agents), 2), dtype=self.simulator.dtype)
            for agent, action in actions.items():
                array = as_real_array(action, f"action for {agent}", expected="a numeric array of shape (2,)")
                if array.shape != (2,):
                    raise ValueError(f"action for {agent} must have shape (2,), got {array.shape}")
                if not np.all(np.isfinite(array)):
                    raise ValueError(f"action for {agent} must be finite, got {array.tolist()}")
                batch[0, self._agent_index[agent]] = array
        # The checks above are the simulator's validation (shape (1, N, 2), finite, its dtype).
        observations, rewards, terminated, truncated, infos = self.simulator.step_validated(batch)
        agent_infos = self._agent_infos(infos, bool(terminated[0]))
        ended, timed_out = bool(terminated[0]), bool(truncated[0])
        result = (
            self._per_agent(observations[0]),
            dict(zip(self.possible_agents, rewards[0].tolist())),
            dict.fromkeys(self.possible_agents, ended),
            dict.fromkeys(self.possible_agents, timed_out),
            agent_infos,
        )
        if len(self.agents) < len(self.possible_agents) or "failed" in infos:
            result = self._running_only(result, infos["failed"][0])
        if ended or timed_out:
            self.agents = []
        self._record_frame()
        if self.render_mode == "human":
            self.render()
        return result

    def _after_the_end(self, actions: Mapping[str, Any]) -> tuple:
        """A step after the episode's end: no agent is left to answer, the state stays."""
        if actions:
            gymnasium.logger.warn(
                f"step() after the episode's end ignores the actions for {sorted(actions)}: call reset() to start a new one"
            )
        return {}, {}, {}, {}, {}

    def _running_only(self, result: tuple, failed: np.ndarray) -> tuple:
        """``result`` for the agents that ran this step; those that failed in it are
        terminated (alone) and leave :attr:`agents`."""
        running = list(self.agents)
        observations, rewards, terminations, truncations, infos = ({agent: part[agent] for agent in running} for part in result)
        for index in np.flatnonzero(failed):
            agent = self.possible_agents[index]
            terminations[agent] = True
            infos[agent]["termination"] = int(TerminationCause.FAILED)
        self.agents = [agent for agent in running if not failed[self._agent_index[agent]]]
        return observations, rewards, terminations, truncations, infos

    def _fast_batch(self, actions: Mapping[str, Any]) -> Optional[np.ndarray]:
        """All agents' actions as one real, finite ``(1, N, 2)`` array, or ``None`` when any
        action needs the per-agent checks (which name the agent in their error)."""
        if len(actions) != len(self.possible_agents):
            return None
        try:
            stacked = np.array([actions[agent] for agent in self.possible_agents])
        except (KeyError, TypeError, ValueError):
            return None
        if stacked.dtype.kind not in "biuf" or stacked.shape != (len(self.possible_agents), 2):
            return None
        if not np.isfinite(stacked).all():
            return None
        return stacked.astype(self.simulator.dtype, copy=False)[None]

    def _per_agent(self, observations: np.ndarray) -> Dict[str, np.ndarray]:
        """One row per agent, clipped into the observation box (a new array, never the simulator's)."""
        # np.minimum(np.maximum(...)) is np.clip without its argument checks (a third faster here).
        clipped = np.maximum(observations, self._observation_low)
        np.minimum(clipped, self._observation_high, out=clipped)
        return dict(zip(self.possible_agents, clipped.astype(self.space_dtype, copy=False)))

    def _agent_infos(self, infos: Dict[str, Any], terminated: bool = False) -> Dict[str, dict]:
        """The simulator's infos of env 0 as one dict per agent with the keys :data:`INFO_KEYS`."""
        non_finite = bool(infos["non_finite"][0])
        if not terminated:
            cause = TerminationCause.NOT_TERMINATED
        elif non_finite:
            cause = TerminationCause.NON_FINITE
        else:
            cause = TerminationCause.OUT_OF_BOUNDS
        count = len(self.possible_agents)
        # Columns as Python lists: one conversion per key, not one per agent and key.
        columns = [infos[key][0].tolist() for key in ERROR_INFO_KEYS + ("out_of_bounds",)]
        columns += [[non_finite] * count, [int(cause)] * count]
        return {agent: dict(zip(INFO_KEYS, values)) for agent, values in zip(self.possible_agents, zip(*columns))}

    # ----------------------------------------------------------------- rendering
    def _record_frame(self) -> None:
        if self.render_mode is None:
            return
        if self._renderer is None:
            from formation_marl.render import FormationRenderer

            self._renderer = FormationRenderer(self.simulator.radii, self.render_mode)
        self._renderer.record(self.simulator.positions[0], self.simulator.target_state[0][0])

    def render(self, mode: Optional[str] = None):
        """The frame of the current state: ``(H, W, 3)`` ``uint8`` in ``rgb_array`` mode.

        ``mode`` is accepted for clients that pass one (RLlib's ``ParallelPettingZooEnv``
        passes its own ``render_mode``, ``None`` by default): ``None`` or the env's
        ``render_mode``; the mode is fixed when the env is made."""
        if mode is not None and mode != self.render_mode:
            raise ValueError(
                f"render(mode={mode!r}): this env renders in render_mode={self.render_mode!r}, set when it is made "
                f"(parallel_env(render_mode={mode!r}))"
            )
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._renderer is None:
            raise RuntimeError("call reset() before render()")
        return self._renderer.draw(self.time)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(space_dtype: str = "float32", **config: Any) -> FormationParallelEnv:
    """A PettingZoo ``ParallelEnv``; keywords are :class:`EnvConfig` fields, and
    ``space_dtype`` (``"float32"``, the default, or ``"float64"``) that of its spaces and of
    the observations and state it hands out."""
    return FormationParallelEnv(space_dtype, **config)


def raw_env(space_dtype: str = "float32", **config: Any):
    """The AEC view of :func:`parallel_env`."""
    return parallel_to_aec(FormationParallelEnv(space_dtype, **config))


env = raw_env
