"""The configuration of ``formation-marl train gains`` (:mod:`train.gains.trainer`)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import ClassVar, List, Mapping, Optional

from formation_marl.controller import ExpertGains
from formation_marl.prediction import EXPERT_LAWS
from train.common.config import TrainerConfig, choice, integer, integers, number, numbers
from train.data.family import FAMILIES

__all__ = ["GainsConfig"]


@dataclass
class GainsConfig(TrainerConfig):
    """One gain fit. Every field can be set in a ``--config`` JSON file or by its flag."""

    family: str = choice("small", tuple(FAMILIES))
    """The training family whose first ``formations`` formations are scored (``small``: N 3 to 12)."""
    formations: int = integer(30, minimum=1)
    """How many of the family's formations (its training block, never an evaluation formation)."""
    large_agent_counts: List[int] = integers(lambda: [24, 64, 200], minimum=13, distinct_sorted=True)
    """One ring of each size is added (``train.data.family.sized_scenarios``, near-ring starts)."""
    alternating_formations: int = integer(0, minimum=0)
    """Formations whose radii alternate between a low and a high level
    (``train.data.family.alternating_radii_scenarios``, random starts) added to the scored ones."""
    episodes: int = integer(4, minimum=1)
    """Starts per formation."""
    horizon: int = integer(300, minimum=1)
    """Control steps per episode."""
    law: str = choice("predictive-expert", EXPERT_LAWS)
    """The law whose gains are fitted: ``expert`` or ``predictive-expert``."""
    lam1_values: List[float] = numbers(lambda: [1.0, 1.5, 2.0, 3.0], above=0, non_empty=True, distinct_sorted=True)
    """Candidate values of λ1 (every combination with the other lists is scored)."""
    lam2_values: List[float] = numbers(lambda: [0.5, 1.0, 1.5, 2.0], above=0, non_empty=True, distinct_sorted=True)
    """Candidate values of λ2."""
    mu_values: List[float] = numbers(lambda: [0.5, 0.7, 1.0, 1.5], above=0, non_empty=True, distinct_sorted=True)
    """Candidate values of μ."""
    law_sigma: float = number(-1.0)
    """The exponent σ, kept fixed."""
    min_zero_ratio: float = number(2.0, minimum=1.0)
    """A start counts where the zero policy's error is at least this many times the paper's law's."""
    min_formation_score: Optional[float] = number(None, optional=True)
    """Pass over candidates whose lowest training formation scores below this (1: never worse than the
    paper's gains on any training formation); None: no floor."""
    max_wound_ratio: Optional[float] = number(None, minimum=0, optional=True)
    """Pass over candidates whose training starts end wound (winding number other than 1) more often than this
    times the paper's law's (0.5: at most half as often); None: no limit."""
    workers: int = integer(1, minimum=1)
    """Processes that score candidates side by side (the result does not depend on it)."""

    RENAMED: ClassVar[Mapping[str, str]] = {"sigma": "law_sigma"}

    def candidates(self) -> List[ExpertGains]:
        """Every combination of the candidate values, in a fixed order."""
        return [ExpertGains(lam1=lam1, lam2=lam2, mu=mu, sigma=self.law_sigma)
                for lam1, lam2, mu in itertools.product(self.lam1_values, self.lam2_values, self.mu_values)]
