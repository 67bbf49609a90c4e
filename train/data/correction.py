"""What the trainers of a correction to the law share (``formation-marl train es`` and ``train apg``).

Both train the residual ``a = law(o) + tanh(e(o) / residual_gate_scale) · δ(o)``
(:func:`baselines.residual.residual_action`) on the same pool of training formations, start from the
law itself and pick a snapshot on the same held-out formations. :class:`CorrectionConfig` holds
those fields; the functions below build the pool, the normaliser, the checkpoint's residual block
and the snapshot selection from them.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence

from baselines.normaliser import ObservationNormaliser
from formation_marl.controller import ExpertGains
from formation_marl.prediction import EXPERT_LAWS
from train.common.config import ConfigError, NetworkConfig, choice, integer, integers, law_gains, number, switch
from train.common.shell import RunFolder
from train.data.family import (
    FAMILIES,
    START_ROUNDS,
    TrainingScenario,
    scored_training_formations,
    snapshot_selection_scenarios,
)
from train.data.normaliser_fit import fit_expert_normaliser
from train.data.selection import write_selected_policy

__all__ = ["CorrectionConfig", "correction_pool", "correction_selection_scenarios", "correction_normaliser",
           "residual_block", "select_correction_snapshot"]


@dataclass
class CorrectionConfig(NetworkConfig):
    """The fields of a run that trains a correction to the law: its pool of formations, the law, the
    gate and the snapshot selection."""

    hidden_sizes: List[int] = integers(lambda: [32], minimum=1, non_empty=True)
    """Widths of the correction network's hidden layers."""
    family: str = choice("small", tuple(FAMILIES))
    """The training family whose first ``formations`` formations the training steps draw from."""
    formations: int = integer(30, minimum=1)
    """How many of the family's formations (its training block, never an evaluation formation)."""
    large_agent_counts: List[int] = integers(lambda: [24], minimum=13, distinct_sorted=True)
    """One ring of each size joins the pool (near-ring starts); a ring's rollouts cost in proportion to its
    agents."""
    alternating_formations: int = integer(16, minimum=0)
    """Formations with alternating radii (random starts) that join the pool."""
    horizon: int = integer(300, minimum=1)
    """Control steps per training and selection episode. The evaluation's tasks run 600: a correction
    trained on fewer steps can buy its early steps with later ones it never sees (docs/gradient.md)."""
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
    residual_gate_scale: float = number(0.005, above=0)
    """The correction is multiplied by ``tanh(local error / residual_gate_scale)``, so it vanishes at the
    agent's desired state. Where the network's output is not zero there, a narrow gate lets it hold the
    error where the law's pull balances it (docs/gradient.md)."""
    min_zero_ratio: float = number(2.0, minimum=1.0)
    """A start counts where the zero policy's error is at least this many times the paper's law's."""
    select_snapshot: bool = switch(True)
    """Write ``policy.pt`` from the snapshot (the first, the law itself, included) that scores best against
    the paper's law on held-out formations of the family; otherwise the last step's."""
    selection_formations: int = integer(30, minimum=1)
    """Snapshot selection: how many of the family's formations (a block no trainer draws from)."""
    selection_agent_counts: List[int] = integers(lambda: [24, 64, 200], minimum=13, distinct_sorted=True)
    """Snapshot selection: one ring of each size beside them."""
    selection_episodes: int = integer(4, minimum=1)
    """Snapshot selection: starts per formation."""
    selection_max_formation_drop: Optional[float] = number(0.02, minimum=0, optional=True)
    """Snapshot selection: pass over snapshots that score on some held-out formation more than this below
    the first snapshot (the law); None: no limit."""

    def gains(self) -> ExpertGains:
        """The gains of the law under the correction; :class:`ConfigError` naming a bad field."""
        return law_gains(self, "law_")

    def pool_size(self) -> int:
        """How many formations :func:`correction_pool` holds."""
        return self.formations + len(self.large_agent_counts) + self.alternating_formations

    def check_draw(self, field: str, pool: int, drawn_from: str) -> None:
        """:class:`ConfigError` when the field ``field`` draws more formations a step than the ``pool``
        formations it draws from (``drawn_from`` names the fields that make it up)."""
        value = getattr(self, field)
        if value > pool:
            raise ConfigError(f"{field} must be at most the pool's {pool} formations ({drawn_from}), got {value}")

    def conditions(self) -> Dict[str, Any]:
        """The ``EnvConfig`` fields every episode of the run runs under (none by default)."""
        return {}


def _under(scenarios: List[TrainingScenario], conditions: Mapping[str, Any]) -> List[TrainingScenario]:
    return [scenario.under(conditions) for scenario in scenarios] if conditions else scenarios


def correction_pool(config: CorrectionConfig) -> List[TrainingScenario]:
    """The formations the training steps draw from: the family's first ``formations``, one ring of each
    ``large_agent_counts`` size, then the alternating-radii formations, under the run's conditions."""
    return _under(scored_training_formations(config.family, config.formations, config.large_agent_counts,
                                             config.alternating_formations), config.conditions())


def correction_selection_scenarios(config: CorrectionConfig) -> List[TrainingScenario]:
    """The held-out formations snapshot selection scores on (the block every trainer's selection uses,
    which no trainer trains on and the evaluation never draws), under the run's conditions."""
    return _under(snapshot_selection_scenarios(config.family, config.selection_formations,
                                               config.selection_agent_counts), config.conditions())


def correction_normaliser(config: CorrectionConfig, pool: Sequence[TrainingScenario],
                          round_name: str) -> ObservationNormaliser:
    """The observation normaliser fitted on the law's episodes of ``pool`` (one start each, from the
    start round ``round_name``)."""
    return fit_expert_normaliser(pool, [scenario.env_config(config.horizon) for scenario in pool], 1, config.seed,
                                 START_ROUNDS[round_name], config.obs_std_floor)


def residual_block(config: CorrectionConfig, dt: float) -> Dict[str, Any]:
    """The ``residual`` entry of the checkpoint: the gate, the law and its gains (and its control period
    for the predictive law)."""
    return {"gate_scale": config.residual_gate_scale, "expert_gains": dataclasses.asdict(config.gains()),
            "law": config.law, "dt": dt if config.law == "predictive-expert" else None}


def select_correction_snapshot(folder: RunFolder, config: CorrectionConfig, snapshot_folder: str,
                               selection_file: str, show_progress: bool) -> str:
    """Write ``policy.pt`` from the best of the run's snapshots on the held-out formations (the report
    in ``selection_file``); returns its path."""
    names = sorted(name for name in os.listdir(folder.file(snapshot_folder)) if name.endswith(".pt"))
    return write_selected_policy(folder, names, [folder.file(snapshot_folder, name) for name in names],
                                 correction_selection_scenarios(config), config.horizon, config.selection_episodes,
                                 config.seed, START_ROUNDS["snapshot_selection"], selection_file, show_progress,
                                 config.selection_max_formation_drop)
