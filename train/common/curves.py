"""Learning curves: the score on held-out starts against training steps and wall clock, per seed.

The data model is small on purpose, so every trainer (SB3 PPO, RLlib, ...) writes the same
files:

* :class:`CurvePoint` — one evaluation during training: the step count, the wall clock
  since the run started, and per-start values of each metric (``score`` is the headline:
  the log-scale score of docs/evaluation.md, 1 = expert, 0 = zero policy).
* :class:`LearningCurve` — the points of one run (one algorithm, one task, one seed).

Writers and readers:

* :func:`save_curves` / :func:`load_curves` — the curves as this module's own JSON
  (``format = "formation-marl-curves-v1"``), a lossless round trip;
* :func:`to_marl_eval` / :func:`write_marl_eval` / :func:`read_marl_eval` — the raw-data JSON
  that BenchMARL writes and marl-eval (and through it rliable) reads::

      {environment: {task: {algorithm: {"seed_S": {
          "step_0": {"step_count": int, "elapsed_time": float, "score": [per start], ...},
          ...,
          "absolute_metrics": {"score": [per start], ...}}}}}}

  Steps are numbered in evaluation order; ``absolute_metrics`` is the last evaluation of
  the run (marl-eval reads the last key of a run as its absolute metrics, so it is written
  last). Names are lower case, as marl-eval lower-cases the names it is asked for.
* :func:`summarize` and :func:`plot_curves` — the mean over seeds of each seed's mean
  score and a 95% confidence interval (Student's t over seeds, which stays honest for the
  3–10 seeds a curve usually has), drawn against steps or wall clock as a PNG.

What a "step" counts is the trainer's to say and is stored with the curve
(``step_unit``): the SB3 trainer counts agent-steps (one per agent row per control step,
SB3's ``num_timesteps``). Every file is written atomically.

Held-out starts are the evaluation suite's; a trainer never computes these points from
its own training data. The scoring itself lives in ``eval/`` and this module only stores
numbers, so ``train`` never imports ``eval``. The SB3 trainer (:mod:`train.ppo.trainer`) saves
policy snapshots during training, each with its step count and wall clock, and the command
layer scores them in a separate step (``formation-marl curves``, in
:mod:`formation_marl_cli.curves`), so the training clock holds training only.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from formation_marl.io import atomic_write, atomic_write_text
from formation_marl.validation import is_integer

__all__ = [
    "CURVES_FORMAT",
    "CurvePoint",
    "LearningCurve",
    "CurveSummary",
    "save_curves",
    "load_curves",
    "to_marl_eval",
    "write_marl_eval",
    "read_marl_eval",
    "summarize",
    "plot_curves",
]

CURVES_FORMAT = "formation-marl-curves-v1"
DEFAULT_ENVIRONMENT = "formation_marl"
ABSOLUTE_METRICS = "absolute_metrics"
# marl-eval treats every key but these as a metric of per-episode values.
_STEP_KEYS = ("step_count", "elapsed_time")


@dataclass(frozen=True)
class CurvePoint:
    """One evaluation during training.

    Attributes:
        step: training steps done when the policy was evaluated (the curve's ``step_unit``).
        wall_seconds: wall-clock seconds since the run started (evaluation time included).
        metrics: metric name → per-start values ``(K,)``; ``score`` is the headline.
    """

    step: int
    wall_seconds: float
    metrics: Mapping[str, Tuple[float, ...]]

    def __post_init__(self) -> None:
        if not is_integer(self.step) or self.step < 0:
            raise ValueError(f"CurvePoint.step must be an integer >= 0, got {self.step!r}")
        if not math.isfinite(float(self.wall_seconds)) or self.wall_seconds < 0:
            raise ValueError(f"CurvePoint.wall_seconds must be a finite number >= 0, got {self.wall_seconds!r}")
        cleaned: Dict[str, Tuple[float, ...]] = {}
        for name, values in self.metrics.items():
            if name in _STEP_KEYS or name == ABSOLUTE_METRICS:
                raise ValueError(f"CurvePoint.metrics: {name!r} is a reserved name")
            array = np.asarray(values, dtype=np.float64).reshape(-1)
            if array.size == 0:
                raise ValueError(f"CurvePoint.metrics[{name!r}] needs at least one value")
            cleaned[str(name).lower()] = tuple(float(value) for value in array)
        object.__setattr__(self, "step", int(self.step))
        object.__setattr__(self, "wall_seconds", float(self.wall_seconds))
        object.__setattr__(self, "metrics", cleaned)

    def mean(self, metric: str = "score") -> float:
        """The mean over starts of ``metric`` (NaN where a start has no value)."""
        return float(np.nanmean(self.metrics[metric]))


@dataclass
class LearningCurve:
    """The evaluations of one training run.

    Attributes:
        algorithm: e.g. ``ppo``, ``bc+ppo``, ``rllib-ppo``.
        task: the evaluation task (``paper-1-v1``) or suite (``default``) the points score.
        seed: the run's seed.
        points: in increasing ``step`` order.
        step_unit: what ``step`` counts (``agent_steps`` for the SB3 trainer).
        environment: the environment name in marl-eval files.
    """

    algorithm: str
    task: str
    seed: int
    points: List[CurvePoint] = field(default_factory=list)
    step_unit: str = "agent_steps"
    environment: str = DEFAULT_ENVIRONMENT

    def add(self, step: int, wall_seconds: float, **metrics: Sequence[float]) -> CurvePoint:
        """Append an evaluation (``score=[...]`` and any other per-start metrics) and return it."""
        point = CurvePoint(step, wall_seconds, metrics)
        if self.points and point.step < self.points[-1].step:
            raise ValueError(f"LearningCurve.add: step {point.step} is before the last point's {self.points[-1].step}")
        self.points.append(point)
        return point

    def steps(self) -> np.ndarray:
        """``(P,)`` step counts of the points."""
        return np.array([point.step for point in self.points], dtype=np.int64)

    def wall_seconds(self) -> np.ndarray:
        """``(P,)`` wall-clock seconds of the points."""
        return np.array([point.wall_seconds for point in self.points], dtype=np.float64)

    def means(self, metric: str = "score") -> np.ndarray:
        """``(P,)`` mean over starts of ``metric`` at each point."""
        return np.array([point.mean(metric) for point in self.points], dtype=np.float64)

    def to_dict(self) -> Dict[str, Any]:
        return {
            "algorithm": self.algorithm,
            "task": self.task,
            "seed": int(self.seed),
            "step_unit": self.step_unit,
            "environment": self.environment,
            "points": [
                {"step": point.step, "wall_seconds": point.wall_seconds,
                 "metrics": {name: list(values) for name, values in point.metrics.items()}}
                for point in self.points
            ],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LearningCurve:
        curve = cls(str(data["algorithm"]), str(data["task"]), int(data["seed"]),
                    step_unit=str(data.get("step_unit", "agent_steps")),
                    environment=str(data.get("environment", DEFAULT_ENVIRONMENT)))
        for point in data.get("points", []):
            curve.add(int(point["step"]), float(point["wall_seconds"]), **point["metrics"])
        return curve


def _json_number(value: float) -> Optional[float]:
    return value if math.isfinite(value) else None


def save_curves(path: str, curves: Sequence[LearningCurve]) -> str:
    """Write ``curves`` as this module's JSON (atomically); returns ``path``."""
    payload = {"format": CURVES_FORMAT, "curves": [curve.to_dict() for curve in curves]}
    return atomic_write_text(path, json.dumps(payload, indent=1, default=_json_number) + "\n")


def load_curves(path: str) -> List[LearningCurve]:
    """Read a file written by :func:`save_curves`.

    Raises:
        ValueError: the file is not a formation-marl curves file.
    """
    with open(path, encoding="utf-8") as stream:
        payload = json.load(stream)
    if not isinstance(payload, dict) or payload.get("format") != CURVES_FORMAT:
        raise ValueError(f"{path} is not a learning-curves file (expected format {CURVES_FORMAT!r})")
    return [LearningCurve.from_dict(entry) for entry in payload["curves"]]


def _finite_list(values: Sequence[float]) -> List[Optional[float]]:
    return [value if math.isfinite(value) else None for value in values]


def to_marl_eval(curves: Sequence[LearningCurve]) -> Dict[str, Any]:
    """The marl-eval raw-data dictionary of ``curves`` (see the module docstring).

    Raises:
        ValueError: two curves share environment, task, algorithm and seed, or a curve has no point.
    """
    data: Dict[str, Any] = {}
    for curve in curves:
        if not curve.points:
            raise ValueError(f"curve {curve.algorithm}/{curve.task}/seed {curve.seed} has no point")
        runs = (data.setdefault(curve.environment.lower(), {})
                .setdefault(curve.task.lower(), {})
                .setdefault(curve.algorithm.lower(), {}))
        run_name = f"seed_{int(curve.seed)}"
        if run_name in runs:
            raise ValueError(f"two curves for {curve.environment}/{curve.task}/{curve.algorithm}/{run_name}")
        run: Dict[str, Any] = {}
        for index, point in enumerate(curve.points):
            entry: Dict[str, Any] = {"step_count": point.step, "elapsed_time": point.wall_seconds}
            entry.update({name: _finite_list(values) for name, values in point.metrics.items()})
            run[f"step_{index}"] = entry
        run[ABSOLUTE_METRICS] = {name: _finite_list(values) for name, values in curve.points[-1].metrics.items()}
        runs[run_name] = run
    return data


def write_marl_eval(path: str, curves: Sequence[LearningCurve]) -> str:
    """Write :func:`to_marl_eval` of ``curves`` to ``path`` (atomically); returns ``path``."""
    return atomic_write_text(path, json.dumps(to_marl_eval(curves), indent=1) + "\n")


def read_marl_eval(path: str, step_unit: str = "agent_steps") -> List[LearningCurve]:
    """Curves from a marl-eval raw-data JSON (ours or another tool's with the same layout).

    Runs named ``seed_S`` keep ``S`` as their seed; other run names are numbered in order.
    A step without ``elapsed_time`` gets wall clock 0.
    """
    with open(path, encoding="utf-8") as stream:
        data = json.load(stream)
    curves = []
    for environment, tasks in data.items():
        for task, algorithms in tasks.items():
            for algorithm, runs in algorithms.items():
                for number, (run_name, steps) in enumerate(runs.items()):
                    seed = int(run_name[5:]) if run_name.startswith("seed_") and run_name[5:].isdigit() else number
                    curve = LearningCurve(algorithm, task, seed, step_unit=step_unit, environment=environment)
                    entries = [(name, entry) for name, entry in steps.items() if name != ABSOLUTE_METRICS]
                    entries.sort(key=lambda item: int(item[1]["step_count"]))
                    for _, entry in entries:
                        metrics = {name: [math.nan if value is None else value for value in values]
                                   for name, values in entry.items() if name not in _STEP_KEYS}
                        curve.add(int(entry["step_count"]), float(entry.get("elapsed_time", 0.0)), **metrics)
                    curves.append(curve)
    return curves


@dataclass(frozen=True)
class CurveSummary:
    """Mean and 95% confidence interval over seeds on a common x grid.

    Attributes:
        x: ``(P,)`` steps or wall-clock seconds.
        mean, low, high: ``(P,)`` mean over seeds of each seed's mean over starts, and the
            interval's ends (equal to the mean when there is one seed).
        seeds: the number of seeds.
    """

    x: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeds: int


def summarize(curves: Sequence[LearningCurve], metric: str = "score", x: str = "step") -> CurveSummary:
    """Mean and 95% t-interval over the seeds of ``curves`` (one algorithm and task).

    Seeds are evaluated at different steps or times in general, so each seed's curve is
    linearly interpolated onto the first seed's x values, those outside the range all seeds
    cover moved to its ends: seeds whose last points differ a little still give a last point.

    Args:
        curves: one curve per seed.
        metric: the metric whose per-point mean over starts is summarised.
        x: ``step`` or ``wall_seconds``.
    """
    from scipy import stats

    if x not in ("step", "wall_seconds"):
        raise ValueError(f"x must be 'step' or 'wall_seconds', got {x!r}")
    curves = [curve for curve in curves if curve.points]
    if not curves:
        raise ValueError("summarize needs at least one curve with points")
    xs = [curve.steps().astype(np.float64) if x == "step" else curve.wall_seconds() for curve in curves]
    ys = [curve.means(metric) for curve in curves]
    start, stop = max(values[0] for values in xs), min(values[-1] for values in xs)
    grid = np.unique(np.clip(xs[0], start, stop)) if start <= stop else np.array([stop])
    table = np.stack([np.interp(grid, values, means) for values, means in zip(xs, ys)])
    mean = table.mean(axis=0)
    if len(curves) == 1:
        return CurveSummary(grid, mean, mean.copy(), mean.copy(), 1)
    half = stats.t.ppf(0.975, len(curves) - 1) * table.std(axis=0, ddof=1) / math.sqrt(len(curves))
    return CurveSummary(grid, mean, mean - half, mean + half, len(curves))


def plot_curves(
    path: str,
    groups: Mapping[str, Sequence[LearningCurve]],
    metric: str = "score",
    title: str = "",
    references: Optional[Mapping[str, float]] = None,
) -> str:
    """A PNG with two panels, ``metric`` against steps and against wall clock: per group
    (label → curves of its seeds) the mean over seeds and its 95% interval band.

    ``references`` draws horizontal lines (e.g. ``{"expert": 1.0}``). Uses the current
    matplotlib backend (the ``formation-marl`` command selects ``Agg``). Returns ``path``.
    """
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    try:
        for label, curves in groups.items():
            for axis, x in zip(axes, ("step", "wall_seconds")):
                summary = summarize(curves, metric, x)
                line, = axis.plot(summary.x, summary.mean, label=f"{label} ({summary.seeds} seed{'s' if summary.seeds != 1 else ''})")
                axis.fill_between(summary.x, summary.low, summary.high, color=line.get_color(), alpha=0.25)
        unit = next((curve.step_unit for curves in groups.values() for curve in curves), "steps")
        axes[0].set_xlabel(unit.replace("_", " "))
        axes[1].set_xlabel("wall clock (s)")
        axes[0].set_ylabel(f"{metric} (mean over seeds, 95% CI)")
        for axis in axes:
            for name, value in (references or {}).items():
                axis.axhline(value, color="grey", linestyle="--", linewidth=1)
                axis.annotate(name, (0.01, value), xycoords=("axes fraction", "data"), fontsize=8, color="grey")
            axis.grid(alpha=0.3)
        axes[0].legend(fontsize=8, loc="lower right")
        if title:
            figure.suptitle(title)
        figure.tight_layout()
        atomic_write(path, lambda temporary: figure.savefig(temporary, dpi=110, format="png"))
    finally:
        plt.close(figure)
    return path
