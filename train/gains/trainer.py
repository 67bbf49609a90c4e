"""``formation-marl train gains``: the paper's law with its gains fitted on training formations.

The paper proves convergence for any ``λ1, λ2, μ > 0``; its simulations use ``λ1 = λ2 = μ = 1``.
This trainer scores every combination of a grid of gains on the training formations (a family's
first ``formations``, rings of ``large_agent_counts`` agents and ``alternating_formations``
formations with alternating radii, none of them an evaluation formation, from training starts)
against the paper's gains, and keeps the best:

* per start, the score of the evaluation (``log(Z / P) / log(Z / X)``, ``P``, ``X``, ``Z`` the
  time-mean formation errors of the candidate, of the paper's law and of the zero policy from
  that start), kept where the paper's law holds the formation at least ``min_zero_ratio``
  times better than no action (``Z >= min_zero_ratio · X``; elsewhere the score's denominator
  is near zero and its value says little);
* per formation, the mean over its kept starts; the objective is the mean over formations,
  so every formation weighs the same whatever its number of agents. With
  ``min_formation_score``, only candidates whose lowest formation reaches it are chosen from;
* per candidate, the fraction of training starts whose ring ends wound (winding number other
  than 1, the evaluation's count). With ``max_wound_ratio``, only candidates that wind at most
  that many times as often as the paper's law are chosen from.

The run folder gets ``gains.json`` (every candidate's objective, lowest formation and wound fraction, the
chosen gains, the formations) and ``policy.pt``: the chosen law as a
``formation-marl-residual-v2`` checkpoint whose correction is exactly zero, so
``formation-marl eval --policy DIR`` scores the fitted law like any policy. The chosen gains
go into a residual's config (``formation-marl train ppo --residual --expert-lam1 ...``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from typing import Any, Dict, List, Optional

import numpy as np
from tqdm.auto import tqdm

from baselines.checkpoints import build_mlp, save_mlp_checkpoint
from formation_marl import __version__
from formation_marl.controller import ExpertGains
from formation_marl.io import atomic_write_text
from formation_marl.prediction import EXPERT_LAWS
from formation_marl.validation import is_real_number
from train.common.shell import ConfigError, RunFolder, Trainer, check_integers, check_numbers, check_ring_sizes
from train.data.collect import FRENET_LAYOUT
from train.data.family import (
    FAMILIES,
    START_ROUNDS,
    TrainingScenario,
    alternating_radii_scenarios,
    formations_and_rings,
)
from train.data.scoring import PAPER_GAINS, RolloutJob, law_outcome, score_row

__all__ = ["GainsConfig", "GAINS_TRAINER", "fit_gains", "training_formations", "GAINS_FILE"]

GAINS_FILE = "gains.json"
GAIN_NAMES = ("lam1", "lam2", "mu")


@dataclass
class GainsConfig:
    """One gain fit. Every field can be set in a ``--config`` JSON file or by its flag."""

    family: str = "small"
    """The training family whose first ``formations`` formations are scored (``small``: N 3 to 12)."""
    formations: int = 30
    """How many of the family's formations (its training block, never an evaluation formation)."""
    large_agent_counts: List[int] = field(default_factory=lambda: [24, 64, 200])
    """One ring of each size is added (``train.data.family.sized_scenarios``, near-ring starts)."""
    alternating_formations: int = 0
    """Formations whose radii alternate between a low and a high level
    (``train.data.family.alternating_radii_scenarios``, random starts) added to the scored ones."""
    episodes: int = 4
    """Starts per formation."""
    horizon: int = 300
    """Control steps per episode."""
    seed: int = 0
    """Seeds the starts."""
    law: str = "predictive-expert"
    """The law whose gains are fitted: ``expert`` or ``predictive-expert``."""
    lam1_values: List[float] = field(default_factory=lambda: [1.0, 1.5, 2.0, 3.0])
    """Candidate values of λ1 (every combination with the other lists is scored)."""
    lam2_values: List[float] = field(default_factory=lambda: [0.5, 1.0, 1.5, 2.0])
    """Candidate values of λ2."""
    mu_values: List[float] = field(default_factory=lambda: [0.5, 0.7, 1.0, 1.5])
    """Candidate values of μ."""
    sigma: float = -1.0
    """The exponent σ, kept fixed."""
    min_zero_ratio: float = 2.0
    """A start counts where the zero policy's error is at least this many times the paper's law's."""
    min_formation_score: Optional[float] = None
    """Pass over candidates whose lowest training formation scores below this (1: never worse than the
    paper's gains on any training formation); None: no floor."""
    max_wound_ratio: Optional[float] = None
    """Pass over candidates whose training starts end wound (winding number other than 1) more often than this
    times the paper's law's (0.5: at most half as often); None: no limit."""
    workers: int = 1
    """Processes that score candidates side by side (the result does not depend on it)."""

    def validate(self) -> GainsConfig:
        """Check every field; :class:`ConfigError` naming the first bad one."""
        if self.family not in FAMILIES:
            raise ConfigError(f"unknown training family {self.family!r}; known families: {', '.join(FAMILIES)}")
        check_integers(self, ("formations", "episodes", "horizon", "workers"), 1)
        check_integers(self, ("seed", "alternating_formations"), 0)
        check_ring_sizes(self, "large_agent_counts")
        check_numbers(self, (("sigma", -math.inf, math.inf), ("min_zero_ratio", 1.0, math.inf)))
        if self.max_wound_ratio is not None and (not is_real_number(self.max_wound_ratio)
                                                 or not 0.0 <= self.max_wound_ratio < math.inf):
            raise ConfigError(f"max_wound_ratio must be a number >= 0 or null, got {self.max_wound_ratio!r}")
        if self.min_formation_score is not None and (not is_real_number(self.min_formation_score)
                                                     or not math.isfinite(self.min_formation_score)):
            raise ConfigError(f"min_formation_score must be a number or null, got {self.min_formation_score!r}")
        if self.law not in EXPERT_LAWS:
            raise ConfigError(f"law must be one of {list(EXPERT_LAWS)}, got {self.law!r}")
        for name in ("lam1_values", "lam2_values", "mu_values"):
            values = getattr(self, name)
            if not isinstance(values, (list, tuple)) or not values or not all(
                isinstance(value, (int, float)) and not isinstance(value, bool) and 0 < value < math.inf for value in values
            ):
                raise ConfigError(f"{name} must be a non-empty list of numbers > 0, got {values!r}")
            setattr(self, name, sorted({float(value) for value in values}))
        return self

    def candidates(self) -> List[ExpertGains]:
        """Every combination of the candidate values, in a fixed order."""
        return [ExpertGains(lam1=lam1, lam2=lam2, mu=mu, sigma=self.sigma)
                for lam1, lam2, mu in itertools.product(self.lam1_values, self.lam2_values, self.mu_values)]


