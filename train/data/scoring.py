"""Scoring learners on training formations: the evaluation's per-start score (one formula,
:func:`formation_marl.metrics.log_scores`) against the paper's law, from training starts.

Used by the gain fit (its objective) and by snapshot selection (PPO's snapshots, DAgger's rounds);
never on the evaluation suite's formations or starts.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from tqdm.auto import tqdm

from baselines import LimitCycleExpert, ZeroPolicy
from formation_marl.controller import ExpertGains
from formation_marl.metrics import log_scores
from formation_marl.prediction import DEFAULT_LEAD
from train.data.collect import ClosedLoopOutcome, closed_loop_outcomes, scenario_simulator
from train.data.family import TrainingScenario

__all__ = ["RolloutJob", "law_outcome", "formation_scores", "score_row", "score_learners", "PAPER_GAINS"]

PAPER_GAINS = ExpertGains()


# One rollout job: the scenario, the law's gains (None: the zero policy), the law, then the
# horizon, episodes, seed and start round of train.data.collect.closed_loop_outcomes.
RolloutJob = Tuple[TrainingScenario, Optional[ExpertGains], str, int, int, int, int]


def law_outcome(job: RolloutJob, lead: float = DEFAULT_LEAD) -> ClosedLoopOutcome:
    """The ``(episodes,)`` time-mean formation errors and final winding numbers of one law (the
    zero policy when ``gains`` is None); ``lead``: how many control periods ahead the predictive law
    predicts."""
    scenario, gains, law, horizon, episodes, seed, round_index = job
    probe = scenario_simulator(scenario, horizon, 1)
    if gains is None:
        policy: Any = ZeroPolicy(probe)
    elif law == "predictive-expert":
        policy = LimitCycleExpert(probe, lam1=gains.lam1, lam2=gains.lam2, mu=gains.mu, sigma=gains.sigma,
                                  predictive=True, lead=lead)
    else:
        policy = LimitCycleExpert(probe, lam1=gains.lam1, lam2=gains.lam2, mu=gains.mu, sigma=gains.sigma)
    return closed_loop_outcomes(scenario, horizon, episodes, seed, round_index, policy.act)


def formation_scores(errors: np.ndarray, reference: np.ndarray, zero: np.ndarray, min_zero_ratio: float) -> np.ndarray:
    """Per-formation mean score ``(F,)`` of ``errors`` ``(F, K)`` against the reference law's,
    over the starts where ``zero >= min_zero_ratio · reference``; NaN for a formation with none."""
    scores = np.full(errors.shape[0], np.nan)
    for index in range(errors.shape[0]):
        usable = zero[index] >= min_zero_ratio * reference[index]
        kept = log_scores(errors[index][usable], reference[index][usable], zero[index][usable])
        kept = kept[np.isfinite(kept)]
        if kept.size:
            scores[index] = float(np.mean(kept))
    return scores


def score_row(outcomes: Sequence[ClosedLoopOutcome], reference: np.ndarray, zero: np.ndarray,
              scenarios: Sequence[TrainingScenario], min_zero_ratio: float) -> Dict[str, Any]:
    """One law's figures from its outcomes on ``scenarios`` (one per formation): the objective (the mean
    of :func:`formation_scores`), its lowest formation, every formation's score and the wound fraction."""
    errors = np.stack([outcome.errors for outcome in outcomes])
    per_formation = formation_scores(errors, reference, zero, min_zero_ratio)
    scored = np.isfinite(per_formation)
    lowest = int(np.nanargmin(per_formation)) if scored.any() else None
    return {
        "objective": float(np.mean(per_formation[scored])) if scored.any() else None,
        "lowest_formation": None if lowest is None else scenarios[lowest].name,
        "lowest_formation_score": None if lowest is None else float(per_formation[lowest]),
        "formation_scores": [None if not math.isfinite(value) else float(value) for value in per_formation],
        "wound_fraction": float(np.mean([outcome.wound for outcome in outcomes])),
    }


def score_learners(learners: Sequence[Callable[[np.ndarray], np.ndarray]], scenarios: Sequence[TrainingScenario],
                   horizon: int, episodes: int, seed: int, round_index: int, min_zero_ratio: float = 2.0,
                   show_progress: bool = False) -> Tuple[List[Dict[str, Any]], float]:
    """:func:`score_row` of each learner (``observations (B, N, obs_dim) -> actions``) against the
    paper's law on ``scenarios`` from the starts of ``seed`` and ``round_index``, and the paper's
    law's wound fraction there: the fit's figures for any policy."""
    arguments = (horizon, episodes, seed, round_index)
    with tqdm(total=len(scenarios) * (2 + len(learners)), desc="scoring", unit="rollout",
              disable=not show_progress) as bar:
        zero, reference, paper_wound = [], [], []
        for scenario in scenarios:
            zero.append(law_outcome((scenario, None, "expert", *arguments)).errors)
            paper = law_outcome((scenario, PAPER_GAINS, "expert", *arguments))
            reference.append(paper.errors)
            paper_wound.append(paper.wound)
            bar.update(2)
        rows = []
        for learner in learners:
            outcomes = []
            for scenario in scenarios:
                outcomes.append(closed_loop_outcomes(scenario, *arguments, learner))
                bar.update(1)
            rows.append(score_row(outcomes, np.stack(reference), np.stack(zero), scenarios, min_zero_ratio))
    return rows, float(np.mean(paper_wound))
