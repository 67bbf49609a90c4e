"""The configuration of ``formation-marl train apg`` (:mod:`train.apg.trainer`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Optional

from formation_marl.controller import ExpertGains
from formation_marl.prediction import DEFAULT_LEAD, EXPERT_LAWS
from train.common.config import ConfigError, NetworkConfig, choice, integer, integers, law_gains, number, switch
from train.data.family import FAMILIES

__all__ = ["GradientConfig"]


@dataclass
class GradientConfig(NetworkConfig):
    """One analytic-policy-gradient run. Every field can be set in a ``--config`` JSON file or by its flag."""

    hidden_sizes: List[int] = integers(lambda: [32], minimum=1, non_empty=True)
    """Widths of the correction network's hidden layers."""
    family: str = choice("small", tuple(FAMILIES))
    """The training family whose first ``formations`` formations the iterations draw from."""
    formations: int = integer(30, minimum=1)
    """How many of the family's formations (its training block, never an evaluation formation)."""
    large_agent_counts: List[int] = integers(lambda: [24], minimum=13, distinct_sorted=True)
    """One ring of each size joins the pool (near-ring starts)."""
    alternating_formations: int = integer(16, minimum=0)
    """Formations with alternating radii (random starts) that join the pool."""
    formations_per_iteration: int = integer(4, minimum=1)
    """Formations each iteration rolls out, drawn from the pool without replacement (from the pool less the
    large rings when ``large_rings_per_iteration`` is set)."""
    large_rings_per_iteration: int = integer(0, minimum=0)
    """Rings of the ``large_agent_counts`` sizes each iteration rolls out besides, drawn without replacement, so
    that a few large rings in a pool of many small formations still weigh in every step."""
    episodes: int = integer(4, minimum=1)
    """Fresh starts per formation and iteration."""
    horizon: int = integer(300, minimum=1)
    """Control steps per episode; the gradient runs back through all of them."""
    law: str = choice("predictive-expert", EXPERT_LAWS)
    """The law under the correction, ``expert`` or ``predictive-expert``."""
    law_lam1: float = 1.0
    """The law's gain λ1 (``formation-marl train gains`` fits them)."""
    law_lam2: float = 1.0
    """The law's gain λ2."""
    law_mu: float = 1.0
    """The law's gain μ."""
    law_sigma: float = -1.0
    """The law's exponent σ."""
    law_lead: float = number(DEFAULT_LEAD, minimum=0.0)
    """How many control periods ahead the predictive law predicts (``predictive-expert`` only)."""
    observation_delay: int = integer(0, minimum=0)
    """Every training and selection episode runs with the observations this many steps old (the
    challenge tracks' delay); the rollout models it."""
    residual_gate_scale: float = number(0.005, above=0)
    """The correction is multiplied by ``tanh(local error / residual_gate_scale)``, so it vanishes at the
    agent's desired state."""
    formation_drop_weight: float = number(0.0, minimum=0)
    """A formation that scores below the law on an iteration's starts adds this many times its shortfall to the
    loss, so its gradient weighs ``1 + formation_drop_weight`` times a formation's above the law."""
    learning_rate: float = number(1e-3, above=0)
    """Adam's step size on the gradient of the score."""
    max_gradient_norm: float = number(1.0, above=0)
    """The gradient of an iteration is scaled down to this norm when it is longer."""
    iterations: int = integer(100, minimum=1)
    """Gradient steps to take."""
    min_zero_ratio: float = number(2.0, minimum=1.0)
    """A start counts where the zero policy's error is at least this many times the paper's law's."""
    snapshot_every_iterations: int = integer(10, minimum=1)
    """Iterations between policy snapshots (iteration 0, the law itself, is always one)."""
    checkpoint_every_iterations: int = integer(5, minimum=1)
    """Iterations between resumable checkpoints."""
    select_snapshot: bool = switch(True)
    """Write ``policy.pt`` from the snapshot (iteration 0 included) that scores best against the paper's law on
    held-out formations of the family; otherwise the last iteration."""
    selection_formations: int = integer(30, minimum=1)
    """Snapshot selection: how many of the family's formations (a block no trainer draws from)."""
    selection_agent_counts: List[int] = integers(lambda: [24, 64, 200], minimum=13, distinct_sorted=True)
    """Snapshot selection: one ring of each size beside them."""
    selection_episodes: int = integer(4, minimum=1)
    """Snapshot selection: starts per formation."""
    selection_max_formation_drop: Optional[float] = number(0.02, minimum=0, optional=True)
    """Snapshot selection: pass over snapshots that score on some held-out formation more than this below
    iteration 0 (the law); None: no limit."""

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
        pool = self.formations + self.alternating_formations
        if not self.large_rings_per_iteration:
            pool += len(self.large_agent_counts)
        if self.formations_per_iteration > pool:
            drawn_from = ("formations + alternating_formations" if self.large_rings_per_iteration
                          else "formations + large_agent_counts + alternating_formations")
            raise ConfigError(f"formations_per_iteration must be at most the pool's {pool} formations "
                              f"({drawn_from}), got {self.formations_per_iteration}")

    def conditions(self) -> Dict[str, Any]:
        """The ``EnvConfig`` fields every episode of the run runs under (none without a delay)."""
        return {"observation_delay": self.observation_delay} if self.observation_delay else {}

    def gains(self) -> ExpertGains:
        """The gains of the law under the correction; :class:`ConfigError` naming a bad field."""
        return law_gains(self, "law_")