def training_formations(config: GainsConfig) -> List[TrainingScenario]:
    """The scored formations: the family's first ``formations``, one ring of each large size, then the
    alternating-radii formations."""
    return (formations_and_rings(config.family, config.formations, config.large_agent_counts)
            + alternating_radii_scenarios(config.alternating_formations))


class NoCandidate(ConfigError):
    """No candidate meets the configured limits; ``report`` holds every candidate's figures all the same."""

    def __init__(self, message: str, report: Dict[str, Any]):
        super().__init__(message)
        self.report = report


def fit_gains(config: GainsConfig, show_progress: bool = True) -> Dict[str, Any]:
    """Score every candidate; the report written to ``gains.json`` (see the module doc)."""
    config.validate()
    started = time.time()
    scenarios = training_formations(config)
    candidates = config.candidates()
    arguments = (config.horizon, config.episodes, config.seed, START_ROUNDS["gains"])
    jobs: List[RolloutJob] = []
    for scenario in scenarios:
        jobs.append((scenario, None, "expert", *arguments))
        jobs.append((scenario, PAPER_GAINS, "expert", *arguments))
    for gains in candidates:
        jobs.extend((scenario, gains, config.law, *arguments) for scenario in scenarios)
    pool = get_context("spawn").Pool(config.workers) if config.workers > 1 else contextlib.nullcontext()
    with tqdm(total=len(jobs), desc="gains", unit="rollout", disable=not show_progress) as bar, pool as workers:
        results = []
        for outcome in (workers.imap(law_outcome, jobs) if workers is not None else map(law_outcome, jobs)):
            results.append(outcome)
            bar.update(1)
    count = len(scenarios)
    zero = np.stack([outcome.errors for outcome in results[0:2 * count:2]])
    reference = np.stack([outcome.errors for outcome in results[1:2 * count:2]])
    paper_wound = float(np.mean([outcome.wound for outcome in results[1:2 * count:2]]))
    rows = []
    for index, gains in enumerate(candidates):
        row = score_row(results[2 * count + index * count: 2 * count + (index + 1) * count], reference, zero, scenarios,
                        config.min_zero_ratio)
        rows.append({"gains": asdict(gains), **row})
    kept = zero >= config.min_zero_ratio * reference
    report = {
        "version": 1,
        "law": config.law,
        "dt": float(scenarios[0].env_config(config.horizon).dt),
        "best": None,
        "best_objective": None,
        "best_wound_fraction": None,
        "paper_gains": asdict(PAPER_GAINS),
        "paper_wound_fraction": paper_wound,
        "candidates": rows,
        "formations": [{"name": s.name, "num_agents": s.formation.num_agents, "target": s.target,
                        "kept_starts": int(kept[i].sum())} for i, s in enumerate(scenarios)],
        "config": asdict(config),
        "seconds": time.time() - started,
        "package_version": __version__,
    }
    valid = [row for row in rows if row["objective"] is not None]
    if not valid:
        raise NoCandidate(f"no formation has a start where the zero policy's error is {config.min_zero_ratio} times "
                          "the paper's law's: lower min_zero_ratio", report)
    if config.min_formation_score is not None:
        valid = [row for row in valid if row["lowest_formation_score"] >= config.min_formation_score]
        if not valid:
            raise NoCandidate(f"no candidate scores at least min_formation_score {config.min_formation_score} on every "
                              "training formation: lower it or widen the grid", report)
    if config.max_wound_ratio is not None:
        limit = config.max_wound_ratio * paper_wound
        valid = [row for row in valid if row["wound_fraction"] <= limit]
        if not valid:
            raise NoCandidate(f"no candidate ends wound on at most {config.max_wound_ratio} times the paper's gains' "
                              f"fraction of training starts ({paper_wound:.3f}) while meeting the other limits: raise "
                              "max_wound_ratio or widen the grid", report)
    best = max(valid, key=lambda row: row["objective"])
    report.update(best=best["gains"], best_objective=best["objective"], best_wound_fraction=best["wound_fraction"])
    return report


