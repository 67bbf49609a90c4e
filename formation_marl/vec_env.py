"""Stable-Baselines3 ``VecEnv`` adapter with parameter sharing.

``B`` formation environments of ``N`` agents each are exposed as ``B·N`` single-agent rows,
so one SB3 policy (PPO, SAC, ...) is shared by every agent. Row ``k`` is agent
``k % N`` of environment ``k // N``. All rows are views of one
:class:`~formation_marl.simulator.FormationSimulator` (the one physics path), stepped
together, auto-reset in the same step.

## Rows and spaces

* ``observation_space``: ``Box(-inf, inf, (obs_dim,))`` with the simulator's dtype, the named
  layout of :mod:`formation_marl.observation` (``venv.layout``).
* ``action_space``: ``Box(-max_acceleration, max_acceleration, (2,))`` in the configured
  action frame; actions outside the box are clipped component-wise (documented). With one
  ``max_acceleration`` per agent, every row shares the box of the largest limit (SB3 has one
  space for all rows) and the simulator clips row ``k`` to agent ``k % N``'s own limit.
* ``step`` returns observations ``(B·N, obs_dim)``, rewards ``(B·N,)`` float32 (SB3's
  convention), dones ``(B·N,)`` bool and a list of ``B·N`` info dicts.

## Episode ends and bootstrapping

When environment ``b`` ends, all of its ``N`` rows are done. Their info dicts carry
``terminal_observation`` (the row's last observation of the finished episode, ``(obs_dim,)``)
and ``TimeLimit.truncated`` (``True`` when the episode hit ``max_steps`` without
terminating), which is what SB3's PPO/A2C/SAC read to bootstrap the value at time limits,
and what :class:`~stable_baselines3.common.vec_env.VecNormalize` normalises. Rows that are
not done get an empty info dict (building ``B·N`` dicts of error components each step
would cost more than the physics); the batched errors of the last step are in
:attr:`FormationVecEnv.last_infos`.

## Failing agents keep their rows

With ``agent_failures`` the number of rows never changes. A failed agent's row is done at
its failure step (its info carries ``terminal_observation`` and ``TimeLimit.truncated =
False``, and ``"failed": True``); from then until its environment resets the row is
masked: its observation stays the last one, its reward is 0 and it is not done, and
:attr:`FormationVecEnv.active_rows` ``(B·N,)`` is false there (use it to mask losses).

## VecEnv API on shared rows

``seed(s)`` reseeds the one simulator generator at the next ``reset`` (row ``k`` reports
seed ``s + k``, SB3's convention). ``get_attr(name)`` reads the attribute from the
simulator (then from its config); ``set_attr`` and ``env_method`` act on the simulator,
which every row shares, so ``set_attr`` accepts only ``indices`` covering every row.
``env_is_wrapped`` is ``False`` for every row: there are no Gymnasium wrappers inside.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Type

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from formation_marl.config import EnvConfig
from formation_marl.simulator import FormationSimulator
from formation_marl.validation import is_integer

__all__ = ["FormationVecEnv", "sb3_vec_env"]


class FormationVecEnv(VecEnv):
    """``B`` environments × ``N`` agents as ``B·N`` SB3 rows (see module docstring).

    Args:
        num_envs: ``B``, the number of formation environments (SB3's ``num_envs`` is ``B·N``).
        config: an :class:`~formation_marl.config.EnvConfig`.
    """

    def __init__(self, num_envs: int, config: EnvConfig):
        if not isinstance(config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig, got {config!r}")
        # The simulator validates num_envs (an integer >= 1) with a message naming it.
        self.simulator = FormationSimulator(num_envs, config, autoreset=True)
        self.config = config
        self.num_formations = self.simulator.num_envs
        self.num_agents = self.simulator.num_agents
        self.layout = self.simulator.layout
        dtype = self.simulator.dtype
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (self.layout.size,), dtype)
        limit = config.max_acceleration_bound
        action_space = gymnasium.spaces.Box(-limit, limit, (2,), dtype)
        self.last_infos: Dict[str, Any] = {}
        self.active_rows = np.ones(self.num_formations * self.num_agents, dtype=bool)
        self._actions: Optional[np.ndarray] = None
        super().__init__(self.num_formations * self.num_agents, observation_space, action_space)

    # ------------------------------------------------------------------ core API
    def reset(self) -> VecEnvObs:
        """Reset every environment; uses the seed of :meth:`seed` and the options of
        ``set_options`` once. Returns observations ``(B·N, obs_dim)``."""
        seed = self._seeds[0]
        options = self._options[0] or None
        observations, infos = self.simulator.reset(seed=seed, options=options)
        self._reset_seeds()
        self._reset_options()
        self.last_infos = infos
        self.active_rows[:] = True
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return observations.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        """Store actions ``(B·N, 2)`` (or ``(B·N·2,)``) for :meth:`step_wait`."""
        array = np.asarray(actions)
        if array.size != self.num_envs * 2:
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {array.shape}")
        self._actions = array.reshape(self.num_formations, self.num_agents, 2)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every environment with the stored actions; see the module docstring."""
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        actions, self._actions = self._actions, None
        observations, rewards, terminated, truncated, infos = self.simulator.step(actions)
        self.last_infos = infos
        rows = self.num_envs
        done_envs = terminated | truncated
        dones = np.repeat(done_envs, self.num_agents)
        row_infos: List[Dict[str, Any]] = [{} for _ in range(rows)]
        if done_envs.any():
            final = infos["final_observation"]
            for env in np.flatnonzero(done_envs):
                # SB3 bootstraps from terminal_observation when TimeLimit.truncated is True.
                time_limit = bool(truncated[env] and not terminated[env])
                for agent in range(self.num_agents):
                    row_infos[env * self.num_agents + agent] = {
                        "terminal_observation": final[env, agent],
                        "TimeLimit.truncated": time_limit,
                    }
        if "failed" in infos:
            failed = infos["failed"].reshape(rows) & ~dones
            for row in np.flatnonzero(failed):
                row_infos[row] = {"terminal_observation": observations.reshape(rows, -1)[row], "TimeLimit.truncated": False, "failed": True}
            dones = dones | failed
            self.active_rows = infos["active"].reshape(rows) | np.repeat(done_envs, self.num_agents)
        return (
            observations.reshape(rows, -1),
            rewards.reshape(rows).astype(np.float32),
            dones,
            row_infos,
        )

    def close(self) -> None:
        """Nothing to release: the simulator holds arrays only."""

    # ------------------------------------------------------------------ attributes of shared rows
    def _rows(self, indices: VecEnvIndices) -> List[int]:
        rows = list(self._get_indices(indices))
        for row in rows:
            if not is_integer(row) or not 0 <= row < self.num_envs:
                raise ValueError(f"indices: row {row!r} is not in [0, {self.num_envs})")
        return rows

    def _owner(self, attr_name: str) -> Any:
        if hasattr(self.simulator, attr_name):
            return self.simulator
        if hasattr(self.config, attr_name):
            return self.config
        raise AttributeError(f"formation environments have no attribute {attr_name!r}")

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> List[Any]:
        """``getattr`` on the simulator (then its config), once per requested row."""
        value = getattr(self._owner(attr_name), attr_name)
        return [value for _ in self._rows(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set a simulator attribute. Rows share one simulator, so ``indices`` must cover all rows."""
        rows = self._rows(indices)
        if sorted(set(rows)) != list(range(self.num_envs)):
            raise ValueError(
                f"set_attr({attr_name!r}): all {self.num_envs} rows share one simulator; "
                f"indices must cover every row, got {len(set(rows))} row(s)"
            )
        setattr(self.simulator, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> List[Any]:
        """Call a simulator method once (rows share it); its result is repeated per requested row."""
        rows = self._rows(indices)
        method = getattr(self.simulator, method_name, None)
        if not callable(method):
            raise AttributeError(f"the simulator has no method {method_name!r}")
        result = method(*method_args, **method_kwargs)
        return [result for _ in rows]

    def env_is_wrapped(
        self, wrapper_class: Type[gymnasium.Wrapper], indices: VecEnvIndices = None
    ) -> List[bool]:
        """No row is wrapped by a Gymnasium wrapper."""
        return [False for _ in self._rows(indices)]

    def get_images(self) -> Sequence[Optional[np.ndarray]]:
        """No per-row images: render a formation with :func:`formation_marl.parallel_env`."""
        return [None for _ in range(self.num_envs)]


def sb3_vec_env(num_envs: int, **config: Any) -> FormationVecEnv:
    """An SB3 ``VecEnv`` of ``num_envs`` formations × ``N`` agents = ``num_envs·N`` rows sharing
    one policy; keywords are :class:`~formation_marl.config.EnvConfig` fields."""
    return FormationVecEnv(num_envs, EnvConfig.from_kwargs(config))
