"""The configuration of ``formation-marl train es`` (:mod:`train.es.trainer`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List

from train.common.config import integer, integers, number
from train.data.correction import CorrectionConfig

__all__ = ["EvolutionConfig"]


@dataclass
class EvolutionConfig(CorrectionConfig):
    """One evolution-strategies run. Every field can be set in a ``--config`` JSON file or by its flag."""

    hidden_sizes: List[int] = integers(lambda: [32], minimum=1, non_empty=True)
    """Widths of the correction network's hidden layers (every weight is searched, so keep it small)."""
    formations_per_generation: int = integer(6, minimum=1)
    """Formations each generation scores its population on, drawn from the pool without replacement."""
    episodes: int = integer(2, minimum=1)
    """Starts per formation and generation; every member of the population meets the same ones."""
    population: int = integer(32, minimum=1)
    """Antithetic pairs per generation: ``2 · population`` perturbed networks, plus the unperturbed one."""
    noise_std: float = number(0.02, above=0)
    """The standard deviation of each weight's perturbation."""
    learning_rate: float = number(0.01, above=0)
    """Adam's step size on the estimated gradient of the fitness."""
    weight_decay: float = number(0.0, minimum=0.0)
    """Pulls every weight back towards its starting value by this fraction of the distance per generation."""
    generations: int = integer(200, minimum=1)
    """Generations to run."""
    snapshot_every_generations: int = integer(20, minimum=1)
    """Generations between policy snapshots (generation 0, the law itself, is always one)."""
    checkpoint_every_generations: int = integer(5, minimum=1)
    """Generations between resumable checkpoints."""

    def check(self) -> None:
        """The checks across fields."""
        self.gains()
        self.check_draw("formations_per_generation", self.pool_size(),
                        "formations + large_agent_counts + alternating_formations")
