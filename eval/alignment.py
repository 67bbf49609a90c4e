"""Does a reward agree with the score? Pairs of policies ordered alike by their return and their score.

For a reward (the env's reward fields) and a ladder of policies, every
policy runs from each task's held-out starts. Per start, each policy has a score (the suite's
``log(Z / P) / log(Z / X)``, :func:`formation_marl.metrics.log_scores`) and a return per
discount ``γ`` (the mean over agents of ``Σ_t γ^t r_t``, the env's reward while the episode
runs). Two policies whose scores on that start differ by at least ``min_score_gap``,
both in the near-expert range, form a pair; the pair **agrees** when the returns order the two as
the scores do. The fraction of pairs that agree, over all tasks and per task, says how far a
learner that maximises that return is pushed toward a better score.

    formation-marl alignment --out results/alignment
    formation-marl alignment --env reward_transform=none --gamma 0.99 1 --out results/alignment-untransformed
"""

from __future__ import annotations

import itertools
import json
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from eval.scores import evaluate_policy
from eval.suite import EvalTask
from formation_marl import EnvConfig
from formation_marl.io import atomic_write_text
from formation_marl.metrics import log_scores

__all__ = [
    "DEFAULT_LADDER",
    "REWARD_FIELDS",
    "RewardSpec",
    "discounted_returns",
    "agreeing_pairs",
    "measure_alignment",
    "write_alignment",
]

# A ladder of built-in policies around the expert: worse (scaled) and better (predictive, fitted gains).
DEFAULT_LADDER = ("zero", "scaled-expert:0.5", "scaled-expert:0.8", "scaled-expert:1.2", "scaled-expert:1.5",
                  "expert", "predictive-expert", "fitted-law", "fitted-law-alternating")
# The EnvConfig fields that define the reward; the others belong to the task.
REWARD_FIELDS = ("reward", "radial_weight", "gap_weight", "rate_weight", "effort_weight", "reward_transform",
                 "reward_log_floor", "termination_reward")


@dataclass(frozen=True)
class RewardSpec:
    """A reward to check: env reward fields and the discounts to measure.

    Attributes:
        env_fields: values of :data:`REWARD_FIELDS` that replace each task's (empty: the env's default).
        gammas: discounts per control step, each in ``(0, 1]``.
    """

    env_fields: Mapping[str, Any] = field(default_factory=dict)
    gammas: Tuple[float, ...] = (0.99, 1.0)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.env_fields) - set(REWARD_FIELDS))
        if unknown:
            raise ValueError(f"env_fields: {unknown} are not reward fields; reward fields: {list(REWARD_FIELDS)}")
        EnvConfig.from_kwargs({"formation": "paper-1", **self.env_fields})
        if not self.gammas or not all(isinstance(g, (int, float)) and 0 < g <= 1 for g in self.gammas):
            raise ValueError(f"gammas must be numbers in (0, 1], got {list(self.gammas)!r}")


def discounted_returns(rewards: np.ndarray, alive: np.ndarray, gamma: float) -> np.ndarray:
    """Per episode ``(K,)``: the mean over agents of ``Σ_t γ^t r_t`` over the steps the episode ran.

    Args:
        rewards: ``(T, K, N)`` per-step rewards; alive: ``(T + 1, K)`` (step ``t`` counts while
            ``alive[t]``).
    """
    running = alive[:-1, :, None]
    weights = float(gamma) ** np.arange(rewards.shape[0])
    return np.einsum("t,tk->k", weights, np.where(running, rewards, 0.0).mean(axis=-1))


def agreeing_pairs(scores: np.ndarray, returns: np.ndarray, min_score_gap: float,
                   score_range: Tuple[float, float]) -> Tuple[int, int]:
    """``(agreeing, pairs)`` over every start and pair of policies.

    Args:
        scores, returns: ``(P, K)`` per policy and start.
        min_score_gap: a pair counts where the two scores differ by at least this.
        score_range: both scores must lie in ``[low, high]`` (the near-expert policies).
    """
    low, high = score_range
    agreeing = pairs = 0
    for first, second in itertools.combinations(range(scores.shape[0]), 2):
        a, b = scores[first], scores[second]
        counted = (np.abs(a - b) >= min_score_gap) & (a >= low) & (a <= high) & (b >= low) & (b <= high)
        counted &= np.isfinite(returns[first]) & np.isfinite(returns[second])
        pairs += int(counted.sum())
        agreeing += int((counted & (np.sign(returns[first] - returns[second]) == np.sign(a - b))).sum())
    return agreeing, pairs


def _with_reward(task: EvalTask, spec: RewardSpec) -> EvalTask:
    # The same id (so the same held-out starts and draws) with the reward fields replaced.
    return EvalTask(task.task_id, task.family, {**task.config, **spec.env_fields}, task.horizon, task.episodes,
                    task.tolerance, task.safety_radius, task.description, task.start_spread)


