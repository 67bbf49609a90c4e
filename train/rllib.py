"""``formation-marl train rllib``: PPO with one shared policy on Ray RLlib, locally or on a Ray cluster.

    formation-marl train rllib --task paper-1-v0 --iterations 20 --num-env-runners 2 --seed 0 --out runs/rllib-paper-1
    formation-marl train rllib --family small --iterations 50 --num-env-runners 8 --seed 0 --out runs/rllib-small \\
        --address 10.0.0.1:6379
    formation-marl train rllib --resume runs/rllib-paper-1

RLlib's current API stack: an ``RLModule`` trained by a ``Learner`` in this process, and
``R`` env-runner processes (actors) that sample episodes. Every agent maps to one policy,
``shared``, so the learned network is one MLP ``observation -> Frenet-frame acceleration``,
as the other trainers learn. The environment is one of:

* ``batched`` (default): :class:`BatchedFormationEnv`, a ``MultiAgentEnv`` over the batched
  simulator, ``batch_formations`` formations of ``N`` agents stepped as one array (agent
  ids ``f{b}/agent_{i}``);
* ``pettingzoo``: :func:`formation_marl.parallel_env` through RLlib's ``ParallelPettingZooEnv``,
  as :class:`FormationPettingZooEnv`, which seeds the construction-time reset and renders
  with PettingZoo's signature.

Observations reach the network normalised by a fixed mean and standard deviation measured
from expert rollouts on the training formations before training (seeded by the run's seed,
never from the evaluation suite's starts); the statistics are saved with every checkpoint.
The policy acts deterministically (the Gaussian's mean) when exported or evaluated.

The output folder ``--out DIR`` holds:

| file | what |
|---|---|
| ``config.json`` | the run's :class:`RLlibConfig` and the normaliser |
| ``checkpoint/`` | RLlib's checkpoint (``Algorithm.save_to_path``), replaced atomically every ``checkpoint_every`` iterations, with ``formation_marl_policy.json`` (normaliser, spaces) inside |
| ``policy.pt`` | the policy in the :mod:`baselines.checkpoints` MLP format (read by ``formation-marl eval --policy DIR`` without Ray) |
| ``snapshots/step_K.pt`` | the policy after ``K`` sampled agent-steps, for learning curves (``snapshots.json`` lists step and wall clock) |
| ``progress.csv`` | one row per iteration: agent-steps sampled (each also trained on), the mean episode return (summed over the episode's agents), seconds (whole iteration, sampling, learner update), healthy and restarted env runners |
| ``env_runner_pids.json`` | the process id of each env runner (refreshed every iteration) |

Faults: a lost env runner is restarted (``restart_failed_env_runners``) and the run goes on;
a run killed whole continues from its last checkpoint with ``--resume DIR``. Exit codes: 0
on success, 2 for a usage error (bad flag or value, unknown task or family, unreachable
cluster address, an existing output, Ray not installed).

Ray is imported only inside this module's functions, so the rest of the project runs without it.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from baselines.checkpoints import RLLIB_POLICY_METADATA, TRAINING_CHECKPOINT, build_mlp, save_mlp_checkpoint
from formation_marl.io import atomic_write_text
from formation_marl.validation import is_integer, is_real_number
from train.config_files import read_config_file
from train.family import (
    FAMILIES,
    TRAINING_TARGETS,
    TrainingScenario,
    family_scenarios,
    reset_seed,
    scenario_starts,
    task_scenario,
)

__all__ = [
    "RLlibConfig",
    "RLlibUsageError",
    "BatchedFormationEnv",
    "FormationPettingZooEnv",
    "ENV_KINDS",
    "CONFIG_FILE",
    "CHECKPOINT_FOLDER",
    "PROGRESS_FILE",
    "POLICY_METADATA_FILE",
    "POLICY_ID",
    "run_rllib",
    "train_rllib",
    "export_policy",
    "measure_normalizer",
]

ENV_KINDS = ("batched", "pettingzoo")
ENV_NAME = "formation_marl_rllib"
POLICY_ID = "shared"
CONFIG_FILE = "config.json"
CHECKPOINT_FOLDER = "checkpoint"
PROGRESS_FILE = "progress.csv"
PIDS_FILE = "env_runner_pids.json"
SNAPSHOT_FOLDER = "snapshots"
SNAPSHOT_INDEX = "snapshots.json"
# Written into RLlib's checkpoint folder, so that the checkpoint alone can be evaluated.
POLICY_METADATA_FILE = RLLIB_POLICY_METADATA
PROGRESS_FIELDS = (
    "iteration", "agent_steps_sampled", "episode_return_mean", "iteration_seconds", "sample_seconds",
    "learn_seconds", "total_seconds", "healthy_env_runners", "env_runner_restarts",
)
# Start streams of this trainer: the round indices of train.family.reset_seed, far above the
# ones DAgger uses, and one for the normaliser's expert rollouts.
NORMALIZER_ROUND = 900_000
TRAINING_ROUND_BASE = 1_000_000
# An unreachable cluster address is refused after this long instead of Ray's minute of retries.
ADDRESS_TIMEOUT_S = 3.0
RAY_MISSING_MESSAGE = (
    "Ray RLlib is not installed; install the extra in a venv of its own: "
    "pip install torch==2.13.0 && pip install -e '.[rllib]'"
)


class RLlibUsageError(ValueError):
    """A configuration value, file or address that cannot start a run; the message says why."""


@dataclass
class RLlibConfig:
    """One RLlib PPO run. Every field can be set in a ``--config`` JSON file; the main ones have flags."""

    task: Optional[str] = None
    """A paper task of the suite (``paper-1-v0`` or ``paper-1``): its formation, target and control period."""
    family: Optional[str] = None
    """A training family of train/family.py (``general``, ``small``) instead of a task."""
    family_formations: int = 32
    """How many formations of the family the env runners cycle through."""
    iterations: int = 10
    """PPO iterations (one sampled batch and its update each)."""
    num_env_runners: int = 2
    """Env-runner processes that sample episodes (>= 1)."""
    num_envs_per_env_runner: int = 1
    """Environments each env runner steps together."""
    env: str = "batched"
    """``batched`` (the simulator's arrays as one MultiAgentEnv) or ``pettingzoo`` (ParallelPettingZooEnv)."""
    batch_formations: int = 8
    """Formations in one ``batched`` environment."""
    horizon: int = 200
    """Training episodes are truncated after this many control steps (bootstrapped, not terminal)."""
    seed: int = 0
    """Seeds the network, the sampling and the training starts."""
    hidden_sizes: List[int] = field(default_factory=lambda: [64, 64])
    """Hidden layer widths of the policy (and of the separate value network)."""
    activation: str = "tanh"
    """``tanh`` or ``relu``."""
    lr: float = 3e-4
    """Adam learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    train_batch_size: int = 4000
    """Agent-steps sampled per iteration."""
    minibatch_size: int = 500
    """Agent-steps per gradient step."""
    num_epochs: int = 5
    """Passes over each batch."""
    clip_param: float = 0.2
    """PPO's ratio clip."""
    entropy_coeff: float = 0.0
    """Entropy bonus weight."""
    vf_clip_param: float = 100.0
    """Value-loss clip (rewards are sums of squared errors, so the returns are large)."""
    checkpoint_every: int = 1
    """Save RLlib's checkpoint, policy.pt and a snapshot every this many iterations (and after the last)."""
    normalizer_episodes: int = 8
    """Expert episodes per training formation (at most 8 formations) that measure the observation normaliser."""

    def validate(self) -> RLlibConfig:
        """Check every field; raises :class:`RLlibUsageError` naming the field and value."""
        if (self.task is None) == (self.family is None):
            raise RLlibUsageError("give exactly one of task and family")
        if self.family is not None and self.family not in FAMILIES:
            raise RLlibUsageError(f"unknown training family {self.family!r}; known families: {', '.join(FAMILIES)}")
        if self.task is not None:
            try:
                training_task_scenario(self.task)
            except ValueError as error:
                raise RLlibUsageError(str(error)) from None
        if self.env not in ENV_KINDS:
            raise RLlibUsageError(f"env must be one of {list(ENV_KINDS)}, got {self.env!r}")
        if self.env == "pettingzoo" and self.family is not None:
            raise RLlibUsageError("a family changes the number of agents between episodes: use env 'batched' with family")
        for name in ("family_formations", "iterations", "num_env_runners", "num_envs_per_env_runner", "batch_formations",
                     "horizon", "train_batch_size", "minibatch_size", "num_epochs", "checkpoint_every",
                     "normalizer_episodes"):
            value = getattr(self, name)
            if not is_integer(value) or value < 1:
                raise RLlibUsageError(f"{name} must be an integer >= 1, got {value!r}")
        if not is_integer(self.seed) or self.seed < 0:
            raise RLlibUsageError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.minibatch_size > self.train_batch_size:
            raise RLlibUsageError(
                f"minibatch_size ({self.minibatch_size}) must not exceed train_batch_size ({self.train_batch_size})")
        if (not isinstance(self.hidden_sizes, list) or not self.hidden_sizes
                or not all(is_integer(size) and size >= 1 for size in self.hidden_sizes)):
            raise RLlibUsageError(f"hidden_sizes must be a non-empty list of integers >= 1, got {self.hidden_sizes!r}")
        if self.activation not in ("tanh", "relu"):
            raise RLlibUsageError(f"activation must be 'tanh' or 'relu', got {self.activation!r}")
        for name in ("lr", "gamma", "gae_lambda", "clip_param", "entropy_coeff", "vf_clip_param"):
            value = getattr(self, name)
            if not is_real_number(value) or not math.isfinite(value) or value < 0:
                raise RLlibUsageError(f"{name} must be a finite number >= 0, got {value!r}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise RLlibUsageError(f"gamma must be in (0, 1] and gae_lambda in [0, 1], got {self.gamma!r}, {self.gae_lambda!r}")
        return self

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    def scenarios(self) -> List[TrainingScenario]:
        """The training formations: the task's one, or the first ``family_formations`` of the family."""
        if self.task is not None:
            return [training_task_scenario(self.task)]
        return family_scenarios(self.family, self.family_formations)

    @property
    def name(self) -> str:
        return self.task if self.task is not None else f"family-{self.family}"


def training_task_scenario(task: str) -> TrainingScenario:
    """The formation, target and control period of a suite task id, with the trainer's own starts.

    ``paper-K-v0`` (or ``paper-K``) is paper example K; ``paper-K-TARGET-v0`` (the suite's
    moving-target tasks, e.g. ``paper-1-figure-eight-v0``) is paper formation K with that
    target. The suite's random and scale tasks are refused: their formations belong to the
    evaluation, so a family is the training counterpart.
    """
    try:
        return task_scenario(task)
    except ValueError as error:
        base = task[:-3] if task.endswith("-v0") else task
        for target in TRAINING_TARGETS:
            formation_name = base[: -len(target) - 1]
            if base.endswith("-" + target) and formation_name:
                try:
                    paper = task_scenario(formation_name)
                except ValueError:
                    break
                return TrainingScenario(base, paper.formation, target, seed_key=(1, TRAINING_TARGETS.index(target)))
        raise ValueError(f"{error}; also paper-K-TARGET-v0 with TARGET one of {', '.join(TRAINING_TARGETS)} "
                         "(the suite's random-* and scale-* formations are held out: train on --family)") from None


def load_config_file(path: str) -> Dict[str, Any]:
    """The fields of a JSON config file; unknown fields are refused."""
    return read_config_file(path, RLlibConfig, RLlibUsageError)


# ---------------------------------------------------------------------------- normaliser
def measure_normalizer(config: RLlibConfig) -> Tuple[List[float], List[float]]:
    """Mean and standard deviation ``(obs_dim,)`` of the observations along expert episodes of
    the training formations (at most 8 of them), from the trainer's own start stream."""
    from baselines import LimitCycleExpert
    from formation_marl import FormationSimulator

    total = None
    total_square = None
    count = 0
    for scenario in config.scenarios()[:8]:
        env_config = scenario.env_config(config.horizon)
        simulator = FormationSimulator(config.normalizer_episodes, env_config, autoreset=False)
        starts = scenario_starts(scenario, env_config, config.seed, config.normalizer_episodes, NORMALIZER_ROUND)
        options = None if starts is None else {"positions": starts[0], "velocities": starts[1]}
        observations, _ = simulator.reset(seed=reset_seed(scenario, config.seed, NORMALIZER_ROUND), options=options)
        expert = LimitCycleExpert(simulator)
        for _ in range(config.horizon):
            rows = observations.reshape(-1, observations.shape[-1])
            total = rows.sum(axis=0) if total is None else total + rows.sum(axis=0)
            square = (rows * rows).sum(axis=0)
            total_square = square if total_square is None else total_square + square
            count += rows.shape[0]
            observations, _, terminated, truncated, _ = simulator.step(expert.act(observations))
            if np.all(terminated | truncated):
                break
    mean = total / count
    std = np.sqrt(np.maximum(total_square / count - mean * mean, 0.0))
    # A feature constant along expert episodes (std 0) still varies under a learning policy.
    std = np.where(std < 1e-6, 1.0, std)
    return mean.tolist(), std.tolist()


# ---------------------------------------------------------------------------- environments
def _env_settings(env_config: Mapping[str, Any]) -> Tuple[RLlibConfig, np.ndarray, np.ndarray, int, int]:
    """The run config, normaliser and this env's (worker, vector) index from RLlib's env context."""
    config = RLlibConfig(**env_config["run"])
    mean = np.asarray(env_config["obs_mean"], dtype=np.float64)
    std = np.asarray(env_config["obs_std"], dtype=np.float64)
    worker = int(getattr(env_config, "worker_index", 0) or 0)
    vector = int(getattr(env_config, "vector_index", 0) or 0)
    return config, mean, std, worker, vector


def _make_multi_agent_env_class():
    """The environment classes, defined once Ray is importable (they subclass RLlib's)."""
    import gymnasium
    from ray.rllib.env.multi_agent_env import MultiAgentEnv
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from formation_marl import FormationSimulator, parallel_env

    class _BatchedFormationEnv(MultiAgentEnv):
        """``batch_formations`` formations of the batched simulator as one multi-agent episode.

        Agent ``f{b}/agent_{i}`` is agent ``i`` of formation ``b``; a formation that ends early
        (an agent out of bounds) drops its agents and the others go on to the horizon, where
        every formation is truncated together. Each reset takes the next training formation
        (family runs cycle through them) and the next start of this env's own seeded stream.
        """

        def __init__(self, env_config: Mapping[str, Any]):
            super().__init__()
            self.run_config, self.obs_mean, self.obs_std, worker, vector = _env_settings(env_config)
            self.scenarios = self.run_config.scenarios()
            self.slot = worker * self.run_config.num_envs_per_env_runner + vector
            self.episode = 0
            self.num_formations = self.run_config.batch_formations
            largest = max(scenario.formation.num_agents for scenario in self.scenarios)
            self.possible_agents = [f"f{b}/agent_{i}" for b in range(self.num_formations) for i in range(largest)]
            self._simulators: Dict[int, Any] = {}
            first = self._simulator(self._scenario_index())
            dimension = first.layout.size
            limit = first.config.max_acceleration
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
                    self.num_formations, scenario.env_config(self.run_config.horizon), autoreset=False)
            return self._simulators[index]

        def _observations(self, observations: np.ndarray, formations: np.ndarray) -> Dict[str, np.ndarray]:
            normalised = ((observations[formations] - self.obs_mean) / self.obs_std).astype(np.float32)
            names = self._names[formations].reshape(-1)
            return dict(zip(names.tolist(), normalised.reshape(-1, normalised.shape[-1])))

        def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
            index = self._scenario_index()
            scenario = self.scenarios[index]
            self.simulator = self._simulator(index)
            stream = TRAINING_ROUND_BASE * (1 + self.slot) + self.episode
            starts = scenario_starts(scenario, self.simulator.config, self.run_config.seed, self.num_formations, stream)
            reset_options = None if starts is None else {"positions": starts[0], "velocities": starts[1]}
            observations, _ = self.simulator.reset(seed=reset_seed(scenario, self.run_config.seed, stream),
                                                   options=reset_options)
            self.episode += 1
            count = scenario.formation.num_agents
            self._names = np.array([[f"f{b}/agent_{i}" for i in range(count)] for b in range(self.num_formations)])
            self._index = {name: divmod(k, count) for k, name in enumerate(self._names.reshape(-1).tolist())}
            self.active = np.ones(self.num_formations, dtype=bool)
            self.agents = self._names.reshape(-1).tolist()
            return self._observations(observations, self.active), {}

        def step(self, action_dict: Mapping[str, Any]):
            actions = np.zeros((self.num_formations, self._names.shape[1], 2), dtype=self.simulator.dtype)
            for name, action in action_dict.items():
                formation, agent = self._index[name]
                actions[formation, agent] = action
            observations, rewards, terminated, truncated, _ = self.simulator.step(actions)
            reporting = self.active.copy()
            ended = reporting & (terminated | truncated)
            names = self._names[reporting].reshape(-1).tolist()
            reward_rows = rewards[reporting].reshape(-1).tolist()
            terminated_rows = np.repeat(terminated[reporting], self._names.shape[1]).tolist()
            truncated_rows = np.repeat(truncated[reporting] & ~terminated[reporting], self._names.shape[1]).tolist()
            self.active &= ~ended
            terminateds = dict(zip(names, terminated_rows))
            truncateds = dict(zip(names, truncated_rows))
            terminateds["__all__"] = not self.active.any() and not truncated[reporting].any()
            truncateds["__all__"] = not self.active.any() and bool(truncated[reporting].any())
            self.agents = self._names[self.active].reshape(-1).tolist()
            return (self._observations(observations, reporting), dict(zip(names, reward_rows)),
                    terminateds, truncateds, {})

    class _FormationPettingZooEnv(ParallelPettingZooEnv):
        """``formation_marl.parallel_env`` through RLlib's ``ParallelPettingZooEnv``, with two fixes.

        The stock wrapper resets the PettingZoo env without a seed while it is built, so the
        env's generator starts from fresh OS entropy and a later reset without a seed is not
        reproducible; here that first reset is seeded (``seed``). Its ``render()`` passes
        ``render_mode`` to ``ParallelEnv.render()``, which takes no argument; here it calls
        ``render()`` as PettingZoo defines it. Observations are normalised when a normaliser is given.
        """

        def __init__(self, env: Any, seed: Optional[int] = None,
                     obs_mean: Optional[np.ndarray] = None, obs_std: Optional[np.ndarray] = None):
            super().__init__(env)
            self.par_env.reset(seed=seed)
            self.obs_mean = obs_mean
            self.obs_std = obs_std
            if obs_mean is not None:
                space = gymnasium.spaces.Box(-np.inf, np.inf, env.observation_space(env.possible_agents[0]).shape,
                                             np.float32)
                self.observation_space = gymnasium.spaces.Dict(dict.fromkeys(self.possible_agents, space))
                self.observation_spaces = dict.fromkeys(self.possible_agents, space)

        def _normalise(self, observations: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
            if self.obs_mean is None:
                return observations
            return {agent: ((value - self.obs_mean) / self.obs_std).astype(np.float32)
                    for agent, value in observations.items()}

        def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
            observations, infos = super().reset(seed=seed, options=options)
            return self._normalise(observations), infos

        def step(self, action_dict):
            observations, rewards, terminateds, truncateds, infos = super().step(action_dict)
            return self._normalise(observations), rewards, terminateds, truncateds, infos

        def render(self):
            return self.par_env.render()

    def make_pettingzoo_env(env_config: Mapping[str, Any]):
        run_config, mean, std, worker, vector = _env_settings(env_config)
        scenario = run_config.scenarios()[0]
        env_kwargs = {"formation": scenario.formation, "target": scenario.target, "max_steps": run_config.horizon,
                      "initial_speed": scenario.initial_speed}
        # A distinct, reproducible simulator stream for each env of each runner.
        seed = reset_seed(scenario, run_config.seed, TRAINING_ROUND_BASE * (1 + worker * 1_000 + vector))
        return _FormationPettingZooEnv(parallel_env(**env_kwargs), seed=seed, obs_mean=mean, obs_std=std)

    return _BatchedFormationEnv, _FormationPettingZooEnv, make_pettingzoo_env


def _env_classes():
    global BatchedFormationEnv, FormationPettingZooEnv, _make_pettingzoo_env
    if BatchedFormationEnv is None:
        BatchedFormationEnv, FormationPettingZooEnv, _make_pettingzoo_env = _make_multi_agent_env_class()
    return BatchedFormationEnv, FormationPettingZooEnv, _make_pettingzoo_env


# Filled in by _env_classes() once Ray is imported (they subclass RLlib classes).
BatchedFormationEnv: Any = None
FormationPettingZooEnv: Any = None
_make_pettingzoo_env: Any = None


def make_env(env_config: Mapping[str, Any]):
    """RLlib's env creator: the ``env`` kind of the run config in ``env_config["run"]``."""
    import torch

    # The env runner's forward passes are small: torch's thread pool only spins against the
    # other processes on the same cores (measured 10x slower sampling on a loaded 2-core machine).
    torch.set_num_threads(1)
    batched, _, make_pettingzoo = _env_classes()
    if env_config["run"].get("env", "batched") == "pettingzoo":
        return make_pettingzoo(env_config)
    return batched(env_config)


# ---------------------------------------------------------------------------- RLlib config
def _register_env() -> None:
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)


def _map_to_shared_policy(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    return POLICY_ID


def build_algorithm_config(config: RLlibConfig, obs_mean: Sequence[float], obs_std: Sequence[float]):
    """RLlib's ``PPOConfig`` for this run (new API stack, one shared module)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    env_config = {"run": config.to_dict(), "obs_mean": list(obs_mean), "obs_std": list(obs_std)}
    model_config = {"fcnet_hiddens": list(config.hidden_sizes), "fcnet_activation": config.activation,
                    "head_fcnet_hiddens": [], "vf_share_layers": False}
    return (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        # Actions are accelerations clipped by the env itself (a documented clip); RLlib's own
        # squashing would make the exported network's output differ from the env's input.
        .environment(ENV_NAME, env_config=env_config, normalize_actions=False, clip_actions=False)
        .framework("torch")
        .env_runners(num_env_runners=config.num_env_runners, num_envs_per_env_runner=config.num_envs_per_env_runner,
                     num_cpus_per_env_runner=1, rollout_fragment_length="auto")
        .learners(num_learners=0)
        # Batches and minibatches in agent-steps, as the SB3 trainer counts them.
        .multi_agent(policies={POLICY_ID}, policy_mapping_fn=_map_to_shared_policy, count_steps_by="agent_steps")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY_ID: RLModuleSpec(model_config=model_config)}))
        .training(lr=config.lr, gamma=config.gamma, lambda_=config.gae_lambda,
                  train_batch_size_per_learner=config.train_batch_size, minibatch_size=config.minibatch_size,
                  num_epochs=config.num_epochs, clip_param=config.clip_param, entropy_coeff=config.entropy_coeff,
                  vf_clip_param=config.vf_clip_param)
        .fault_tolerance(restart_failed_env_runners=True, max_num_env_runner_restarts=100,
                         delay_between_env_runner_restarts_s=1.0)
        .debugging(seed=config.seed, log_level="ERROR")
        .reporting(metrics_num_episodes_for_smoothing=20)
    )


# ---------------------------------------------------------------------------- export
def _module_linears(module: Any) -> List[Any]:
    """The policy's ``torch.nn.Linear`` layers in order: actor encoder, then the action head."""
    import torch

    encoder = getattr(module.encoder, "actor_encoder", module.encoder)
    layers = [layer for layer in encoder.modules() if isinstance(layer, torch.nn.Linear)]
    layers += [layer for layer in module.pi.modules() if isinstance(layer, torch.nn.Linear)]
    return layers


def module_to_mlp(module: Any, obs_dim: int, hidden_sizes: Sequence[int], activation: str) -> Any:
    """The deterministic policy of an RLlib PPO torch module as a :func:`baselines.checkpoints.build_mlp`
    network: the actor's layers and the mean half of the Gaussian head.

    Raises:
        RuntimeError: the module's layers do not match ``hidden_sizes``, or the copy does not
            reproduce the module's action mean.
    """
    import torch

    network = build_mlp(obs_dim, hidden_sizes, activation)
    targets = [layer for layer in network if isinstance(layer, torch.nn.Linear)]
    sources = _module_linears(module)
    if len(sources) != len(targets):
        raise RuntimeError(f"the RLlib module has {len(sources)} linear layers, the MLP {len(targets)}")
    with torch.no_grad():
        for source, target in zip(sources[:-1], targets[:-1]):
            target.weight.copy_(source.weight)
            target.bias.copy_(source.bias)
        # The head's output is (mean, log_std) of a diagonal Gaussian: the first two rows are the mean.
        targets[-1].weight.copy_(sources[-1].weight[:2])
        targets[-1].bias.copy_(sources[-1].bias[:2])
        probe = torch.randn(64, obs_dim, generator=torch.Generator().manual_seed(0))
        expected = module.forward_inference({"obs": probe})["action_dist_inputs"][:, :2]
        error = float((network(probe) - expected).abs().max())
    if error > 1e-5:
        raise RuntimeError(f"the exported MLP differs from the RLlib module's action mean by {error:.3g}")
    return network


def export_policy(module: Any, path: str, run: Mapping[str, Any], extra: Optional[Dict[str, Any]] = None) -> str:
    """Write the RLlib module's deterministic policy as a ``.pt`` MLP checkpoint (normaliser included)."""
    config = RLlibConfig(**run["config"])
    obs_dim = len(run["obs_mean"])
    network = module_to_mlp(module, obs_dim, config.hidden_sizes, config.activation)
    import formation_marl

    metadata = {"trainer": "rllib-ppo", "config": config.to_dict(), "task_or_family": config.name,
                "package_version": getattr(formation_marl, "__version__", "0.1.0")}
    metadata.update(extra or {})
    save_mlp_checkpoint(path, network, obs_dim, config.hidden_sizes, config.activation,
                        obs_mean=np.asarray(run["obs_mean"]), obs_std=np.asarray(run["obs_std"]), extra=metadata)
    return path


def load_rllib_module(checkpoint: str):
    """The shared policy's RLModule from an RLlib algorithm checkpoint folder (no Ray cluster needed)."""
    from ray.rllib.core.rl_module.rl_module import RLModule

    folder = os.path.join(checkpoint, "learner_group", "learner", "rl_module", POLICY_ID)
    return RLModule.from_checkpoint(folder)


# ---------------------------------------------------------------------------- run folder
def _write_json(path: str, value: Any) -> None:
    atomic_write_text(path, json.dumps(value, indent=2) + "\n")


def _append_progress(out: str, row: Mapping[str, Any]) -> None:
    path = os.path.join(out, PROGRESS_FILE)
    new = not os.path.exists(path)
    with open(path, "a", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=PROGRESS_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow({name: row.get(name, "") for name in PROGRESS_FIELDS})


def _progress_rows(out: str) -> List[Dict[str, str]]:
    path = os.path.join(out, PROGRESS_FILE)
    if not os.path.exists(path):
        return []
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def _truncate_progress(out: str, iteration: int) -> None:
    """Drop rows after ``iteration`` (iterations a killed run did after its last checkpoint)."""
    rows = [row for row in _progress_rows(out) if int(row["iteration"]) <= iteration]
    text = ",".join(PROGRESS_FIELDS) + "\n" + "".join(",".join(row.get(name) or "" for name in PROGRESS_FIELDS) + "\n" for row in rows)
    atomic_write_text(os.path.join(out, PROGRESS_FILE), text)


def latest_checkpoint(out: str) -> Optional[str]:
    """The run's RLlib checkpoint, or the previous one when a run was killed while replacing it."""
    for name in (CHECKPOINT_FOLDER, CHECKPOINT_FOLDER + ".previous"):
        path = os.path.join(out, name)
        if os.path.isfile(os.path.join(path, POLICY_METADATA_FILE)):
            return path
    return None


def _save_checkpoint(algorithm: Any, out: str, run: Mapping[str, Any], state: Mapping[str, Any]) -> str:
    """RLlib's checkpoint into ``out/checkpoint``, replaced so that a kill leaves the old or the new one."""
    final = os.path.join(out, CHECKPOINT_FOLDER)
    fresh = final + ".partial"
    previous = final + ".previous"
    shutil.rmtree(fresh, ignore_errors=True)
    algorithm.save_to_path(os.path.abspath(fresh))
    _write_json(os.path.join(fresh, POLICY_METADATA_FILE), {**run, **state, "policy_id": POLICY_ID})
    shutil.rmtree(previous, ignore_errors=True)
    if os.path.exists(final):
        os.replace(final, previous)
    os.replace(fresh, final)
    shutil.rmtree(previous, ignore_errors=True)
    return final


def _env_runner_pids(algorithm: Any) -> Dict[str, int]:
    try:
        results = algorithm.env_runner_group.foreach_env_runner(
            lambda runner: (runner.worker_index, os.getpid()), local_env_runner=False)
    except Exception:  # an env runner lost at this moment: the next iteration refreshes the list
        return {}
    return {str(index): int(pid) for index, pid in results}


def _metric(result: Mapping[str, Any], *path: str, default: Any = "") -> Any:
    value: Any = result
    for key in path:
        if not isinstance(value, Mapping) or key not in value:
            return default
        value = value[key]
    return value


# ---------------------------------------------------------------------------- cluster
def check_address(address: str, timeout: float = ADDRESS_TIMEOUT_S) -> None:
    """Refuse an address whose Ray head does not answer within ``timeout`` seconds.

    ``auto`` (a cluster started on this machine) is left to Ray; ``HOST:PORT`` and
    ``ray://HOST:PORT`` are probed with one TCP connection, because Ray itself retries an
    unreachable head for about a minute.
    """
    if address == "auto":
        return
    text = address[len("ray://"):] if address.startswith("ray://") else address
    host, separator, port_text = text.rpartition(":")
    if not separator or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise RLlibUsageError(f"--address must be HOST:PORT, ray://HOST:PORT or auto, got {address!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port_text)), timeout=timeout):
            pass
    except OSError as error:
        raise RLlibUsageError(
            f"no Ray cluster answers at {address} within {timeout:g} s ({error.strerror or error}); "
            "start one with `ray start --head` there, or leave --address out to run on this machine"
        ) from None


def _init_ray(address: Optional[str], num_env_runners: int) -> None:
    import ray

    if ray.is_initialized():
        return
    if address is None:
        # Logical CPUs, one per env runner and one for this process, even on a smaller machine:
        # the processes share the cores, they never wait for a free one.
        # "local": a private instance, even where `ray start` runs a cluster on this machine
        # (a bare ray.init() would join that one).
        ray.init(address="local", num_cpus=num_env_runners + 1, include_dashboard=False, logging_level="ERROR",
                 log_to_driver=False, configure_logging=True)
        return
    try:
        ray.init(address=address, logging_level="ERROR", log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONWARNINGS": "ignore::DeprecationWarning"}})
    except (ConnectionError, RuntimeError, ValueError) as error:
        raise RLlibUsageError(f"cannot join the Ray cluster at {address}: {error}") from None


# ---------------------------------------------------------------------------- training
def train_rllib(config: RLlibConfig, out: str, address: Optional[str] = None, resume: bool = False,
                log=print) -> str:
    """Train (or continue) the run in ``out``; returns the path of ``policy.pt``."""
    import ray

    os.makedirs(out, exist_ok=True)
    if resume:
        with open(os.path.join(out, CONFIG_FILE), encoding="utf-8") as handle:
            run = json.load(handle)
    else:
        obs_mean, obs_std = measure_normalizer(config)
        run = {"config": config.to_dict(), "seed": config.seed, "obs_mean": obs_mean, "obs_std": obs_std}
        _write_json(os.path.join(out, CONFIG_FILE), run)
    _init_ray(address, config.num_env_runners)
    try:
        _register_env()
        checkpoint = latest_checkpoint(out) if resume else None
        started = time.perf_counter()
        elapsed_before = 0.0
        if checkpoint is not None:
            from ray.rllib.algorithms.algorithm import Algorithm

            with open(os.path.join(checkpoint, POLICY_METADATA_FILE), encoding="utf-8") as handle:
                state = json.load(handle)
            algorithm = Algorithm.from_checkpoint(os.path.abspath(checkpoint))
            elapsed_before = float(state.get("total_seconds", 0.0))
            _truncate_progress(out, algorithm.iteration)
            _prune_snapshots(out, algorithm.iteration)
            log(f"resumed {out} at iteration {algorithm.iteration} of {config.iterations}")
        else:
            if resume:
                log(f"no checkpoint in {out} yet: starting the run again")
                for name in (PROGRESS_FILE, SNAPSHOT_FOLDER):
                    path = os.path.join(out, name)
                    shutil.rmtree(path, ignore_errors=True) if os.path.isdir(path) else (
                        os.remove(path) if os.path.exists(path) else None)
            algorithm = build_algorithm_config(config, run["obs_mean"], run["obs_std"]).build_algo()
        _write_json(os.path.join(out, PIDS_FILE), _env_runner_pids(algorithm))
        policy_path = os.path.join(out, TRAINING_CHECKPOINT)
        snapshots = _load_snapshot_index(out)
        while algorithm.iteration < config.iterations:
            before = time.perf_counter()
            result = algorithm.train()
            iteration = int(algorithm.iteration)
            total = elapsed_before + time.perf_counter() - started
            row = {
                "iteration": iteration,
                "agent_steps_sampled": _metric(result, "env_runners", "num_agent_steps_sampled_lifetime", default=0),
                "episode_return_mean": _metric(result, "env_runners", "episode_return_mean"),
                "iteration_seconds": round(time.perf_counter() - before, 3),
                "sample_seconds": _metric(result, "timers", "env_runner_sampling_timer"),
                "learn_seconds": _metric(result, "timers", "learner_update_timer"),
                "total_seconds": round(total, 3),
                "healthy_env_runners": _metric(result, "fault_tolerance", "num_healthy_workers"),
                "env_runner_restarts": _metric(result, "fault_tolerance", "num_remote_worker_restarts"),
            }
            if isinstance(row["agent_steps_sampled"], Mapping):
                row["agent_steps_sampled"] = sum(row["agent_steps_sampled"].values())
            _append_progress(out, row)
            _write_json(os.path.join(out, PIDS_FILE), _env_runner_pids(algorithm))
            log(f"iteration {iteration}/{config.iterations}: {row['agent_steps_sampled']} agent-steps, "
                f"return {row['episode_return_mean']}, {row['iteration_seconds']} s")
            if iteration % config.checkpoint_every == 0 or iteration >= config.iterations:
                module = algorithm.get_module(POLICY_ID)
                steps = int(row["agent_steps_sampled"] or 0)
                # ``step`` and ``train_seconds`` are what ``formation-marl curves`` reads from a snapshot.
                extra = {"iteration": iteration, "step": steps, "train_seconds": round(total, 3)}
                os.makedirs(os.path.join(out, SNAPSHOT_FOLDER), exist_ok=True)
                snapshot = os.path.join(out, SNAPSHOT_FOLDER, f"step_{steps:010d}.pt")
                export_policy(module, snapshot, run, extra)
                snapshots = [entry for entry in snapshots if entry["iteration"] < iteration]
                snapshots.append({"iteration": iteration, "step": steps, "wall_seconds": round(total, 3),
                                  "path": os.path.relpath(snapshot, out)})
                _write_json(os.path.join(out, SNAPSHOT_FOLDER, SNAPSHOT_INDEX), snapshots)
                export_policy(module, policy_path, run, extra)
                _save_checkpoint(algorithm, out, run, {"iteration": iteration, "total_seconds": total})
        if not os.path.exists(policy_path):
            export_policy(algorithm.get_module(POLICY_ID), policy_path, run, {"iteration": int(algorithm.iteration)})
        algorithm.stop()
        return policy_path
    finally:
        ray.shutdown()


def _prune_snapshots(out: str, iteration: int) -> None:
    """Remove the snapshots a killed run wrote after its last checkpoint (``iteration``), so a
    learning curve of the resumed run holds each iteration once."""
    folder = os.path.join(out, SNAPSHOT_FOLDER)
    if not os.path.isdir(folder):
        return
    kept = [entry for entry in _load_snapshot_index(out) if entry["iteration"] <= iteration]
    keep = {os.path.basename(entry["path"]) for entry in kept}
    for name in os.listdir(folder):
        if name.endswith(".pt") and name not in keep:
            os.remove(os.path.join(folder, name))
    _write_json(os.path.join(folder, SNAPSHOT_INDEX), kept)


def _load_snapshot_index(out: str) -> List[Dict[str, Any]]:
    path = os.path.join(out, SNAPSHOT_FOLDER, SNAPSHOT_INDEX)
    if not os.path.exists(path):
        return []
    with open(path, encoding="utf-8") as handle:
        return list(json.load(handle))


# ---------------------------------------------------------------------------- command line
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="formation-marl train rllib",
        description="PPO with one shared policy on Ray RLlib, on this machine or a Ray cluster (--address).",
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--task", help="a suite task: paper-1-v0 .. paper-3-v0, or paper-K-TARGET-v0 (e.g. paper-1-figure-eight-v0)")
    source.add_argument("--family", help=f"a training family: {', '.join(FAMILIES)}")
    parser.add_argument("--iterations", type=int, metavar="K", help="PPO iterations (default 10)")
    parser.add_argument("--num-env-runners", type=int, metavar="R", help="env-runner processes (>= 1, default 2)")
    parser.add_argument("--seed", type=int, metavar="S", help="seed (>= 0, default 0)")
    parser.add_argument("--env", choices=ENV_KINDS, help="batched (default) or pettingzoo")
    parser.add_argument("--out", metavar="DIR", help="output folder")
    parser.add_argument("--address", metavar="ADDR",
                        help="a running Ray cluster (HOST:PORT of `ray start --head`, or auto); default: start Ray here")
    parser.add_argument("--config", metavar="FILE", help="a JSON file of RLlibConfig fields (flags override it)")
    parser.add_argument("--resume", metavar="DIR", help="continue the killed run in DIR from its last checkpoint")
    parser.add_argument("--force", action="store_true", help="overwrite an existing run in --out")
    return parser


def _error(message: str) -> int:
    print(f"formation-marl train rllib: error: {message}", file=sys.stderr)
    return 2


def run_rllib(argv: Sequence[str]) -> int:
    """``formation-marl train rllib``; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(list(argv))
    for name in ("iterations", "num_env_runners"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"argument --{name.replace('_', '-')}: must be >= 1, got {value}")
    if args.seed is not None and args.seed < 0:
        parser.error(f"argument --seed: must be >= 0, got {args.seed}")
    overrides = {name: getattr(args, name) for name in ("task", "family", "iterations", "num_env_runners", "seed", "env")
                 if getattr(args, name) is not None}
    try:
        if args.resume is not None:
            if args.out is not None or args.config is not None or args.force or set(overrides) - {"iterations"}:
                parser.error("argument --resume: continues a run with its saved config; "
                             "give no other option but --iterations and --address")
            out = args.resume
            path = os.path.join(out, CONFIG_FILE)
            if not os.path.isfile(path):
                return _error(f"cannot resume: {out} holds no {CONFIG_FILE} of an RLlib run")
            with open(path, encoding="utf-8") as handle:
                saved = json.load(handle)
            values = dict(saved["config"])
            values.update(overrides)
            config = RLlibConfig(**values).validate()
            if "iterations" in overrides:
                saved["config"] = config.to_dict()
                _write_json(path, saved)
        else:
            if args.out is None:
                parser.error("the following arguments are required: --out (or --resume DIR)")
            out = args.out
            values = load_config_file(args.config) if args.config is not None else {}
            if "task" in overrides or "family" in overrides:
                values.pop("task", None)
                values.pop("family", None)
            values.update(overrides)
            if values.get("task") is None and values.get("family") is None:
                parser.error("one of the arguments --task --family is required (or a --config that sets one)")
            config = RLlibConfig(**values).validate()
            if os.path.exists(out) and not os.path.isdir(out):
                parser.error(f"argument --out: {out!r} exists and is not a folder")
            if os.path.exists(os.path.join(out, CONFIG_FILE)):
                if not args.force:
                    return _error(f"{out} already holds a run; pass --force to overwrite it or --resume {out} to continue it")
                for name in (CONFIG_FILE, PROGRESS_FILE, PIDS_FILE, TRAINING_CHECKPOINT, SNAPSHOT_FOLDER,
                             CHECKPOINT_FOLDER, CHECKPOINT_FOLDER + ".previous", CHECKPOINT_FOLDER + ".partial"):
                    path = os.path.join(out, name)
                    if os.path.isdir(path):
                        shutil.rmtree(path)
                    elif os.path.exists(path):
                        os.remove(path)
        if args.address is not None:
            check_address(args.address)
        try:
            import ray.rllib  # noqa: F401
        except ImportError:
            return _error(RAY_MISSING_MESSAGE)
        path = train_rllib(config, out, address=args.address, resume=args.resume is not None)
    except (RLlibUsageError, TypeError) as error:
        return _error(str(error))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_rllib(sys.argv[1:]))
