"""Scores against the expert, aggregates with stratified bootstrap intervals, and the report files.

Per task and evaluation start ``e`` (the same starts for every policy), with ``P_e``, ``X_e``
and ``Z_e`` the episode formation errors (:func:`formation_marl.metrics.episode_metrics`,
time-mean of ``E``) of the policy, the expert and the zero-action policy:

* **score** (the headline, per start): ``s_e = log(Z_e / P_e) / log(Z_e / X_e)`` — exactly 1
  for the expert and exactly 0 for the zero policy on every start, increasing as ``P_e``
  falls, and equal steps for equal error ratios: halving the error adds
  ``log 2 / log(Z_e / X_e)`` wherever it starts from. Undefined (NaN, counted as
  ``undefined_scores``) where the zero policy is not worse than the expert
  (``log(Z_e / X_e) <= 1e-9``) or an error is not a positive finite number (``P_e <= 0``).
  The task score is the mean over its starts.
* **error ratio to the expert**: the geometric mean over starts of ``P_e / X_e`` with a 95%
  bootstrap interval (1 = the expert, lower is better), and the same of the final errors
  (mean ``E`` over the last tenth of the steps): the **final-error ratio**, the steady-state
  precision beside the converged fraction.
* **linear score** (per start): ``(Z_e - P_e) / (Z_e - X_e)``, undefined where
  ``Z_e - X_e <= 1e-9``. It saturates near 1 for any policy that converges, because the
  zero policy drifts far away; it is reported for comparison with version-1 reports.

Aggregates over tasks and starts: the mean (of per-task means, each task weighted equally)
and the interquartile mean (IQM: mean of the middle 50% of all scores) with 95% percentile
confidence intervals from a stratified bootstrap (starts resampled with replacement within
each task, ``scipy.stats.bootstrap`` with one sample per task); the ratios' geometric mean
weights every task equally too (the exponential of the mean of per-task mean logs). Each
policy's bootstraps are seeded by :func:`policy_seed` from the run's seed and the policy's
own name, so its intervals are the same whichever other policies share the run.

``scores.json`` is version :data:`REPORT_VERSION`; :func:`load_report` reads it and refuses
other versions with :class:`ReportVersionError`.
"""

from __future__ import annotations

import functools
import math
import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
from scipy import stats

from eval.rollout import Trajectory, rollout
from eval.suite import EvalTask
from formation_marl.failures import failure_steps, surviving_formation
from formation_marl.io import atomic_write_text
from formation_marl.metrics import episode_metrics, formation_error, formation_errors, log_scores, winding_number

__all__ = [
    "PolicyResult",
    "ReportVersionError",
    "evaluate_policy",
    "log_scores",
    "linear_scores",
    "expert_ratios",
    "geometric_mean",
    "interquartile_mean",
    "aggregate",
    "build_report",
    "policy_seed",
    "atomic_write_text",
    "REPORT_VERSION",
    "SCORE_KEYS",
]

REPORT_VERSION = 2
# Below this the expert is no better than doing nothing on a start, and the score would
# divide by (almost) nothing.
DENOMINATOR_FLOOR = 1e-9
SCORE_DEFINITION = (
    "score = log(E_zero / E_policy) / log(E_zero / E_expert) per start (1 = expert, 0 = zero policy); "
    "linear_score = (E_zero - E_policy) / (E_zero - E_expert); error_ratio and final_error_ratio = "
    "geometric mean over starts of E_policy / E_expert for the time-mean and the final formation error "
    "(docs/evaluation.md)"
)
SCORE_KEYS = (
    "formation_error",
    "final_error",
    "score",
    "linear_score",
    "error_ratio",
    "final_error_ratio",
    "convergence_time_median",
    "converged_fraction",
    "wound_fraction",
    "min_distance",
    "collision_fraction",
    "control_effort",
    "terminated_fraction",
    "undefined_scores",
    "undefined_linear_scores",
)


class ReportVersionError(ValueError):
    """A ``scores.json`` of another version than :data:`REPORT_VERSION` (the message names the file)."""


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
    failures = failure_steps(task.env_config().agent_failures, trajectory.dt)
    if failures:
        step_errors, winding, effort = _errors_with_failures(trajectory, spec, failures)
    else:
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
    if failures:
        metrics["winding_number"], metrics["control_effort"] = winding, effort
    metrics["terminated"] = ~trajectory.alive[-1]
    return PolicyResult(task, policy_name, metrics, step_errors, trajectory, time.perf_counter() - started)


