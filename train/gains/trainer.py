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
go into a residual's config (``formation-marl train ppo --residual-gate-scale 0.02 --law-lam1 ...``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import asdict
from multiprocessing import get_context
from typing import Any, Dict, List

import numpy as np
from tqdm.auto import tqdm

from baselines.networks import build_mlp
from formation_marl import __version__
from formation_marl.io import atomic_write_text
from train.common.export import policy_metadata, write_policy
from train.common.shell import ConfigError, RunFolder, Trainer
from train.data.collect import FRENET_LAYOUT
from train.data.family import (
    START_ROUNDS,
    TrainingScenario,
    scored_training_formations,
)
from train.data.scoring import PAPER_GAINS, RolloutJob, law_outcome, score_row
from train.gains.config import GainsConfig

__all__ = ["GainsConfig", "GAINS_TRAINER", "fit_gains", "training_formations", "GAINS_FILE"]

GAINS_FILE = "gains.json"
GAIN_NAMES = ("lam1", "lam2", "mu")


def training_formations(config: GainsConfig) -> List[TrainingScenario]:
    """The scored formations: the family's first ``formations``, one ring of each large size, then the
    alternating-radii formations."""
    return scored_training_formations(config.family, config.formations, config.large_agent_counts,
                                      config.alternating_formations)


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


def write_fitted_policy(path: str, report: Dict[str, Any], config: GainsConfig) -> None:
    """The fitted law as a residual checkpoint whose correction is exactly zero."""
    import torch

    network = build_mlp(FRENET_LAYOUT.size, [1])
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.zero_()
    law = report["law"]
    metadata = policy_metadata("gains", "fitted-gains", f"family-{config.family}", config, gains_report=GAINS_FILE)
    write_policy(path, network, FRENET_LAYOUT.size, [1], "tanh", metadata,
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
    write_fitted_policy(folder.file("policy.pt"), report, config)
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
