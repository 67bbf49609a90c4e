"""``formation-marl curves``: learning curves of training runs on the suite's held-out starts.

    formation-marl curves --run runs/ppo-s0 --run runs/ppo-s1 --run runs/ppo-s2 --task paper-1-v1 \\
        --label ppo --out docs/figures/ppo-paper-1
    formation-marl curves --run mappo=runs/mappo-s0 --run mappo=runs/mappo-s1 --run masac=runs/masac-s0 \\
        --task paper-1-v1 --out docs/figures/benchmarl-paper-1     # several algorithms, one file

A ``--run LABEL=DIR`` names the run's algorithm (runs without one get ``--label``); every
algorithm's seeds go into the same files, as marl-eval reads them.

Training (``formation-marl train ppo``) saves policy snapshots in ``RUN/snapshots/`` with
their agent-step count and training wall clock (``train dagger`` its ``round_K.pt``, with
their count of expert-labelled agent-steps); this command scores every snapshot of
every run on the fixed starts of the evaluation tasks (the same starts, expert and zero
policy as ``formation-marl eval``) and writes, with :mod:`train.common.curves`:

* ``OUT.curves.json`` — the curves (per seed, per snapshot, per start: ``score``,
  ``converged``, ``wound``, ``collided``, ``error_ratio``);
* ``OUT.marl-eval.json`` — the same in the raw-data layout of marl-eval / BenchMARL;
* ``OUT.png`` — mean score over seeds with its 95% interval against agent-steps and
  against wall clock.

Evaluation happens here, in the command layer, and never during training: the trainer
never sees a held-out start, and its wall clock holds training only. Exit code 2 for a bad
flag, an unknown task or a run without snapshots.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

__all__ = ["run_curves"]

ROUND_FILE = re.compile(r"round_(\d+)\.pt")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="formation-marl curves",
                                     description="Score training snapshots on held-out starts: learning curves.")
    parser.add_argument("--run", action="append", required=True, metavar="[LABEL=]DIR",
                        help="a training output folder with snapshots/ (repeat: one per seed), optionally "
                             "LABEL=DIR to name its algorithm")
    parser.add_argument("--task", required=True, action="append",
                        help="evaluation task ids or suite names, comma-separated or repeated; scored together")
    parser.add_argument("--episodes", type=int, default=None, metavar="K", help="starts per task (default: the task's)")
    parser.add_argument("--label", default="ppo", help="the algorithm name of runs given without LABEL=")
    parser.add_argument("--out", required=True, metavar="PREFIX", help="writes PREFIX.curves.json, .marl-eval.json, .png")
    parser.add_argument("--every", type=int, default=1, metavar="M", help="score every M-th snapshot (and the last)")
    return parser


def _snapshots(run: str) -> List[str]:
    """The run's ``snapshots/step_*.pt`` in step order, or else a DAgger run's ``round_K.pt``
    in round order (one point per round)."""
    folder = os.path.join(run, "snapshots")
    if os.path.isdir(folder):
        return sorted(os.path.join(folder, name) for name in os.listdir(folder)
                      if name.startswith("step_") and name.endswith(".pt"))  # fmt: skip
    rounds = [name for name in os.listdir(run) if ROUND_FILE.fullmatch(name)] if os.path.isdir(run) else []
    return [os.path.join(run, name) for name in sorted(rounds, key=lambda name: int(ROUND_FILE.fullmatch(name)[1]))]


def _labelled_runs(entries: Sequence[str], default_label: str) -> List[Tuple[str, str]]:
    """``(label, folder)`` of each ``--run``: ``LABEL=DIR`` unless the whole entry is a folder."""
    runs = []
    for entry in entries:
        label, separator, folder = entry.partition("=")
        if separator and label and not os.path.isdir(entry):
            runs.append((label, folder))
        else:
            runs.append((default_label, entry))
    return runs


def _step_unit(run: str) -> str:
    """What a snapshot's ``step`` counts: frames for BenchMARL runs, expert-labelled
    agent-steps for DAgger's rounds, agent-steps otherwise."""
    try:
        with open(os.path.join(run, "run.json"), encoding="utf-8") as stream:
            trainer = json.load(stream).get("trainer")
    except (OSError, ValueError):
        trainer = None
    if trainer == "benchmarl":
        return "frames"
    if not os.path.isdir(os.path.join(run, "snapshots")):
        return "expert_labels"
    return "agent_steps"


