"""The paper's three examples simulated with the limit-cycle expert (``formation-marl paper``).

For each example: ``episodes`` seeded random starts, the expert in the loop for
``horizon`` time units, a figure with the panels of the paper's Fig. 2 (trajectories,
distance to the target, neighbour-gap errors, pairwise distances), and a table of the
final errors. A start that ends with the neighbour gaps summing to 4π instead of 2π (an
agent overtook its neighbour on the way in: the law's "wound" equilibrium, see
docs/environment.md) is counted separately from those that reached the formation.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import numpy as np

import formation_marl as fm
from baselines import LimitCycleExpert
from eval.scores import atomic_write_text

__all__ = ["ExampleResult", "simulate_example", "winding_number", "main"]


def winding_number(gaps: np.ndarray) -> np.ndarray:
    """How many times the ring of neighbour gaps ``(..., N)`` wraps the target (1 at the formation)."""
    return np.rint(gaps.sum(axis=-1) / (2 * math.pi)).astype(int)


@dataclass
class ExampleResult:
    """Final errors of one example over its episodes, measured over the last ``tail`` time units.

    Arrays are ``(episodes,)``: the maximum over agents and over the tail window.
    """

    task: str
    dt: float
    radial_error: np.ndarray
    gap_error: np.ndarray
    rate_error: np.ndarray
    speed_error: np.ndarray
    winding: np.ndarray
    min_pair_distance: np.ndarray
    trajectory: Dict[str, np.ndarray]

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
    task: str, episodes: int = 16, dt: float = 0.02, horizon: float = 80.0, tail: float = 10.0, seed: int = 0,
    progress: bool = True,
) -> ExampleResult:
    """Run the expert on ``episodes`` random starts of a paper task (``paper-1/2/3``)."""
    if task not in fm.PAPER_TASKS:
        raise ValueError(f"task: unknown paper example {task!r}; known: {sorted(fm.PAPER_TASKS)}")
    steps = int(round(horizon / dt))
    tail_steps = max(1, int(round(tail / dt)))
    env = fm.FormationSimulator(
        episodes, fm.EnvConfig(dt=dt, max_steps=steps + 1, **fm.PAPER_TASKS[task]), autoreset=False
    )
    observations, _ = env.reset(seed=seed)
    expert = LimitCycleExpert(env)
    shape = (episodes, env.num_agents)
    worst = {key: np.zeros(episodes) for key in ("radial_error", "gap_error", "rate_error", "speed_error")}
    min_pair = np.full(episodes, np.inf)
    record_every = max(1, steps // 800)
    recorded: Dict[str, List[np.ndarray]] = {"time": [], "positions": [], "target": [], "distance": [], "gap_error": []}
    iterator = range(steps)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"{task} dt={dt}", leave=False, mininterval=0.5)
    for step in iterator:
        observations, _, _, _, infos = env.step(expert.act(observations))
        if step >= steps - tail_steps:
            for key in worst:
                worst[key] = np.maximum(worst[key], np.abs(infos[key]).max(axis=1))
        difference = env.positions[:, :, None, :] - env.positions[:, None, :, :]
        distance = np.hypot(difference[..., 0], difference[..., 1])
        distance[:, np.arange(shape[1]), np.arange(shape[1])] = np.inf
        min_pair = np.minimum(min_pair, distance.min(axis=(1, 2)))
        if step % record_every == 0 or step == steps - 1:
            recorded["time"].append(env.time[0:1].copy())
            recorded["positions"].append(env.positions[0].copy())
            recorded["target"].append(env.target_state[0][0].copy())
            recorded["distance"].append(env.geometry.distance[0].copy())
            recorded["gap_error"].append(infos["gap_error"][0].copy())
    trajectory = {key: np.array(value) for key, value in recorded.items()}
    trajectory["time"] = trajectory["time"][:, 0]
    return ExampleResult(
        task=task, dt=dt, winding=winding_number(env.geometry.gap_next), min_pair_distance=min_pair,
        trajectory=trajectory, **worst,
    )


def plot_example(result: ExampleResult, spec: fm.FormationSpec, path: str) -> None:
    """The panels of the paper's Fig. 2 for episode 0 of ``result``, written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trajectory = result.trajectory
    positions, target, time_axis = trajectory["positions"], trajectory["target"], trajectory["time"]
    figure, axes = plt.subplots(1, 4, figsize=(18, 4.2))
    colors = plt.get_cmap("tab10")(np.arange(spec.num_agents) % 10)
    ax = axes[0]
    ax.plot(target[:, 0], target[:, 1], "k--", linewidth=1, label="target")
    for agent in range(spec.num_agents):
        ax.plot(positions[:, agent, 0], positions[:, agent, 1], color=colors[agent], linewidth=0.9)
        ax.plot(*positions[0, agent], "o", color=colors[agent], markersize=4)
        ax.plot(*positions[-1, agent], "s", color=colors[agent], markersize=6)
    ax.set_aspect("equal")
    ax.set_title("trajectories (o start, ■ end)")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax = axes[1]
    for agent in range(spec.num_agents):
        ax.plot(time_axis, trajectory["distance"][:, agent], color=colors[agent], linewidth=1)
        ax.axhline(spec.R[agent], color=colors[agent], linestyle=":", linewidth=0.8)
    ax.set_title("distance to target ρ_i (dotted: R_i)")
    ax.set_xlabel("t")
    ax = axes[2]
    for agent in range(spec.num_agents):
        ax.plot(time_axis, trajectory["gap_error"][:, agent], color=colors[agent], linewidth=1)
    ax.set_title("gap error α̂_i − d_i")
    ax.set_xlabel("t")
    ax = axes[3]
    difference = positions[:, :, None, :] - positions[:, None, :, :]
    pair = np.hypot(difference[..., 0], difference[..., 1])
    upper = np.triu_indices(spec.num_agents, k=1)
    ax.plot(time_axis, pair[:, upper[0], upper[1]], linewidth=0.8)
    ax.set_title("pairwise distances |p_i − p_j|")
    ax.set_xlabel("t")
    figure.suptitle(f"{result.task}: N={spec.num_agents}, Ω={spec.omega}, dt={result.dt} (episode 0)")
    figure.tight_layout()
    _save_atomically(figure, path)
    plt.close(figure)


def _save_atomically(figure, path: str) -> None:
    directory = os.path.dirname(os.path.abspath(path))
    handle, temporary = tempfile.mkstemp(suffix=".png", dir=directory)
    os.close(handle)
    try:
        figure.savefig(temporary, dpi=110)
        os.replace(temporary, path)
    except BaseException:
        os.unlink(temporary)
        raise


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
    parser.add_argument("--episodes", type=int, default=16, help="random starts per example")
    parser.add_argument("--dt", type=float, nargs="+", default=[0.02], help="control period(s)")
    parser.add_argument("--horizon", type=float, default=80.0, help="simulated time per episode")
    parser.add_argument("--seed", type=int, default=0)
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
            result = simulate_example(task, args.episodes, dt, args.horizon, seed=args.seed, progress=not args.no_progress)
            summaries.append(result.summary())
            plot_example(result, spec, os.path.join(args.out, f"{task}_dt{dt}.png"))
    table = markdown_table(summaries)
    atomic_write_text(os.path.join(args.out, "final_errors.md"), table + "\n")
    atomic_write_text(os.path.join(args.out, "final_errors.json"), json.dumps(summaries, indent=2) + "\n")
    print(table)
    print(f"\nwrote figures and final_errors.md/json to {args.out} in {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
