"""The paper's three examples simulated with the limit-cycle expert (``formation-marl paper``).

For each example: the first ``episodes`` held-out starts of the suite task ``paper-K-v1``
(so these numbers and ``formation-marl eval`` share their starts), the expert in the loop
for ``horizon`` time units, a figure with the panels of the paper's Fig. 2
(:func:`eval.plots.plot_episode`), and a table of the final errors. A start that ends with
the neighbour gaps summing to 4π instead of 2π (an agent overtook its neighbour on the way
in: the law's "wound" equilibrium, see docs/environment.md) is counted separately from
those that reached the formation.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import numpy as np

import formation_marl as fm
from baselines import LimitCycleExpert
from eval.plots import plot_episode
from eval.rollout import Trajectory, rollout
from eval.suite import get_task
from formation_marl.io import atomic_write_text
from formation_marl.metrics import formation_errors, minimum_distance, winding_number

__all__ = ["ExampleResult", "simulate_example", "main"]


@dataclass
class ExampleResult:
    """Final errors of one example over its episodes, measured over the last ``tail`` time units.

    Error arrays are ``(episodes,)``: the maximum of the absolute error over agents and over
    the tail window; ``winding`` is the final winding number, ``min_pair_distance`` the
    smallest distance between two agents over the episode.
    """

    task: str
    dt: float
    radial_error: np.ndarray
    gap_error: np.ndarray
    rate_error: np.ndarray
    speed_error: np.ndarray
    winding: np.ndarray
    min_pair_distance: np.ndarray
    trajectory: Trajectory

    @property
    def reached(self) -> np.ndarray:
        return self.winding == 1

    def summary(self) -> Dict[str, float]:
        ok = self.reached

        def worst(values: np.ndarray) -> float:
            return float(values[ok].max()) if ok.any() else float("nan")

        return {
            "task": self.task,
            "dt": self.dt,
            "episodes": int(ok.size),
            "reached": int(ok.sum()),
            "wound": int((~ok).sum()),
            "radial_error": worst(self.radial_error),
            "gap_error": worst(self.gap_error),
            "rate_error": worst(self.rate_error),
            "speed_error": worst(self.speed_error),
            "min_pair_distance": float(self.min_pair_distance[ok].min()) if ok.any() else float("nan"),
        }


def simulate_example(
    task: str, episodes: int = 16, dt: float = 0.02, horizon: float = 80.0, tail: float = 10.0,
    progress: bool = True,
) -> ExampleResult:
    """Run the expert on the first ``episodes`` held-out starts of a paper task (``paper-1/2/3``)."""
    if task not in fm.PAPER_TASKS:
        raise ValueError(f"task: unknown paper example {task!r}; known: {sorted(fm.PAPER_TASKS)}")
    steps = int(round(horizon / dt))
    tail_steps = max(1, min(steps, int(round(tail / dt))))
    suite_task = get_task(f"{task}-v1")
    suite_task = dataclasses.replace(suite_task, config=dict(suite_task.config, dt=dt), horizon=steps)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=steps, desc=f"{task} dt={dt}", leave=False, mininterval=0.5)
    try:
        trajectory = rollout(suite_task, LimitCycleExpert, episodes=episodes, progress=bar.update if bar else None)
    finally:
        if bar is not None:
            bar.close()
    spec = suite_task.spec
    errors = formation_errors(
        trajectory.positions, trajectory.velocities, trajectory.target_positions, trajectory.target_velocities, spec
    )

    def tail_worst(values: np.ndarray) -> np.ndarray:
        return np.abs(values[-tail_steps:]).max(axis=(0, 2))

    return ExampleResult(
        task=task,
        dt=dt,
        radial_error=tail_worst(errors.radial),
        gap_error=tail_worst(errors.gap),
        rate_error=tail_worst(errors.rate),
        speed_error=tail_worst(errors.speed),
        winding=winding_number(errors.gap_next[-1]),
        min_pair_distance=minimum_distance(trajectory.positions).min(axis=0),
        trajectory=trajectory,
    )


def markdown_table(summaries: Sequence[Dict[str, float]]) -> str:
    rows = [
        "| task | dt | reached / episodes | max radial error | max gap error | max rate error | max speed error | min pair distance |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        rows.append(
            f"| {s['task']} | {s['dt']} | {s['reached']} / {s['episodes']} | {s['radial_error']:.2e} | "
            f"{s['gap_error']:.2e} | {s['rate_error']:.2e} | {s['speed_error']:.2e} | {s['min_pair_distance']:.3f} |"
        )
    return "\n".join(rows)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="formation-marl paper", description="Simulate the paper's three examples with the limit-cycle expert."
    )
    parser.add_argument("--out", default="results/paper", help="output folder for figures and the table")
    parser.add_argument("--episodes", type=int, default=16, help="held-out starts per example (the first K of the suite task)")
    parser.add_argument("--dt", type=float, nargs="+", default=[0.02], help="control period(s)")
    parser.add_argument("--horizon", type=float, default=80.0, help="simulated time per episode")
    parser.add_argument("--tasks", nargs="+", default=sorted(fm.PAPER_TASKS), choices=sorted(fm.PAPER_TASKS))
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if not (math.isfinite(args.horizon) and args.horizon > 0) or not all(math.isfinite(dt) and dt > 0 for dt in args.dt):
        parser.error(f"--horizon and --dt must be > 0 and finite, got horizon={args.horizon}, dt={args.dt}")
    os.makedirs(args.out, exist_ok=True)
    started = time.perf_counter()
    summaries = []
    for task in args.tasks:
        spec = fm.make_formation(fm.PAPER_TASKS[task]["formation"])
        for dt in args.dt:
            result = simulate_example(task, args.episodes, dt, args.horizon, progress=not args.no_progress)
            summaries.append(result.summary())
            title = f"{task}: N={spec.num_agents}, Ω={spec.omega:g}, dt={dt} (episode 0)"
            plot_episode(result.trajectory, spec, os.path.join(args.out, f"{task}_dt{dt}.png"), title=title)
    table = markdown_table(summaries)
    atomic_write_text(os.path.join(args.out, "final_errors.md"), table + "\n")
    atomic_write_text(os.path.join(args.out, "final_errors.json"), json.dumps(summaries, indent=2) + "\n")
    print(table)
    print(f"\nwrote figures and final_errors.md/json to {args.out} in {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
