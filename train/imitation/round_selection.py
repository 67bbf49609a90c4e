"""DAgger's round selection (:attr:`train.imitation.config.ImitationConfig.select_round`): every round's
learner scored, acting alone, on formations of the family it never trained on, and the best one
shipped as ``policy.pt``."""

from __future__ import annotations

import json
import shutil
from typing import Callable, List, Sequence

import numpy as np

from baselines.checkpoints import TRAINING_CHECKPOINT
from baselines.residual import load_torch_policy
from formation_marl.io import atomic_write, atomic_write_text
from train.common.shell import RunFolder
from train.data.collect import closed_loop_errors
from train.data.family import FORMATION_BLOCKS, START_ROUNDS, TrainingScenario, family_scenarios, sized_scenarios
from train.imitation.config import ImitationConfig

__all__ = ["selection_scenarios", "round_errors", "write_selected_round"]


def selection_scenarios(config: ImitationConfig) -> List[TrainingScenario]:
    """The formations :attr:`ImitationConfig.select_round` scores rounds on: the family's validation
    formations (after the training ones) and one ring of each ``selection_agent_counts`` size
    from beyond the training rings."""
    first = FORMATION_BLOCKS["validation_offset"]
    scenarios = family_scenarios(config.family, 8, first=config.formations + first, max_agents=config.max_agents)
    for num_agents in config.selection_agent_counts:
        scenarios.extend(sized_scenarios(num_agents, 1, first=first + config.rings_per_agent_count))
    return scenarios


def round_errors(config: ImitationConfig, learners: Sequence[Callable[[np.ndarray], np.ndarray]]) -> np.ndarray:
    """Per learner, the geometric mean over the selection formations (each weighted equally) of its
    closed-loop formation error relative to the expert's on the same starts (1: the expert)."""
    per_formation = []
    for scenario in selection_scenarios(config):
        arguments = (scenario, config.horizon, config.selection_episodes, config.seed, START_ROUNDS["validation"])
        expert = closed_loop_errors(*arguments)
        per_formation.append([np.log(closed_loop_errors(*arguments, learner=learner) / expert).mean()
                              for learner in learners])
    means = np.mean(per_formation, axis=0)
    return np.exp(np.where(np.isfinite(means), means, np.inf))


def write_selected_round(config: ImitationConfig, folder: RunFolder, obs_dim: int) -> str:
    """Score the run's ``round_0.pt`` … ``round_K.pt`` with :func:`round_errors`, write every figure to
    ``round_selection.json`` and copy the best round to ``policy.pt``; returns that path."""
    names = [f"round_{index}.pt" for index in range(config.rounds + 1)]
    learners = [load_torch_policy(folder.file(name), obs_dim).act for name in names]
    ratios = round_errors(config, learners)
    best = int(np.argmin(ratios))
    report = {"selected": names[best], "error_ratio_to_expert": dict(zip(names, ratios.tolist())),
              "formations": [scenario.name for scenario in selection_scenarios(config)],
              "episodes": config.selection_episodes}
    atomic_write_text(folder.file("round_selection.json"), json.dumps(report, indent=1) + "\n")
    path = folder.file(TRAINING_CHECKPOINT)
    atomic_write(path, lambda temporary: shutil.copyfile(folder.file(names[best]), temporary))
    print(f"round selection: {names[best]} (error ratio to the expert {ratios[best]:.3f}; every round in round_selection.json)")
    return path
