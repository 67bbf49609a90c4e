"""TorchRL ``EnvBase`` over the batched simulator: ``B`` formations in one call.

:class:`FormationTorchRLEnv` (made by :func:`formation_marl.torchrl_env`) is a view of one
:class:`~formation_marl.simulator.FormationSimulator` (or, given a list of configs, of a
:class:`~formation_marl.simulator_group.SimulatorGroup`: a family of formations of one ``N``), with the keys and shapes of TorchRL's
``PettingZooWrapper(formation_marl.parallel_env(...), use_mask=False, return_state=True)``
and a leading batch dimension ``B = num_envs``, so a policy, loss or BenchMARL task written
for the wrapper runs unchanged, without the wrapper's per-agent Python loop. This module is
the only one that imports torchrl (the ``[torchrl]`` extra).

The native env's tensors are float32, and so are the parallel env's spaces, observations and
state (float64 simulation, float32 values handed out, as here), so the same float32 policy
runs on ``PettingZooWrapper(formation_marl.parallel_env(...))`` with no transform and sees
equal observations for equal seeds (``docs/clients.md``).

## Keys

The ``N`` agents form one group ``"agent"`` (the wrapper's group for ``agent_0 ..
agent_{N-1}``):

| key | shape | dtype | what |
|---|---|---|---|
| ``("agent", "observation")`` | ``(B, N, obs_dim)`` | float32 | the named layout of :mod:`formation_marl.observation` |
| ``("agent", "action")`` | ``(B, N, 2)`` | float32 | accelerations in the action frame, bounded by ``±max_acceleration`` (clipped) |
| ``("agent", "reward")`` | ``(B, N, 1)`` | float32 | each agent's reward |
| ``("agent", "done" / "terminated" / "truncated")`` | ``(B, N, 1)`` | bool | the environment's flags, per agent |
| ``"done"``, ``"terminated"``, ``"truncated"`` | ``(B, 1)`` | bool | the environment's flags |
| ``"state"`` | ``(B, 6N + 3)`` | float32 | the centralised state of :meth:`FormationSimulator.global_state` (``return_state``) |

``terminated`` is an agent out of bounds or a non-finite state, ``truncated`` the time limit
``max_steps``; they stay apart, so value targets bootstrap through truncation only. The
per-agent infos of ``PettingZooWrapper`` are left out (every error component is a function
of the state).

## Resets and seeds

The simulator runs without its own auto-reset; TorchRL resets what finished: ``reset()``
with a ``"_reset"`` mask ``(B, 1)`` (as collectors and ``rollout(break_when_any_done=False)``
pass) resets only those formations, the others keep their state. The first reset after
construction or :meth:`set_seed` reseeds the simulator's generator with the seed; every
later reset continues that stream, so a seed reproduces a whole run of starts.

The simulator computes in its configured dtype (float64 by default) on the CPU; tensors are
converted once per call, to ``device``.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence, Union

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from formation_marl.config import EnvConfig
from formation_marl.simulator import FormationSimulator
from formation_marl.simulator_group import SimulatorGroup

__all__ = ["FormationTorchRLEnv", "torchrl_env", "GROUP", "DONE_KEYS"]

GROUP = "agent"
DONE_KEYS = ("done", "terminated", "truncated")


class FormationTorchRLEnv(EnvBase):
    """``num_envs`` formation environments as one TorchRL env (see the module doc).

    Args:
        num_envs: ``B``, the batch size.
        config: an :class:`~formation_marl.config.EnvConfig`, or a list of them with the same
            number of agents (a family of formations: rows split over them as evenly as they divide, see
            :class:`~formation_marl.simulator_group.SimulatorGroup`).
        seed: seeds the first reset's starts (``None``: fresh entropy).
        device: where the tensors live.
        return_state: add the centralised ``"state"`` for critics.

    Attributes:
        simulator: the :class:`FormationSimulator` (or :class:`SimulatorGroup`) stepped by this env.
        group_map: ``{"agent": ["agent_0", ...]}``, as ``PettingZooWrapper`` names the group.
    """

    def __init__(
        self,
        num_envs: int,
        config: Union[EnvConfig, Sequence[EnvConfig]],
        seed: Optional[int] = None,
        device: Any = "cpu",
        return_state: bool = True,
    ):
        # The simulator validates num_envs and the configs with messages naming them.
        if isinstance(config, EnvConfig):
            simulator = FormationSimulator(num_envs, config, autoreset=False)
        elif isinstance(config, (list, tuple)):
            simulator = SimulatorGroup(num_envs, config, autoreset=False)
        else:
            raise TypeError(f"config must be an EnvConfig or a list of them, got {config!r}")
        super().__init__(batch_size=torch.Size([simulator.num_envs]), device=device)
        self.simulator = simulator
        self.return_state = bool(return_state)
        self.group_map = {GROUP: [f"agent_{index}" for index in range(simulator.num_agents)]}
        self._seed = seed
        self._seed_pending = True
        self._make_specs()

    def _make_specs(self) -> None:
        simulator = self.simulator
        batch = self.batch_size
        agents = (*batch, simulator.num_agents)
        limit = float(simulator.config.max_acceleration)
        observations = {"observation": Unbounded((*agents, simulator.layout.size), dtype=torch.float32)}
        observation_spec = Composite({GROUP: Composite(observations, shape=agents)}, shape=batch)
        if self.return_state:
            observation_spec["state"] = Unbounded((*batch, simulator.state_size), dtype=torch.float32)
        self.observation_spec = observation_spec
        action = Bounded(-limit, limit, (*agents, 2), dtype=torch.float32)
        self.action_spec = Composite({GROUP: Composite({"action": action}, shape=agents)}, shape=batch)
        reward = Unbounded((*agents, 1), dtype=torch.float32)
        self.reward_spec = Composite({GROUP: Composite({"reward": reward}, shape=agents)}, shape=batch)
        agent_flags = {flag: Categorical(2, (*agents, 1), dtype=torch.bool) for flag in DONE_KEYS}
        env_flags = {flag: Categorical(2, (*batch, 1), dtype=torch.bool) for flag in DONE_KEYS}
        self.done_spec = Composite({GROUP: Composite(agent_flags, shape=agents), **env_flags}, shape=batch)

    # ------------------------------------------------------------------ EnvBase
    def _set_seed(self, seed: Optional[int]) -> None:
        self._seed = seed
        self._seed_pending = True

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs: Any) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        if self._seed_pending:
            self.simulator.reset(seed=self._seed)
            self._seed_pending = False
        elif mask is None:
            self.simulator.reset()
        else:
            self.simulator.reset_envs(mask)
        flags = np.zeros(self.simulator.num_envs, dtype=bool)
        return self._output(flags, flags)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((GROUP, "action")).detach().to("cpu", torch.float64).numpy()
        _, rewards, terminated, truncated, _ = self.simulator.step_validated(self._finite(actions))
        output = self._output(terminated, truncated)
        reward = torch.as_tensor(rewards, dtype=torch.float32).unsqueeze(-1)
        output.set((GROUP, "reward"), reward.to(self.device))
        return output

    # ------------------------------------------------------------------ helpers
    def _reset_mask(self, tensordict: Optional[TensorDictBase]) -> Optional[np.ndarray]:
        """The formations to reset ``(B,)`` from ``"_reset"`` (or the group's), ``None`` for all."""
        if tensordict is None:
            return None
        mask = tensordict.get("_reset", None)
        if mask is None:
            mask = tensordict.get((GROUP, "_reset"), None)
            if mask is None:
                return None
            mask = mask.reshape(self.simulator.num_envs, -1).any(-1)
        return mask.reshape(-1).to("cpu").numpy().astype(bool)

    def _finite(self, actions: np.ndarray) -> np.ndarray:
        if not np.isfinite(actions).all():
            env, agent = (int(index) for index in np.argwhere(~np.isfinite(actions).all(-1))[0])
            raise ValueError(f"action for agent_{agent} (env {env}) must be finite, got {actions[env, agent].tolist()}")
        return actions

    def _output(self, terminated: np.ndarray, truncated: np.ndarray) -> TensorDict:
        simulator = self.simulator
        num_envs, num_agents = simulator.num_envs, simulator.num_agents
        terminated_tensor = torch.as_tensor(terminated, dtype=torch.bool).reshape(num_envs, 1)
        truncated_tensor = torch.as_tensor(truncated, dtype=torch.bool).reshape(num_envs, 1)
        flags = dict(zip(DONE_KEYS, (terminated_tensor | truncated_tensor, terminated_tensor, truncated_tensor)))
        group = {name: flag.unsqueeze(1).expand(num_envs, num_agents, 1) for name, flag in flags.items()}
        group["observation"] = torch.as_tensor(simulator.observations, dtype=torch.float32)
        values = {GROUP: TensorDict(group, batch_size=(num_envs, num_agents)), **flags}
        if self.return_state:
            values["state"] = torch.as_tensor(simulator.global_state(), dtype=torch.float32)
        return TensorDict(values, batch_size=self.batch_size).to(self.device)


def torchrl_env(num_envs: int, seed: Optional[int] = None, device: Any = "cpu", return_state: bool = True,
                **config: Any) -> FormationTorchRLEnv:
    """A TorchRL env of ``num_envs`` formations (see :class:`FormationTorchRLEnv`); keywords
    are :class:`~formation_marl.config.EnvConfig` fields."""
    return FormationTorchRLEnv(num_envs, EnvConfig.from_kwargs(config), seed=seed, device=device,
                               return_state=return_state)