def _errors_with_failures(
    trajectory: Trajectory, spec: Any, failures: Sequence[Tuple[int, int]]
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``E`` per recorded step ``(T + 1, K)`` of the running agents against their relinked
    formation (:func:`formation_marl.failures.surviving_formation`), which changes at each
    failure step; the final winding number and the effort of the running agents ``(K,)``."""
    length = trajectory.positions.shape[0]
    step_errors = np.empty(trajectory.positions.shape[:2])
    actions = trajectory.actions.copy()
    failed: List[int] = []
    boundaries = sorted({step for step, _ in failures if step < length}) + [length]
    start = 0
    for boundary in boundaries:
        running, formation = surviving_formation(spec, failed) if failed else (np.arange(spec.num_agents), spec)
        part = slice(start, boundary)
        errors = formation_errors(
            trajectory.positions[part][:, :, running], trajectory.velocities[part][:, :, running],
            trajectory.target_positions[part], trajectory.target_velocities[part], formation,
        )  # fmt: skip
        step_errors[part] = formation_error(errors, formation)
        failed += [agent for step, agent in failures if step == boundary]
        # Action k moves recorded state k to k + 1: from the failure step on, the agent runs no more.
        actions[boundary:, :, failed] = 0.0
        start = boundary
    effort = np.sum(actions[..., running, :] ** 2, axis=-1).mean(axis=-1).mean(axis=0)
    return step_errors, winding_number(errors.gap_next[-1]), effort


def _as_errors(*errors: Any) -> List[np.ndarray]:
    return [np.asarray(error, dtype=np.float64) for error in errors]


def linear_scores(policy_error: Any, expert_error: Any, zero_error: Any) -> np.ndarray:
    """Per-start linear score ``(Z - P) / (Z - X)``, shape ``(K,)``; NaN where ``Z - X <= 1e-9``."""
    policy_error, expert_error, zero_error = _as_errors(policy_error, expert_error, zero_error)
    denominator = zero_error - expert_error
    valid = np.isfinite(policy_error) & (denominator > DENOMINATOR_FLOOR)
    scores = np.full(np.broadcast(policy_error, denominator).shape, np.nan)
    policy_error, zero_error, denominator = np.broadcast_arrays(policy_error, zero_error, denominator)
    scores[valid] = (zero_error[valid] - policy_error[valid]) / denominator[valid]
    return scores


def expert_ratios(policy_error: Any, expert_error: Any) -> np.ndarray:
    """Per-start ``P / X``, shape ``(K,)``; NaN where either error is not a positive finite number."""
    policy_error, expert_error = np.broadcast_arrays(*_as_errors(policy_error, expert_error))
    valid = np.isfinite(policy_error) & np.isfinite(expert_error) & (policy_error > 0) & (expert_error > 0)
    ratios = np.full(policy_error.shape, np.nan)
    ratios[valid] = policy_error[valid] / expert_error[valid]
    return ratios


def interquartile_mean(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Mean of the middle 50% of ``values`` along ``axis`` (``scipy.stats.trim_mean`` at 25%)."""
    return stats.trim_mean(values, 0.25, axis=axis)


def _mean_of_task_means(*task_samples: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean([np.mean(sample, axis=axis) for sample in task_samples], axis=0)


def _pooled_iqm(*task_samples: np.ndarray, axis: int = -1) -> np.ndarray:
    return interquartile_mean(np.concatenate(task_samples, axis=axis), axis=axis)


def _strata(values_by_task: Mapping[str, Any]) -> List[np.ndarray]:
    """The finite values of each task, tasks without any left out."""
    samples = [np.asarray(values, dtype=np.float64).ravel() for values in values_by_task.values()]
    samples = [sample[np.isfinite(sample)] for sample in samples]
    return [sample for sample in samples if sample.size]


def _interval(samples: Sequence[np.ndarray], statistic: Callable, seed: int, resamples: int) -> Dict[str, float]:
    """``statistic`` of the task samples and its 95% percentile interval (stratified bootstrap)."""
    if not samples:
        return {"value": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    value = float(statistic(*samples, axis=-1))
    if all(np.ptp(sample) == 0 for sample in samples):
        # Constant values (the expert's score 1 and ratio 1, the zero policy's 0): the interval is the point.
        return {"value": value, "ci_low": value, "ci_high": value}
    # scipy's bootstrap needs >= 2 observations per sample; a single start is repeated (no spread).
    samples = [sample if sample.size > 1 else np.repeat(sample, 2) for sample in samples]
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


def aggregate(scores_by_task: Mapping[str, Any], seed: int = 0, resamples: int = 2000) -> Dict[str, Any]:
    """IQM and mean of per-start scores over tasks, with 95% stratified bootstrap intervals.

    Args:
        scores_by_task: task id → scores ``(K_task,)``; NaN entries are dropped.
        seed: seeds the bootstrap; resamples: bootstrap resamples.

    Returns:
        ``{"iqm": {"value", "ci_low", "ci_high"}, "mean": {...}, "num_scores": n}``; the mean
        weights every task equally (mean of task means).
    """
    samples = _strata(scores_by_task)
    return {
        "iqm": _interval(samples, _pooled_iqm, seed, resamples),
        "mean": _interval(samples, _mean_of_task_means, seed + 1, resamples),
        "num_scores": int(sum(sample.size for sample in samples)),
    }


def geometric_mean(ratios_by_task: Mapping[str, Any], seed: int = 0, resamples: int = 2000) -> Dict[str, Any]:
    """Geometric mean of per-start ratios with its 95% stratified bootstrap interval.

    Args:
        ratios_by_task: task id → ratios ``(K_task,)`` (one task for a task's own mean);
            entries that are not positive finite numbers are dropped.
        seed: seeds the bootstrap; resamples: bootstrap resamples.

    Returns:
        ``{"value", "ci_low", "ci_high", "count"}``: ``exp`` of the mean over tasks of the mean
        log ratio over each task's starts (every task weighted equally) and its interval; NaN
        with ``count`` 0 when no ratio is defined.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        # log gives -inf or NaN for the ratios that are not positive; _strata drops them.
        samples = _strata(
            {task_id: np.log(np.asarray(ratios, dtype=np.float64)) for task_id, ratios in ratios_by_task.items()}
        )
    interval = _interval(samples, _mean_of_task_means, seed, resamples)
    # exp is increasing, so the exponentials of the log interval's ends bound the geometric mean.
    result: Dict[str, Any] = {
        key: math.exp(value) if math.isfinite(value) else math.nan for key, value in interval.items()
    }
    result["count"] = int(sum(sample.size for sample in samples))
    return result


def _finite_or_none(value: Optional[float]) -> Optional[float]:
    return None if value is None or not math.isfinite(value) else float(value)


def _finite_mean(values: np.ndarray) -> Optional[float]:
    finite = values[np.isfinite(values)]
    return float(np.mean(finite)) if finite.size else None


def _per_start(result: PolicyResult, expert: PolicyResult, zero: PolicyResult) -> Dict[str, np.ndarray]:
    """Per-start scores and ratios of one policy on one task, each ``(K,)``."""
    policy_error, expert_error, zero_error = (r.metrics["formation_error"] for r in (result, expert, zero))
    return {
        "score": log_scores(policy_error, expert_error, zero_error),
        "linear_score": linear_scores(policy_error, expert_error, zero_error),
        "error_ratio": expert_ratios(policy_error, expert_error),
        "final_error_ratio": expert_ratios(result.metrics["final_error"], expert.metrics["final_error"]),
    }


def policy_seed(seed: int, policy: str, stream: int = 0) -> int:
    """The bootstrap seed of ``policy``'s statistic ``stream`` in a run seeded ``seed``.

    ``numpy.random.SeedSequence([seed, crc32(policy), stream])``: a function of the run's seed
    and the policy's own name only (crc32, not Python's per-process ``hash``), so a policy's
    intervals do not depend on its place in the run or on the other policies.
    """
    entropy = [int(seed), zlib.crc32(policy.encode("utf-8")), int(stream)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


# Streams of policy_seed; aggregate() also uses its seed + 1 for the mean.
_TASK_ERROR_RATIO, _TASK_FINAL_ERROR_RATIO, _SCORE, _ERROR_RATIO, _FINAL_ERROR_RATIO, _LINEAR_SCORE = range(6)


def _column(per_start_by_task: Mapping[str, Mapping[str, np.ndarray]], key: str) -> Dict[str, np.ndarray]:
    """Task id → the per-start values of ``key``."""
    return {task_id: per_start[key] for task_id, per_start in per_start_by_task.items()}


def _policy_summary(
    per_start: Mapping[str, np.ndarray], result: PolicyResult, name: str, seed: int, resamples: int
) -> Dict[str, Any]:
    metrics = result.metrics
    task_id = result.task.task_id
    convergence = metrics["convergence_time"]
    converged = np.isfinite(convergence)
    return {
        "formation_error": float(np.mean(metrics["formation_error"])),
        "final_error": float(np.mean(metrics["final_error"])),
        "score": _finite_mean(per_start["score"]),
        "linear_score": _finite_mean(per_start["linear_score"]),
        "error_ratio": geometric_mean(
            {task_id: per_start["error_ratio"]}, policy_seed(seed, name, _TASK_ERROR_RATIO), resamples
        ),
        "final_error_ratio": geometric_mean(
            {task_id: per_start["final_error_ratio"]}, policy_seed(seed, name, _TASK_FINAL_ERROR_RATIO), resamples
        ),
        "convergence_time_median": _finite_or_none(float(np.median(convergence[converged])))
        if converged.any()
        else None,
        "converged_fraction": float(converged.mean()),
        "wound_fraction": float(np.mean(metrics["winding_number"] != 1)),
        "min_distance": float(np.min(metrics["min_distance"])),
        "collision_fraction": float(np.mean(metrics["collided"])),
        "control_effort": float(np.mean(metrics["control_effort"])),
        "terminated_fraction": float(np.mean(metrics["terminated"])),
        "undefined_scores": int(np.sum(~np.isfinite(per_start["score"]))),
        "undefined_linear_scores": int(np.sum(~np.isfinite(per_start["linear_score"]))),
        "seconds": round(result.seconds, 3),
        "per_episode": {
            "formation_error": metrics["formation_error"].tolist(),
            "final_error": metrics["final_error"].tolist(),
            "score": [_finite_or_none(s) for s in per_start["score"].tolist()],
            "linear_score": [_finite_or_none(s) for s in per_start["linear_score"].tolist()],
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
    """The ``scores.json`` document (version :data:`REPORT_VERSION`).

    Args:
        results: task id → policy name → result; every task must include ``expert`` and ``zero``.
        policies: the policies to report, in order.
        seed: with each policy's name, seeds that policy's bootstraps (:func:`policy_seed`).

    Returns:
        ``{"version", "score_definition", "seed", "bootstrap_resamples", "policies", "tasks":
        {task: {"description", "family", "num_agents", "episodes", "horizon", "dt", "policies":
        {policy: summary}}}, "aggregate": {policy: {"iqm", "mean", "num_scores",
        "undefined_scores", "error_ratio", "final_error_ratio", "converged_fraction",
        "linear_score": {"iqm", "mean", "num_scores"}}}, ...extra}``; summaries have the keys
        of :data:`SCORE_KEYS` (plus ``seconds`` and ``per_episode``). ``iqm`` and ``mean`` are
        ``{"value", "ci_low", "ci_high"}``, the ratios the same plus ``count``.
    """
    tasks: Dict[str, Any] = {}
    per_start_by_policy: Dict[str, Dict[str, Dict[str, np.ndarray]]] = {name: {} for name in policies}
    for task_id, by_policy in results.items():
        expert, zero = by_policy["expert"], by_policy["zero"]
        summaries = {}
        for name in policies:
            per_start = _per_start(by_policy[name], expert, zero)
            per_start_by_policy[name][task_id] = per_start
            summaries[name] = _policy_summary(per_start, by_policy[name], name, seed, resamples)
        tasks[task_id] = {
            "description": expert.task.description,
            "family": expert.task.family,
            "num_agents": expert.task.num_agents,
            "episodes": int(expert.step_errors.shape[1]),
            "horizon": int(expert.step_errors.shape[0] - 1),
            "dt": expert.trajectory.dt,
            "policies": summaries,
        }
    aggregates = {}
    for name in policies:
        by_task = per_start_by_policy[name]
        column = functools.partial(_column, by_task)
        stream_seed = functools.partial(policy_seed, seed, name)
        summary = aggregate(column("score"), seed=stream_seed(_SCORE), resamples=resamples)
        summary["undefined_scores"] = int(sum(task["policies"][name]["undefined_scores"] for task in tasks.values()))
        summary["error_ratio"] = geometric_mean(column("error_ratio"), seed=stream_seed(_ERROR_RATIO), resamples=resamples)
        summary["final_error_ratio"] = geometric_mean(
            column("final_error_ratio"), seed=stream_seed(_FINAL_ERROR_RATIO), resamples=resamples
        )
        summary["converged_fraction"] = (
            float(np.mean([task["policies"][name]["converged_fraction"] for task in tasks.values()])) if tasks else None
        )
        summary["linear_score"] = aggregate(column("linear_score"), seed=stream_seed(_LINEAR_SCORE), resamples=resamples)
        aggregates[name] = summary
    report = {
        "version": REPORT_VERSION,
        "score_definition": SCORE_DEFINITION,
        "seed": seed,
        "bootstrap_resamples": resamples,
        "policies": list(policies),
        "tasks": tasks,
        "aggregate": aggregates,
    }
    report.update(extra or {})
    return report
