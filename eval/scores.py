"""Scores against the expert, aggregates with stratified bootstrap intervals, and the report files.

Per task and evaluation start ``e`` (the same starts for every policy), with ``P_e``, ``X_e``
and ``Z_e`` the episode formation errors (:func:`formation_marl.metrics.episode_metrics`,
time-mean of ``E``) of the policy, the expert and the zero-action policy:

* ratio to the expert: ``mean_e P_e / mean_e X_e`` (1 = as good as the expert, lower is better);
* expert-normalised score per start: ``s_e = (Z_e - P_e) / (Z_e - X_e)`` — exactly 1 for the
  expert and exactly 0 for the zero policy on every start, by construction; the task score is
  ``mean_e s_e``. Starts where the zero policy is not worse than the expert
  (``Z_e - X_e <= 1e-9``) have no defined score and are left out (counted in the report).

Aggregates over tasks and starts: the mean (of per-task means, each task weighted equally)
and the interquartile mean (IQM: mean of the middle 50% of all scores) with 95% percentile
confidence intervals from a stratified bootstrap (starts resampled with replacement within
each task, ``scipy.stats.bootstrap`` with one sample per task, seeded).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np
from scipy import stats

from eval.rollout import Trajectory, rollout
from eval.suite import EvalTask
from formation_marl.io import atomic_write_text
from formation_marl.metrics import episode_metrics, formation_error, formation_errors

__all__ = [
    "PolicyResult",
    "evaluate_policy",
    "normalized_scores",
    "interquartile_mean",
    "aggregate",
    "build_report",
    "write_report",
    "atomic_write_text",
    "SCORE_KEYS",
]

DENOMINATOR_FLOOR = 1e-9
SCORE_KEYS = (
    "formation_error",
    "final_error",
    "ratio_to_expert",
    "normalized_score",
    "convergence_time_median",
    "converged_fraction",
    "wound_fraction",
    "min_distance",
    "collision_fraction",
    "control_effort",
    "terminated_fraction",
)


@dataclass
class PolicyResult:
    """One policy on one task.

    Attributes:
        task: the task; policy: the policy's name or path.
        metrics: per-episode arrays ``(K,)`` from :func:`episode_metrics`, plus ``terminated``.
        step_errors: formation error ``E`` per recorded step, ``(T + 1, K)``.
        trajectory: the rollout (kept for plots).
        seconds: wall time of rollout and metrics.
    """

    task: EvalTask
    policy: str
    metrics: Dict[str, np.ndarray]
    step_errors: np.ndarray
    trajectory: Trajectory
    seconds: float = 0.0
    extra: Dict[str, Any] = field(default_factory=dict)


def evaluate_policy(
    task: EvalTask,
    policy_name: str,
    policy_factory: Callable[[Any], Any],
    episodes: Optional[int] = None,
    horizon: Optional[int] = None,
    progress: Optional[Callable[[int], None]] = None,
) -> PolicyResult:
    """Roll out ``policy_factory(simulator)`` on the task's fixed starts and compute its metrics."""
    started = time.perf_counter()
    trajectory = rollout(task, policy_factory, episodes, horizon, progress)
    spec = task.spec
    errors = formation_errors(
        trajectory.positions, trajectory.velocities, trajectory.target_positions, trajectory.target_velocities, spec
    )
    step_errors = formation_error(errors, spec)
    metrics = episode_metrics(
        trajectory.positions,
        trajectory.velocities,
        trajectory.target_positions,
        trajectory.target_velocities,
        trajectory.actions,
        spec,
        trajectory.dt,
        tolerance=task.tolerance,
        safety_radius=task.safety_radius,
        step_errors=step_errors,
    )
    metrics["terminated"] = ~trajectory.alive[-1]
    return PolicyResult(task, policy_name, metrics, step_errors, trajectory, time.perf_counter() - started)


def normalized_scores(policy_error: np.ndarray, expert_error: np.ndarray, zero_error: np.ndarray) -> np.ndarray:
    """Per-start score ``(Z - P) / (Z - X)``, shape ``(K,)``; NaN where ``Z - X <= 1e-9``."""
    policy_error, expert_error, zero_error = (np.asarray(a, dtype=np.float64) for a in (policy_error, expert_error, zero_error))
    denominator = zero_error - expert_error
    valid = denominator > DENOMINATOR_FLOOR
    scores = np.full(policy_error.shape, np.nan)
    scores[valid] = (zero_error[valid] - policy_error[valid]) / denominator[valid]
    return scores


