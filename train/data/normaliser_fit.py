"""The observation normaliser of a trainer's formations, fitted on the expert's episodes.

One fit for every trainer that measures its normaliser before training (RLlib, BenchMARL):
the paper's law runs ``episodes`` episodes of each training formation from the trainer's own
start stream (never the evaluation's), and the normaliser is the mean and variance of every
observation row seen.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from baselines import LimitCycleExpert
from baselines.normaliser import ObservationNormaliser
from formation_marl import EnvConfig, FormationSimulator
from train.data.family import TrainingScenario, reset_seed, scenario_starts

__all__ = ["fit_expert_normaliser"]


def fit_expert_normaliser(scenarios: Sequence[TrainingScenario], env_configs: Sequence[EnvConfig], episodes: int,
                          seed: int, start_round: int, floor: float) -> ObservationNormaliser:
    """The normaliser of the observations along ``episodes`` expert episodes of each scenario.

    Args:
        scenarios: the training formations; ``env_configs`` their envs (one each, the episode
            length is the env's ``max_steps``).
        episodes: episodes per formation (>= 1).
        seed, start_round: the trainer's seed and its start round of
            :data:`train.data.family.START_ROUNDS`, so the starts are the trainer's own.
        floor: the normaliser's floor (:meth:`ObservationNormaliser.from_moments`).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    seen = []
    for scenario, env_config in zip(scenarios, env_configs):
        simulator = FormationSimulator(episodes, env_config, autoreset=False)
        starts = scenario_starts(scenario, env_config, seed, episodes, start_round)
        options = None if starts is None else {"positions": starts[0], "velocities": starts[1]}
        observations, _ = simulator.reset(seed=reset_seed(scenario, seed, start_round), options=options)
        expert = LimitCycleExpert(simulator)
        for _ in range(env_config.max_steps):
            seen.append(observations.reshape(-1, observations.shape[-1]).copy())
            observations, _, terminated, truncated, _ = simulator.step(expert.act(observations))
            if np.all(terminated | truncated):
                break
    return ObservationNormaliser.fit(np.concatenate(seen), floor)
