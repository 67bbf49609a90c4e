"""DAgger's round selection (:attr:`train.imitation.config.ImitationConfig.select_round`): every round's
learner scored, acting alone, against the paper's law on formations of the family it never trained
on, and the best one shipped as ``policy.pt`` (the one selector, :mod:`train.data.selection`)."""

from __future__ import annotations

from typing import List

from train.common.shell import RunFolder
from train.data.family import FORMATION_BLOCKS, START_ROUNDS, TrainingScenario, family_scenarios, sized_scenarios
from train.data.selection import write_selected_policy
from train.imitation.config import ImitationConfig

__all__ = ["selection_scenarios", "write_selected_round", "ROUND_SELECTION_FILE"]

ROUND_SELECTION_FILE = "round_selection.json"


def selection_scenarios(config: ImitationConfig) -> List[TrainingScenario]:
    """The formations :attr:`ImitationConfig.select_round` scores rounds on: the family's validation
    formations (after the training ones) and one ring of each ``selection_agent_counts`` size
    from beyond the training rings."""
    first = FORMATION_BLOCKS["validation_offset"]
    scenarios = family_scenarios(config.family, 8, first=config.formations + first, max_agents=config.max_agents)
    for num_agents in config.selection_agent_counts:
        scenarios.extend(sized_scenarios(num_agents, 1, first=first + config.rings_per_agent_count))
    return scenarios


def write_selected_round(config: ImitationConfig, folder: RunFolder) -> str:
    """Score the run's ``round_0.pt`` … ``round_K.pt`` against the paper's law on the selection
    formations, write every figure to ``round_selection.json`` and copy the best round to
    ``policy.pt`` (:func:`train.data.selection.write_selected_policy`); returns that path."""
    names = [f"round_{index}.pt" for index in range(config.rounds + 1)]
    return write_selected_policy(folder, names, [folder.file(name) for name in names], selection_scenarios(config),
                                 config.horizon, config.selection_episodes, config.seed, START_ROUNDS["validation"],
                                 ROUND_SELECTION_FILE)
