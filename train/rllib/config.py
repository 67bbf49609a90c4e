"""The configuration of ``formation-marl train rllib`` (:mod:`train.rllib.trainer`) and its observation normaliser."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional

from baselines.normaliser import OBS_STD_FLOOR, ObservationNormaliser
from formation_marl import EnvConfig
from formation_marl.validation import is_real_number
from train.common.shell import ConfigError, check_env_fields, check_integers, check_network, parse_env_fields
from train.data.family import (
    FAMILIES,
    START_ROUNDS,
    TrainingScenario,
    family_scenarios,
    training_task_scenario,
)
from train.data.normaliser_fit import fit_expert_normaliser

__all__ = ["RLlibConfig", "ENV_KINDS", "measure_normalizer"]

ENV_KINDS = ("batched", "pettingzoo")
# The env fields that each training scenario and the horizon set; env_fields sets the others.
OWNED_ENV_FIELDS = ("formation", "target", "max_steps", "initial_speed")


@dataclass
class RLlibConfig:
    """One RLlib PPO run. Every field is a flag and a key of a ``--config`` JSON file."""

    task: Optional[str] = None
    """A paper task of the suite (``paper-1-v0`` or ``paper-1``): its formation, target and control period."""
    family: Optional[str] = None
    """A training family of train/data/family.py (``general``, ``small``) instead of a task."""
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
    env_fields: List[str] = field(default_factory=list)
    """Other ``EnvConfig`` fields of every training env, ``FIELD=VALUE`` with VALUE read as JSON: the
    challenge conditions, e.g. ``agent_failures=[[10, 2]]`` or ``observation_noise=0.01``."""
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
    normaliser_episodes: int = 8
    """Expert episodes per training formation (at most 8 formations) that measure the observation normaliser."""
    obs_std_floor: float = OBS_STD_FLOOR
    """The normaliser's floor: it divides each observation component by ``sqrt(var + floor²)``."""
    address: Optional[str] = None
    """A running Ray cluster to join (``HOST:PORT`` of ``ray start --head``, ``ray://HOST:PORT`` or ``auto``); None: start Ray here."""

    def validate(self) -> RLlibConfig:
        """Check every field; raises :class:`ConfigError` naming the field and value."""
        if (self.task is None) == (self.family is None):
            raise ConfigError("give exactly one of task and family")
        if self.family is not None and self.family not in FAMILIES:
            raise ConfigError(f"unknown training family {self.family!r}; known families: {', '.join(FAMILIES)}")
        if self.task is not None:
            try:
                training_task_scenario(self.task)
            except ValueError as error:
                raise ConfigError(str(error)) from None
        if self.env not in ENV_KINDS:
            raise ConfigError(f"env must be one of {list(ENV_KINDS)}, got {self.env!r}")
        check_env_fields(self.env_fields, OWNED_ENV_FIELDS)
        if self.env == "pettingzoo" and self.family is not None:
            raise ConfigError("a family changes the number of agents between episodes: use env 'batched' with family")
        check_integers(self, ("family_formations", "iterations", "num_env_runners", "num_envs_per_env_runner", "batch_formations",
                     "horizon", "train_batch_size", "minibatch_size", "num_epochs", "checkpoint_every",
                     "normaliser_episodes"), 1)
        check_integers(self, ("seed",), 0)
        if self.minibatch_size > self.train_batch_size:
            raise ConfigError(
                f"minibatch_size ({self.minibatch_size}) must not exceed train_batch_size ({self.train_batch_size})")
        check_network(self)
        for name in ("lr", "gamma", "gae_lambda", "clip_param", "entropy_coeff", "vf_clip_param", "obs_std_floor"):
            value = getattr(self, name)
            if not is_real_number(value) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"{name} must be a finite number >= 0, got {value!r}")
        if not 0 < self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise ConfigError(f"gamma must be in (0, 1] and gae_lambda in [0, 1], got {self.gamma!r}, {self.gae_lambda!r}")
        return self

    def env_config(self, scenario: TrainingScenario) -> EnvConfig:
        """The env of ``scenario`` with this run's horizon and ``env_fields``."""
        return scenario.env_config(self.horizon, **parse_env_fields(self.env_fields, OWNED_ENV_FIELDS))

    def scenarios(self) -> List[TrainingScenario]:
        """The training formations: the task's one, or the first ``family_formations`` of the family."""
        if self.task is not None:
            return [training_task_scenario(self.task)]
        return family_scenarios(self.family, self.family_formations)

    @property
    def name(self) -> str:
        return self.task if self.task is not None else f"family-{self.family}"


def measure_normalizer(config: RLlibConfig) -> ObservationNormaliser:
    """The normaliser of the observations along expert episodes of the training formations
    (at most 8 of them), from the trainer's own start stream."""
    scenarios = config.scenarios()[:8]
    return fit_expert_normaliser(scenarios, [config.env_config(scenario) for scenario in scenarios],
                                 config.normaliser_episodes, config.seed, START_ROUNDS["rllib_normaliser"],
                                 config.obs_std_floor)