def measure_alignment(tasks: Sequence[EvalTask], ladder: Sequence[str], spec: RewardSpec,
                      make_policy: Callable[[str, Any, Optional[int]], Any], episodes: Optional[int] = None,
                      min_score_gap: float = 0.02, score_range: Tuple[float, float] = (0.5, 2.0),
                      progress: Optional[Callable[[str, str], None]] = None) -> Dict[str, Any]:
    """The alignment report of ``spec`` over ``tasks`` for the policies of ``ladder``.

    ``make_policy(name, simulator, seed)`` builds each policy (``eval.policies.make_policy``);
    the expert and the zero policy are rolled out too, as the score's references.
    Returns a JSON-ready dict: the spec, the ladder, per task and overall ``{gamma: {agreeing,
    pairs, fraction}}``, and every start's scores and returns.
    """
    if len(ladder) < 2:
        raise ValueError(f"ladder needs at least 2 policies, got {list(ladder)}")
    per_task: Dict[str, Any] = {}
    totals = {gamma: [0, 0] for gamma in spec.gammas}
    for task in tasks:
        variant = _with_reward(task, spec)
        results = {}
        for name in dict.fromkeys(("expert", "zero", *ladder)):
            if progress is not None:
                progress(task.task_id, name)
            results[name] = evaluate_policy(variant, name, lambda simulator, name=name, seed=task.seed: make_policy(
                name, simulator, seed), episodes)
        expert_error = results["expert"].metrics["formation_error"]
        zero_error = results["zero"].metrics["formation_error"]
        scores = np.stack([log_scores(results[name].metrics["formation_error"], expert_error, zero_error)
                           for name in ladder])
        row: Dict[str, Any] = {"scores": {name: scores[i].tolist() for i, name in enumerate(ladder)}, "returns": {}}
        for gamma in spec.gammas:
            returns = np.stack([discounted_returns(results[name].trajectory.rewards, results[name].trajectory.alive, gamma)
                                for name in ladder])
            agreeing, pairs = agreeing_pairs(scores, returns, min_score_gap, score_range)
            totals[gamma][0] += agreeing
            totals[gamma][1] += pairs
            row["returns"][str(gamma)] = {name: returns[i].tolist() for i, name in enumerate(ladder)}
            row[str(gamma)] = _fraction(agreeing, pairs)
        per_task[task.task_id] = row
    return {
        "reward": {"env_fields": dict(spec.env_fields)},
        "ladder": list(ladder),
        "min_score_gap": min_score_gap,
        "score_range": list(score_range),
        "overall": {str(gamma): _fraction(*totals[gamma]) for gamma in spec.gammas},
        "tasks": per_task,
    }


def _fraction(agreeing: int, pairs: int) -> Dict[str, Any]:
    return {"agreeing": agreeing, "pairs": pairs, "fraction": agreeing / pairs if pairs else None}


def _percent(cell: Mapping[str, Any]) -> str:
    return "–" if cell["fraction"] is None else f"{100 * cell['fraction']:.1f}% of {cell['pairs']}"


def alignment_markdown(report: Mapping[str, Any]) -> str:
    """The report as a Markdown page: the reward, then pairs ordered as the score, overall and per task."""
    gammas = list(report["overall"])
    reward = report["reward"]
    fields = ", ".join(f"{key}={value}" for key, value in reward["env_fields"].items()) or "the env's default"
    lines = [
        "# Reward alignment",
        "",
        f"Reward: {fields}.",
        f"Ladder: {', '.join(f'`{name}`' for name in report['ladder'])}. A pair: two policies on one start, scores "
        f"at least {report['min_score_gap']} apart, both in [{report['score_range'][0]}, {report['score_range'][1]}].",
        "",
        "| task | " + " | ".join(f"γ = {gamma}" for gamma in gammas) + " |",
        "|---|" + "---|" * len(gammas),
        "| **all tasks** | " + " | ".join(f"**{_percent(report['overall'][gamma])}**" for gamma in gammas) + " |",
    ]
    for task_id, row in report["tasks"].items():
        lines.append(f"| {task_id} | " + " | ".join(_percent(row[gamma]) for gamma in gammas) + " |")
    return "\n".join(lines) + "\n"


def write_alignment(report: Mapping[str, Any], out: str) -> List[str]:
    """``alignment.json`` and ``alignment.md`` in ``out`` (written atomically); returns their paths."""
    os.makedirs(out, exist_ok=True)
    paths = [os.path.join(out, "alignment.json"), os.path.join(out, "alignment.md")]
    atomic_write_text(paths[0], json.dumps(report, indent=1) + "\n")
    atomic_write_text(paths[1], alignment_markdown(report))
    return paths
