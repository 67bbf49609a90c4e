"""The configuration of ``formation-marl train benchmarl`` (:mod:`train.benchmarl.trainer`): one dataclass, every field a flag."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import ClassVar, List, Mapping, Optional

from formation_marl.reward_shaping import REWARD_TRANSFORMS, TERMINATION_REWARDS
from train.common.config import ConfigError, NetworkConfig, choice, integer, integers, number
from train.data.family import (
    FAMILIES,
    FORMATION_BLOCKS,
    SMALL_N_RANGE,
    TrainingScenario,
    family_scenarios,
    training_task_scenario,
)

__all__ = ["BenchMARLConfig", "ALGORITHMS", "OVERRIDE_SECTIONS", "BENCHMARL_EXTRA_MESSAGE"]

# Continuous-action algorithms of BenchMARL and their config classes in benchmarl.algorithms.
ALGORITHMS = {"mappo": "MappoConfig", "ippo": "IppoConfig", "masac": "MasacConfig", "isac": "IsacConfig",
              "maddpg": "MaddpgConfig", "iddpg": "IddpgConfig"}
OVERRIDE_SECTIONS = ("experiment", "algorithm", "model", "critic_model")
# Family formations are drawn in blocks of this many until enough have the chosen agent count.
FAMILY_DRAW_BLOCK = 200
BENCHMARL_EXTRA_MESSAGE = ("the benchmarl trainer needs BenchMARL, which pins torchrl<0.12: install it in a venv of its "
                           "own (pip install torch==2.13.0 && pip install -e '.[benchmarl]')")


@dataclass
class BenchMARLConfig(NetworkConfig):
    """One BenchMARL run. Every field can be set in a ``--config`` JSON file or by its flag."""

    algorithm: str = choice("mappo", ALGORITHMS)
    """A continuous-action BenchMARL algorithm: mappo, ippo, masac, isac, maddpg, iddpg."""
    task: str = "paper-1-v1"
    """A training task: ``paper-K-v1`` or a suite moving-target task ``paper-K-TARGET-v1``."""
    family: Optional[str] = choice(None, tuple(FAMILIES), optional=True)
    """A training family (``small``, ``general``) to train on instead of ``task``: its first
    ``family_formations`` formations of ``family_agents`` agents, their targets and random starts."""
    family_agents: int = integer(6, minimum=SMALL_N_RANGE[0], maximum=SMALL_N_RANGE[1])
    """The agent count of the family's formations (BenchMARL's group has one size)."""
    family_formations: int = integer(12, minimum=1)
    """Formations of the family; the env's rows are split over them as evenly as they divide."""
    frames: int = integer(1_200_000, minimum=1)
    """Environment frames in total (BenchMARL's ``max_n_frames``: one frame is one step of a formation)."""
    horizon: int = integer(200, minimum=1)
    """Steps per training episode (truncated, bootstrapped); BenchMARL also evaluates this long."""
    num_envs: int = integer(60, minimum=1)
    """Formations simulated in one env (BenchMARL's ``n_envs_per_worker``)."""
    frames_per_batch: int = integer(6_000, minimum=1)
    """Frames collected per iteration (a multiple of ``num_envs``)."""
    hidden_sizes: List[int] = integers(lambda: [256, 256], minimum=1, non_empty=True)
    """Hidden widths of the actor and the critic (BenchMARL's ``MlpConfig.num_cells``)."""
    learning_rate: Optional[float] = number(None, above=0, optional=True)
    """Adam's learning rate; None: BenchMARL's experiment default (5e-5)."""
    normalize_advantage: bool = False
    """MAPPO and IPPO: standardise each minibatch's advantages (TorchRL's ``ClipPPOLoss`` option,
    which BenchMARL leaves off), so that the policy step does not depend on the reward's scale
    and offset; other algorithms refuse it."""
    actor_output_gain: Optional[float] = number(None, above=0, optional=True)
    """The actor's output layer (weights and bias) is multiplied by this before training: 0.01
    starts from a policy that acts near zero and has the spread of ``algorithm.scale_mapping``'s
    bias, as SB3's PPO starts; None: BenchMARL's initialisation (a random feedback law)."""
    evaluation_every_frames: int = integer(120_000, minimum=1)
    """Frames between BenchMARL's evaluations, each also a policy snapshot (a multiple of ``frames_per_batch``)."""
    checkpoint_every_frames: int = integer(120_000, minimum=0)
    """Frames between BenchMARL's checkpoints of the whole experiment (weights, optimisers,
    buffers, counters) and of the run's envs and generators, which ``formation-marl train
    --resume DIR`` continues from (a multiple of ``frames_per_batch``; 0: none, a killed run
    starts again)."""
    evaluation_episodes: int = integer(8, minimum=1)
    """Episodes of each BenchMARL evaluation (formations stepped together)."""
    normaliser_episodes: int = integer(16, minimum=0)
    """Expert episodes of ``horizon`` steps whose observations fit the normaliser (0: no normaliser)."""
    reward_transform: str = choice("log", REWARD_TRANSFORMS)
    """The env's ``reward_transform``: ``log`` (the env's default, ``-log(1 + c/0.05²)`` of the cost ``c``) or ``none`` (``-c``)."""
    termination_reward: str = choice("frozen", TERMINATION_REWARDS)
    """The env's ``termination_reward``: ``frozen`` (the env's default: a step that ends an episode
    early pays its reward for every step left) or ``step`` (its own reward only)."""
    reward_scale: float = number(1.0, above=0)
    """The env's rewards are multiplied by this before BenchMARL's learner sees them (advantages,
    value targets); logs and evaluations stay in the env's units. MAPPO's and IPPO's advantages
    are not normalised, so this sets the scale of their critic's targets and of the policy gradient."""
    backend: str = choice("numpy", ("numpy", "numba", "auto"))
    """The simulator's backend: ``numpy`` (its threads do not contend with torch's), ``numba`` or ``auto``."""
    experiment_file: Optional[str] = None
    """A BenchMARL experiment YAML file to start from instead of BenchMARL's default."""
    algorithm_file: Optional[str] = None
    """A BenchMARL algorithm YAML file to start from instead of the algorithm's default."""
    model_file: Optional[str] = None
    """A BenchMARL MLP model YAML file for the actor instead of BenchMARL's default."""
    critic_model_file: Optional[str] = None
    """A BenchMARL MLP model YAML file for the critic instead of BenchMARL's default."""
    overrides: List[str] = field(default_factory=list)
    """``SECTION.FIELD=VALUE`` entries applied last (SECTION: experiment, algorithm, model, critic_model; VALUE: YAML)."""

    RENAMED: ClassVar[Mapping[str, str]] = {"evaluation_every": "evaluation_every_frames"}

    def check(self) -> None:
        """The checks across fields."""
        try:
            training_task_scenario(self.task)
        except ValueError as error:
            raise ConfigError(f"task: {error}") from None
        if self.frames_per_batch % self.num_envs:
            raise ConfigError(f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs ({self.num_envs})")
        if self.evaluation_every_frames % self.frames_per_batch:
            raise ConfigError(f"evaluation_every_frames ({self.evaluation_every_frames}) must be a multiple of frames_per_batch "
                              f"({self.frames_per_batch})")
        if self.checkpoint_every_frames % self.frames_per_batch:
            raise ConfigError(f"checkpoint_every_frames ({self.checkpoint_every_frames}) must be a multiple of "
                              f"frames_per_batch ({self.frames_per_batch})")
        if self.normalize_advantage and self.algorithm not in ("mappo", "ippo"):
            raise ConfigError(f"normalize_advantage: only mappo and ippo have advantages, not {self.algorithm}")
        for name in ("experiment_file", "algorithm_file", "model_file", "critic_model_file"):
            path = getattr(self, name)
            if path is not None and not os.path.isfile(path):
                raise ConfigError(f"{name}: file not found: {path}")
        for entry in self.overrides:
            section, _, rest = str(entry).partition(".")
            if section not in OVERRIDE_SECTIONS or "=" not in rest or not rest.partition("=")[0]:
                raise ConfigError(f"overrides: {entry!r} is not SECTION.FIELD=VALUE with SECTION one of "
                                  f"{', '.join(OVERRIDE_SECTIONS)}")

    def scenarios(self) -> List[TrainingScenario]:
        """The training formations: the task's one, or the family's first ``family_formations``
        formations of ``family_agents`` agents (in the family's order, from its training block)."""
        if self.family is None:
            return [training_task_scenario(self.task)]
        chosen: List[TrainingScenario] = []
        first = FORMATION_BLOCKS["training"]
        while len(chosen) < self.family_formations:
            block = family_scenarios(self.family, FAMILY_DRAW_BLOCK, first=first)
            chosen += [scenario for scenario in block if scenario.formation.num_agents == self.family_agents
                       and scenario.start_spread is None]
            first += FAMILY_DRAW_BLOCK
        return chosen[: self.family_formations]

    @property
    def name(self) -> str:
        """The task's name in BenchMARL's folders and JSON: the task id or ``small-family-n6``."""
        return self.task if self.family is None else f"{self.family}-family-n{self.family_agents}"
