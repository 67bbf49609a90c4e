"""The configuration of ``formation-marl train rllib`` (:mod:`train.rllib.trainer`) and its observation normaliser."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, List, Mapping, Optional

from baselines.normaliser import ObservationNormaliser
from formation_marl import EnvConfig
from train.common.config import (
    ConfigError,
    NetworkConfig,
    PPOFields,
    check_env_fields,
    choice,
    integer,
    integers,
    number,
    parse_env_fields,
)
from train.data.family import (
    START_ROUNDS,
    TrainingScenario,
    family_scenarios,
    training_task_scenario,
)
from train.data.normaliser_fit import fit_expert_normaliser
from train.data.source import ScenarioFields

__all__ = ["RLlibConfig", "ENV_KINDS", "measure_normalizer"]

ENV_KINDS = ("batched", "pettingzoo")
# The env fields that each training scenario and the horizon set; env_fields sets the others.
OWNED_ENV_FIELDS = ("formation", "target", "max_steps", "initial_speed")


@dataclass
class RLlibConfig(ScenarioFields, PPOFields, NetworkConfig):
    """One RLlib PPO run. Every field is a flag and a key of a ``--config`` JSON file."""

    family_formations: int = integer(32, minimum=1)
    """How many formations of the family the env runners cycle through."""
    iterations: int = integer(10, minimum=1)
    """PPO iterations (one sampled batch and its update each)."""
    num_env_runners: int = integer(2, minimum=1)
    """Env-runner processes that sample episodes (>= 1)."""
    num_envs_per_env_runner: int = integer(1, minimum=1)
    """Environments each env runner steps together."""
    env: str = choice("batched", ENV_KINDS)
    """``batched`` (the simulator's arrays as one MultiAgentEnv) or ``pettingzoo`` (ParallelPettingZooEnv)."""
    batch_formations: int = integer(8, minimum=1)
    """Formations in one ``batched`` environment."""
    horizon: int = integer(200, minimum=1)
    """Training episodes are truncated after this many control steps (bootstrapped, not terminal)."""
    env_fields: List[str] = field(default_factory=list)
    """Other ``EnvConfig`` fields of every training env, ``FIELD=VALUE`` with VALUE read as JSON: the
    challenge conditions, e.g. ``agent_failures=[[10, 2]]`` or ``observation_noise=0.01``."""
    hidden_sizes: List[int] = integers(lambda: [64, 64], minimum=1, non_empty=True)
    """Hidden layer widths of the policy (and of the separate value network)."""
    train_batch_size: int = integer(4000, minimum=1)
    """Agent-steps sampled per iteration."""
    minibatch_size: int = integer(500, minimum=1)
    """Agent-steps per gradient step."""
    vf_clip_param: float = number(100.0, minimum=0.0)
    """Value-loss clip (rewards are sums of squared errors, so the returns are large)."""
    checkpoint_every_iterations: int = integer(1, minimum=1)
    """Save RLlib's checkpoint, policy.pt and a snapshot every this many iterations (and after the last)."""
    normaliser_episodes: int = integer(8, minimum=1)
    """Expert episodes per training formation (at most 8 formations) that measure the observation normaliser."""
    address: Optional[str] = None
    """A running Ray cluster to join (``HOST:PORT`` of ``ray start --head``, ``ray://HOST:PORT`` or ``auto``); None: start Ray here."""

    RENAMED: ClassVar[Mapping[str, str]] = {"lr": "learning_rate", "clip_param": "clip_range", "entropy_coeff": "ent_coef",
                                            "num_epochs": "n_epochs", "checkpoint_every": "checkpoint_every_iterations",
                                            "normalizer_episodes": "normaliser_episodes"}

    def check(self) -> None:
        """The checks across fields."""
        self.check_source(moving_targets=True)
        check_env_fields(self.env_fields, OWNED_ENV_FIELDS)
        if self.env == "pettingzoo" and self.family is not None:
            raise ConfigError("a family changes the number of agents between episodes: use env 'batched' with family")
        if self.minibatch_size > self.train_batch_size:
            raise ConfigError(
                f"minibatch_size ({self.minibatch_size}) must not exceed train_batch_size ({self.train_batch_size})")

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