def interquartile_mean(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Mean of the middle 50% of ``values`` along ``axis`` (``scipy.stats.trim_mean`` at 25%)."""
    return stats.trim_mean(values, 0.25, axis=axis)


def _interval(samples: Sequence[np.ndarray], statistic: Callable, seed: int, resamples: int) -> Dict[str, float]:
    value = float(statistic(*samples, axis=-1))
    if all(np.ptp(sample) == 0 for sample in samples):
        # Constant scores (the expert's 1, the zero policy's 0): the interval is the point.
        return {"value": value, "ci_low": value, "ci_high": value}
    result = stats.bootstrap(
        tuple(samples),
        statistic,
        n_resamples=resamples,
        confidence_level=0.95,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    interval = result.confidence_interval
    return {"value": value, "ci_low": float(interval.low), "ci_high": float(interval.high)}


def aggregate(scores_by_task: Mapping[str, np.ndarray], seed: int = 0, resamples: int = 2000) -> Dict[str, Dict[str, float]]:
    """IQM and mean of per-start scores over tasks, with 95% stratified bootstrap intervals.

    Args:
        scores_by_task: task id → scores ``(K_task,)``; NaN entries are dropped.
        seed: seeds the bootstrap; resamples: bootstrap resamples.

    Returns:
        ``{"iqm": {"value", "ci_low", "ci_high"}, "mean": {...}, "num_scores": n}``; the mean
        weights every task equally (mean of task means).
    """
    samples = [np.asarray(s, dtype=np.float64)[np.isfinite(s)] for s in scores_by_task.values()]
    samples = [s for s in samples if s.size]
    if not samples:
        nan = {"value": math.nan, "ci_low": math.nan, "ci_high": math.nan}
        return {"iqm": dict(nan), "mean": dict(nan), "num_scores": 0}
    # scipy's bootstrap needs >= 2 observations per sample; a single start is repeated (no spread).
    samples = [s if s.size > 1 else np.repeat(s, 2) for s in samples]

    def pooled_iqm(*task_samples: np.ndarray, axis: int = -1) -> np.ndarray:
        return interquartile_mean(np.concatenate(task_samples, axis=axis), axis=axis)

    def mean_of_task_means(*task_samples: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean([np.mean(s, axis=axis) for s in task_samples], axis=0)

    return {
        "iqm": _interval(samples, pooled_iqm, seed, resamples),
        "mean": _interval(samples, mean_of_task_means, seed + 1, resamples),
        "num_scores": int(sum(s.size for s in samples)),
    }


def _finite_or_none(value: float) -> Optional[float]:
    return None if value is None or not math.isfinite(value) else float(value)


def _policy_summary(result: PolicyResult, expert: PolicyResult, zero: PolicyResult) -> Dict[str, Any]:
    metrics = result.metrics
    scores = normalized_scores(metrics["formation_error"], expert.metrics["formation_error"], zero.metrics["formation_error"])
    convergence = metrics["convergence_time"]
    converged = np.isfinite(convergence)
    expert_mean = float(np.mean(expert.metrics["formation_error"]))
    return {
        "formation_error": float(np.mean(metrics["formation_error"])),
        "final_error": float(np.mean(metrics["final_error"])),
        "ratio_to_expert": _finite_or_none(float(np.mean(metrics["formation_error"])) / expert_mean)
        if expert_mean > 0
        else None,
        "normalized_score": _finite_or_none(float(np.nanmean(scores))) if np.isfinite(scores).any() else None,
        "convergence_time_median": _finite_or_none(float(np.median(convergence[converged]))) if converged.any() else None,
        "converged_fraction": float(converged.mean()),
        "wound_fraction": float(np.mean(metrics["winding_number"] != 1)),
        "min_distance": float(np.min(metrics["min_distance"])),
        "collision_fraction": float(np.mean(metrics["collided"])),
        "control_effort": float(np.mean(metrics["control_effort"])),
        "terminated_fraction": float(np.mean(metrics["terminated"])),
        "undefined_scores": int(np.sum(~np.isfinite(scores))),
        "seconds": round(result.seconds, 3),
        "per_episode": {
            "formation_error": metrics["formation_error"].tolist(),
            "normalized_score": [_finite_or_none(s) for s in scores.tolist()],
            "convergence_time": [_finite_or_none(t) for t in convergence.tolist()],
            "min_distance": metrics["min_distance"].tolist(),
            "winding_number": metrics["winding_number"].tolist(),
        },
    }


def build_report(
    results: Mapping[str, Mapping[str, PolicyResult]],
    policies: Sequence[str],
    seed: int,
    resamples: int = 2000,
    extra: Optional[Mapping[str, Any]] = None,
) -> Dict[str, Any]:
    """The ``scores.json`` document.

    Args:
        results: task id → policy name → result; every task must include ``expert`` and ``zero``.
        policies: the policies to report, in order.
        seed: seeds the bootstrap.

    Returns:
        ``{"version", "score_definition", "seed", "tasks": {task: {"num_agents", "episodes",
        "horizon", "description", "policies": {policy: summary}}}, "aggregate": {policy:
        {"iqm", "mean", "num_scores", "ratio_to_expert_median"}}, ...extra}``; summaries have
        the keys of :data:`SCORE_KEYS` (plus ``per_episode``).
    """
    tasks: Dict[str, Any] = {}
    scores_by_policy: Dict[str, Dict[str, np.ndarray]] = {name: {} for name in policies}
    ratios_by_policy: Dict[str, List[float]] = {name: [] for name in policies}
    for task_id, by_policy in results.items():
        expert, zero = by_policy["expert"], by_policy["zero"]
        summaries = {}
        for name in policies:
            summary = _policy_summary(by_policy[name], expert, zero)
            summaries[name] = summary
            scores_by_policy[name][task_id] = np.array(
                [np.nan if s is None else s for s in summary["per_episode"]["normalized_score"]]
            )
            if summary["ratio_to_expert"] is not None:
                ratios_by_policy[name].append(summary["ratio_to_expert"])
        any_result = expert
        tasks[task_id] = {
            "description": any_result.task.description,
            "family": any_result.task.family,
            "num_agents": any_result.task.num_agents,
            "episodes": int(any_result.step_errors.shape[1]),
            "horizon": int(any_result.step_errors.shape[0] - 1),
            "dt": any_result.trajectory.dt,
            "policies": summaries,
        }
    aggregates = {}
    for index, name in enumerate(policies):
        summary = aggregate(scores_by_policy[name], seed=seed + 10 * index, resamples=resamples)
        ratios = ratios_by_policy[name]
        summary["ratio_to_expert_median"] = float(np.median(ratios)) if ratios else None
        aggregates[name] = summary
    report = {
        "version": 1,
        "score_definition": "normalized_score = (E_zero - E_policy) / (E_zero - E_expert) per start; "
        "E = time-mean formation error (docs/evaluation.md)",
        "seed": seed,
        "bootstrap_resamples": resamples,
        "policies": list(policies),
        "tasks": tasks,
        "aggregate": aggregates,
    }
    report.update(extra or {})
    return report


def _format_interval(entry: Mapping[str, float]) -> str:
    if entry["value"] is None or not math.isfinite(entry["value"]):
        return "n/a"
    return f"{entry['value']:.3f} [{entry['ci_low']:.3f}, {entry['ci_high']:.3f}]"


def _format_number(value: Optional[float], digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def markdown_report(report: Mapping[str, Any]) -> str:
    """The ``scores.md`` tables: aggregates, then one row per task and policy."""
    lines = [
        "# formation-marl evaluation",
        "",
        "Expert-normalised score: 0 = zero-action policy, 1 = limit-cycle expert, per start; "
        "IQM and mean over tasks x starts with 95% stratified bootstrap CIs.",
        "",
        "| policy | IQM score [95% CI] | mean score [95% CI] | median error ratio to expert | scores |",
        "|---|---|---|---|---|",
    ]
    for name, entry in report["aggregate"].items():
        lines.append(
            f"| {name} | {_format_interval(entry['iqm'])} | {_format_interval(entry['mean'])} | "
            f"{_format_number(entry['ratio_to_expert_median'])} | {entry['num_scores']} |"
        )
    lines += [
        "",
        "| task | N | policy | formation error | ratio to expert | score | converged | wound | "
        "min distance | collisions | effort |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task_id, task in report["tasks"].items():
        for name, summary in task["policies"].items():
            lines.append(
                f"| {task_id} | {task['num_agents']} | {name} | {summary['formation_error']:.4f} | "
                f"{_format_number(summary['ratio_to_expert'], 2)} | {_format_number(summary['normalized_score'])} | "
                f"{summary['converged_fraction']:.2f} | {summary['wound_fraction']:.2f} | "
                f"{summary['min_distance']:.3f} | {summary['collision_fraction']:.2f} | {summary['control_effort']:.3g} |"
            )
    return "\n".join(lines) + "\n"


def _json_safe(value: Any) -> Any:
    """Plain JSON values: numpy scalars to Python, non-finite floats to ``None``."""
    if isinstance(value, Mapping):
        return {str(key): _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def write_report(report: Mapping[str, Any], out_dir: str) -> Dict[str, str]:
    """Write ``scores.json`` and ``scores.md`` into ``out_dir`` atomically; returns their paths.

    Both texts are rendered before either file is replaced, so a report that cannot be
    serialised or rendered leaves the previous pair untouched.
    """
    json_path = os.path.join(out_dir, "scores.json")
    markdown_path = os.path.join(out_dir, "scores.md")
    report = _json_safe(report)
    json_text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    markdown_text = markdown_report(report)
    atomic_write_text(json_path, json_text)
    atomic_write_text(markdown_path, markdown_text)
    return {"json": json_path, "markdown": markdown_path}
