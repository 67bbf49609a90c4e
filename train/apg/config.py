"""The configuration of ``formation-marl train apg`` (:mod:`train.apg.trainer`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict

from formation_marl.prediction import DEFAULT_LEAD
from train.common.config import ConfigError, integer, number
from train.data.correction import CorrectionConfig

__all__ = ["GradientConfig"]


@dataclass
class GradientConfig(CorrectionConfig):
    """One analytic-policy-gradient run. Every field can be set in a ``--config`` JSON file or by its flag."""

    formations_per_iteration: int = integer(4, minimum=1)
    """Formations each iteration rolls out, drawn from the pool without replacement (from the pool less the
    large rings when ``large_rings_per_iteration`` is set)."""
    large_rings_per_iteration: int = integer(0, minimum=0)
    """Rings of the ``large_agent_counts`` sizes each iteration rolls out besides, drawn without replacement, so
    that a few large rings in a pool of many small formations still weigh in every step."""
    episodes: int = integer(4, minimum=1)
    """Fresh starts per formation and iteration."""
    law_lead: float = number(DEFAULT_LEAD, minimum=0.0)
    """How many control periods ahead the predictive law predicts (``predictive-expert`` only)."""
    observation_delay: int = integer(0, minimum=0)
    """Every training and selection episode runs with the observations this many steps old (the
    challenge tracks' delay); the rollout models it."""
    formation_drop_weight: float = number(0.0, minimum=0)
    """A formation that scores below the law on an iteration's starts adds this many times its shortfall to the
    loss, so its gradient weighs ``1 + formation_drop_weight`` times a formation's above the law."""
    learning_rate: float = number(1e-3, above=0)
    """Adam's step size on the gradient of the score."""
    max_gradient_norm: float = number(1.0, above=0)
    """The gradient of an iteration is scaled down to this norm when it is longer."""
    iterations: int = integer(100, minimum=1)
    """Gradient steps to take; the gradient of each runs back through all ``horizon`` steps."""
    snapshot_every_iterations: int = integer(10, minimum=1)
    """Iterations between policy snapshots (iteration 0, the law itself, is always one)."""
    checkpoint_every_iterations: int = integer(5, minimum=1)
    """Iterations between resumable checkpoints."""

    def check(self) -> None:
        """The checks across fields."""
        self.gains()
        if self.law_lead != DEFAULT_LEAD and self.law != "predictive-expert":
            raise ConfigError(f"law_lead is the predictive law's; law {self.law!r} has none, got law_lead {self.law_lead!r}")
        if self.observation_delay >= self.horizon:
            raise ConfigError(f"observation_delay must be below horizon {self.horizon}, got {self.observation_delay}")
        if self.large_rings_per_iteration > len(self.large_agent_counts):
            raise ConfigError(f"large_rings_per_iteration must be at most the {len(self.large_agent_counts)} "
                              f"large_agent_counts, got {self.large_rings_per_iteration}")
        if self.large_rings_per_iteration:
            self.check_draw("formations_per_iteration", self.formations + self.alternating_formations,
                            "formations + alternating_formations")
        else:
            self.check_draw("formations_per_iteration", self.pool_size(),
                            "formations + large_agent_counts + alternating_formations")

    def conditions(self) -> Dict[str, Any]:
        """The ``EnvConfig`` fields every episode of the run runs under (none without a delay)."""
        return {"observation_delay": self.observation_delay} if self.observation_delay else {}