def write_fitted_policy(path: str, report: Dict[str, Any]) -> None:
    """The fitted law as a residual checkpoint whose correction is exactly zero."""
    import torch

    network = build_mlp(FRENET_LAYOUT.size, [1])
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.zero_()
    law = report["law"]
    save_mlp_checkpoint(path, network, FRENET_LAYOUT.size, [1],
                        extra={"algorithm": "fitted-gains", "gains_report": GAINS_FILE, "package_version": __version__},
                        residual={"gate_scale": 1.0, "expert_gains": report["best"], "law": law,
                                  "dt": report["dt"] if law == "predictive-expert" else None})


def _run(config: GainsConfig, folder: RunFolder, resume: bool, show_progress: bool) -> str:
    if resume and _finished(folder):
        print(f"{folder.path} holds a finished gain fit")
        return folder.file("policy.pt")
    try:
        report = fit_gains(config, show_progress)
    except NoCandidate as problem:
        # The rollouts are the expensive part: keep their figures so the limits can be chosen from them.
        atomic_write_text(folder.file(GAINS_FILE), json.dumps(problem.report, indent=1) + "\n")
        raise
    atomic_write_text(folder.file(GAINS_FILE), json.dumps(report, indent=1) + "\n")
    write_fitted_policy(folder.file("policy.pt"), report)
    best = report["best"]
    paper = [row["objective"] for row in report["candidates"] if _same(row["gains"], report["paper_gains"])]
    print(f"best {config.law} gains: lam1 {best['lam1']:g}, lam2 {best['lam2']:g}, mu {best['mu']:g} "
          f"(objective {report['best_objective']:.3f}"
          + (f"; the paper's gains under this law: {paper[0]:.3f}" if paper else "")
          + f"; wound on {report['best_wound_fraction']:.3f} of the training starts, the paper's law on "
          f"{report['paper_wound_fraction']:.3f})")
    return folder.file("policy.pt")


def _same(first: Dict[str, float], second: Dict[str, float]) -> bool:
    return all(math.isclose(first[name], second[name]) for name in (*GAIN_NAMES, "sigma"))


def _finished(folder: RunFolder) -> bool:
    return os.path.isfile(folder.file(GAINS_FILE)) and os.path.isfile(folder.file("policy.pt"))


GAINS_TRAINER = Trainer(
    "gains", GainsConfig,
    "The paper's law (plain or predictive) with λ1, λ2, μ fitted on training formations by a grid search.",
    _run, (GAINS_FILE, "policy.pt"),
)