def _run_seed(run: str) -> int:
    try:
        with open(os.path.join(run, "config.json"), encoding="utf-8") as stream:
            return int(json.load(stream).get("seed", 0))
    except (OSError, ValueError):
        return 0


def run_curves(argv: Sequence[str]) -> int:
    """``formation-marl curves``; returns the exit code."""
    import torch

    from baselines.checkpoints import read_mlp_checkpoint
    from eval.policies import PolicyLoadError, make_policy
    from eval.scores import evaluate_policy, expert_ratios, log_scores
    from eval.suite import UnknownTaskError, resolve_tasks
    from train.common.curves import LearningCurve, plot_curves, save_curves, to_marl_eval, write_marl_eval

    parser = _parser()
    args = parser.parse_args(list(argv))
    if args.episodes is not None and args.episodes < 1:
        parser.error(f"argument --episodes: must be >= 1, got {args.episodes}")
    if args.every < 1:
        parser.error(f"argument --every: must be >= 1, got {args.every}")
    try:
        task_names = [name for entry in args.task for name in entry.split(",") if name]
        tasks = resolve_tasks(task_names)
    except (UnknownTaskError, ValueError) as error:
        print(f"formation-marl curves: error: {error.args[0] if error.args else error}", file=sys.stderr)
        return 2
    runs = _labelled_runs(args.run, args.label)
    snapshots = {run: _snapshots(run) for _, run in runs}
    for run, paths in snapshots.items():
        if not paths:
            print(f"formation-marl curves: error: {run} has no snapshots/step_*.pt (nor DAgger's round_K.pt)",
                  file=sys.stderr)
            return 2
    torch.set_num_threads(1)
    references: Dict[str, Tuple[object, object]] = {}
    for task in tasks:
        expert = evaluate_policy(task, "expert", lambda sim: make_policy("expert", sim), args.episodes)
        zero = evaluate_policy(task, "zero", lambda sim: make_policy("zero", sim), args.episodes)
        references[task.task_id] = (expert, zero)
    task_name = tasks[0].task_id if len(tasks) == 1 else ",".join(task_names)
    groups: Dict[str, List[LearningCurve]] = {}
    for label, run in runs:
        paths = snapshots[run]
        chosen = paths[:: args.every]
        if chosen[-1] != paths[-1]:
            chosen.append(paths[-1])
        curve = LearningCurve(label, task_name, _run_seed(run), step_unit=_step_unit(run))
        for path in chosen:
            extra = read_mlp_checkpoint(path).get("extra", {})
            values: Dict[str, List[float]] = {"score": [], "converged": [], "wound": [], "collided": [], "error_ratio": []}
            for task in tasks:
                expert, zero = references[task.task_id]
                try:
                    result = evaluate_policy(task, path, lambda sim, p=path: make_policy(p, sim), args.episodes)
                except PolicyLoadError as error:
                    print(f"formation-marl curves: error: {error}", file=sys.stderr)
                    return 2
                metrics = result.metrics
                values["score"] += log_scores(metrics["formation_error"], expert.metrics["formation_error"],
                                              zero.metrics["formation_error"]).tolist()
                values["converged"] += np.isfinite(metrics["convergence_time"]).astype(float).tolist()
                values["wound"] += (metrics["winding_number"] != 1).astype(float).tolist()
                values["collided"] += np.asarray(metrics["collided"], dtype=float).tolist()
                values["error_ratio"] += expert_ratios(metrics["formation_error"], expert.metrics["formation_error"]).tolist()
            step = extra.get("expert_labels", 0) if curve.step_unit == "expert_labels" else extra.get("step", 0)
            point = curve.add(int(step), float(extra.get("train_seconds", 0.0)), **values)
            print(f"{run} step {point.step}: score {point.mean('score'):.3f}, converged {point.mean('converged'):.2f}, "
                  f"wound {point.mean('wound'):.2f}", file=sys.stderr)
        groups.setdefault(label, []).append(curve)
    curves = [curve for group in groups.values() for curve in group]
    try:
        to_marl_eval(curves)  # refuses two runs of one algorithm and seed before any file is written
    except ValueError as error:
        print(f"formation-marl curves: error: {error}", file=sys.stderr)
        return 2
    written = [save_curves(f"{args.out}.curves.json", curves), write_marl_eval(f"{args.out}.marl-eval.json", curves)]
    written.append(plot_curves(f"{args.out}.png", groups, title=f"{', '.join(groups)} on {task_name}",
                               references={"expert": 1.0}))
    print("wrote " + ", ".join(written))
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_curves(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
