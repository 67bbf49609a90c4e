"""The RLlib environments of ``formation-marl train rllib``: views of the batched simulator
(or of the PettingZoo env) as RLlib ``MultiAgentEnv`` classes, created in every env runner
from the run config and the normaliser in RLlib's ``env_config``.

This module imports Ray; :mod:`train.rllib.trainer` imports it only when a run starts, so the rest
of the project runs without the ``[rllib]`` extra.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

import gymnasium
import numpy as np
import torch
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

from baselines.normaliser import ObservationNormaliser
from formation_marl import FormationSimulator, parallel_env
from train.common.config import parse_env_fields
from train.data.family import START_ROUNDS, reset_seed, scenario_starts
from train.rllib.config import OWNED_ENV_FIELDS, RLlibConfig

__all__ = ["ENV_NAME", "BatchedFormationEnv", "FormationPettingZooEnv", "make_pettingzoo_env", "make_env", "register"]

ENV_NAME = "formation_marl_rllib"


def _env_settings(env_config: Mapping[str, Any]) -> Tuple[RLlibConfig, ObservationNormaliser, int, int]:
    """The run config, normaliser and this env's (worker, vector) index from RLlib's env context."""
    config = RLlibConfig(**env_config["run"])
    normaliser = ObservationNormaliser.from_checkpoint(env_config["obs_mean"], env_config["obs_std"])
    worker = int(getattr(env_config, "worker_index", 0) or 0)
    vector = int(getattr(env_config, "vector_index", 0) or 0)
    return config, normaliser, worker, vector


class BatchedFormationEnv(MultiAgentEnv):
    """``batch_formations`` formations of the batched simulator as one multi-agent episode.

    Agent ``f{b}/agent_{i}`` is agent ``i`` of formation ``b``; a formation that ends early
    (an agent out of bounds) drops its agents and the others go on to the horizon, where
    every formation is truncated together. With ``agent_failures`` in ``env_fields`` a failed
    agent is terminated alone at its failure step (its last observation and reward reported)
    and leaves ``agents``; the others of its formation go on. Each reset takes the next training formation
    (family runs cycle through them) and the next start of this env's own seeded stream.
    """

    def __init__(self, env_config: Mapping[str, Any]):
        super().__init__()
        self.run_config, self.normaliser, worker, vector = _env_settings(env_config)
        self.scenarios = self.run_config.scenarios()
        self.slot = worker * self.run_config.num_envs_per_env_runner + vector
        self.episode = 0
        self.num_formations = self.run_config.batch_formations
        largest = max(scenario.formation.num_agents for scenario in self.scenarios)
        self.possible_agents = [f"f{b}/agent_{i}" for b in range(self.num_formations) for i in range(largest)]
        self._simulators: Dict[int, Any] = {}
        first = self._simulator(self._scenario_index())
        dimension = first.layout.size
        limit = first.config.max_acceleration_bound
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (dimension,), np.float32)
        action_space = gymnasium.spaces.Box(-limit, limit, (2,), np.float32)
        self.observation_spaces = dict.fromkeys(self.possible_agents, observation_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, action_space)
        self.agents = []

    def _scenario_index(self) -> int:
        return (self.slot + self.episode) % len(self.scenarios)

    def _simulator(self, index: int):
        if index not in self._simulators:
            scenario = self.scenarios[index]
            self._simulators[index] = FormationSimulator(
                self.num_formations, self.run_config.env_config(scenario), autoreset=False)
        return self._simulators[index]

    def _observations(self, observations: np.ndarray, agents: np.ndarray) -> Dict[str, np.ndarray]:
        """The normalised observations of the agents where ``agents`` ``(B, N)`` is true."""
        normalised = self.normaliser.apply(observations[agents]).astype(np.float32)
        return dict(zip(self._names[agents].tolist(), normalised))

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        index = self._scenario_index()
        scenario = self.scenarios[index]
        self.simulator = self._simulator(index)
        stream = START_ROUNDS["rllib_training"] * (1 + self.slot) + self.episode
        starts = scenario_starts(scenario, self.simulator.config, self.run_config.seed, self.num_formations, stream)
        reset_options = None if starts is None else {"positions": starts[0], "velocities": starts[1]}
        observations, _ = self.simulator.reset(seed=reset_seed(scenario, self.run_config.seed, stream),
                                               options=reset_options)
        self.episode += 1
        count = scenario.formation.num_agents
        self._names = np.array([[f"f{b}/agent_{i}" for i in range(count)] for b in range(self.num_formations)])
        self._index = {name: divmod(k, count) for k, name in enumerate(self._names.reshape(-1).tolist())}
        self.active = np.ones(self._names.shape, dtype=bool)
        self.agents = self._names.reshape(-1).tolist()
        return self._observations(observations, self.active), {}

    def step(self, action_dict: Mapping[str, Any]):
        actions = np.zeros((self.num_formations, self._names.shape[1], 2), dtype=self.simulator.dtype)
        for name, action in action_dict.items():
            formation, agent = self._index[name]
            actions[formation, agent] = action
        observations, rewards, terminated, truncated, infos = self.simulator.step(actions)
        reporting = self.active.copy()
        failed = infos["failed"] & reporting if "failed" in infos else np.zeros_like(reporting)
        agent_terminated = (terminated[:, None] | failed)[reporting]
        agent_truncated = (truncated[:, None] & ~terminated[:, None] & ~failed)[reporting]
        self.active &= ~failed & ~(terminated | truncated)[:, None]
        names = self._names[reporting].tolist()
        terminateds = dict(zip(names, agent_terminated.tolist()))
        truncateds = dict(zip(names, agent_truncated.tolist()))
        ended_by_time = bool((truncated & reporting.any(axis=1)).any())
        terminateds["__all__"] = not self.active.any() and not ended_by_time
        truncateds["__all__"] = not self.active.any() and ended_by_time
        self.agents = self._names[self.active].tolist()
        return (self._observations(observations, reporting), dict(zip(names, rewards[reporting].tolist())),
                terminateds, truncateds, {})


class FormationPettingZooEnv(ParallelPettingZooEnv):
    """``formation_marl.parallel_env`` through RLlib's ``ParallelPettingZooEnv``, with two fixes.

    The stock wrapper resets the PettingZoo env without a seed while it is built, so the
    env's generator starts from fresh OS entropy and a later reset without a seed is not
    reproducible; here that first reset is seeded (``seed``). Its ``render()`` passes
    ``render_mode`` to ``ParallelEnv.render()``, which takes no argument; here it calls
    ``render()`` as PettingZoo defines it. Observations are normalised when a normaliser is given.
    """

    def __init__(self, env: Any, seed: Optional[int] = None, normaliser: Optional[ObservationNormaliser] = None):
        super().__init__(env)
        self.par_env.reset(seed=seed)
        self.normaliser = normaliser
        if normaliser is not None:
            space = gymnasium.spaces.Box(-np.inf, np.inf, env.observation_space(env.possible_agents[0]).shape,
                                         np.float32)
            self.observation_space = gymnasium.spaces.Dict(dict.fromkeys(self.possible_agents, space))
            self.observation_spaces = dict.fromkeys(self.possible_agents, space)

    def _normalise(self, observations: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        if self.normaliser is None:
            return observations
        return {agent: self.normaliser.apply(value).astype(np.float32) for agent, value in observations.items()}

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        observations, infos = super().reset(seed=seed, options=options)
        return self._normalise(observations), infos

    def step(self, action_dict):
        observations, rewards, terminateds, truncateds, infos = super().step(action_dict)
        return self._normalise(observations), rewards, terminateds, truncateds, infos

    def render(self):
        return self.par_env.render()

def make_pettingzoo_env(env_config: Mapping[str, Any]) -> FormationPettingZooEnv:
    """The ``pettingzoo`` env kind of the run config in ``env_config``."""
    run_config, normaliser, worker, vector = _env_settings(env_config)
    scenario = run_config.scenarios()[0]
    env_kwargs = {"formation": scenario.formation, "target": scenario.target, "max_steps": run_config.horizon,
                  "initial_speed": scenario.initial_speed,
                  **parse_env_fields(run_config.env_fields, OWNED_ENV_FIELDS)}
    # A distinct, reproducible simulator stream for each env of each runner.
    seed = reset_seed(scenario, run_config.seed, START_ROUNDS["rllib_training"] * (1 + worker * 1_000 + vector))
    return FormationPettingZooEnv(parallel_env(**env_kwargs), seed=seed, normaliser=normaliser)


def make_env(env_config: Mapping[str, Any]) -> MultiAgentEnv:
    """RLlib's env creator: the ``env`` kind of the run config in ``env_config["run"]``."""
    # The env runner's forward passes are small: torch's thread pool only spins against the
    # other processes on the same cores (measured 10x slower sampling on a loaded 2-core machine).
    torch.set_num_threads(1)
    if env_config["run"].get("env", "batched") == "pettingzoo":
        return make_pettingzoo_env(env_config)
    return BatchedFormationEnv(env_config)


def register() -> None:
    """Register :func:`make_env` under :data:`ENV_NAME` with Ray Tune."""
    register_env(ENV_NAME, make_env)
