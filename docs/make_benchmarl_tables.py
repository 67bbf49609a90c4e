"""Score BenchMARL runs on held-out starts: the reference table and learning curves of docs/benchmarl.md.

    python docs/make_benchmarl_tables.py --runs runs/benchmarl --task paper-1-v1 \\
        --algorithms mappo ippo masac isac maddpg --seeds 0 1 2 --out docs/figures/benchmarl-paper-1

    python docs/make_benchmarl_tables.py --runs runs/benchmarl --prefix family- --task default \\
        --algorithms ippo mappo --seeds 0 --out docs/figures/benchmarl-small-family --no-curves

``RUNS/PREFIXALGORITHM-sSEED`` are ``formation-marl train benchmarl`` folders. One
``formation-marl eval`` over every run's ``policy.pt`` (``OUT-eval/scores.json``), then per
algorithm the seeds' starts pooled per task: IQM and mean score (stratified over the tasks)
with 95% bootstrap intervals, the geometric-mean error ratio to the expert, the converged and
wound fractions, the mean collision fraction and effort over tasks and seeds, and the frames
and training wall clock of a run.
Prints the markdown table and writes it to ``OUT.md``; ``formation-marl curves`` on every
run's snapshots writes ``OUT.curves.json``, ``OUT.marl-eval.json`` (every algorithm in one
file) and ``OUT.png``. With ``--no-curves`` only the table is made. A run that stopped before
writing ``policy.pt`` (a diverged one) is scored by its last snapshot, and the script says so.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Dict, List, Sequence

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from baselines.checkpoints import read_mlp_checkpoint  # noqa: E402
from eval.cli import run_eval  # noqa: E402
from eval.scores import aggregate, geometric_mean  # noqa: E402
from formation_marl_cli.curves import run_curves  # noqa: E402


def _interval(entry: Dict[str, float]) -> str:
    return f"{entry['value']:.3f} [{entry['ci_low']:.3f}, {entry['ci_high']:.3f}]"


def run_policy(run: str) -> str:
    """The run's ``policy.pt``; for a run that diverged before writing it, its last snapshot."""
    policy = pathlib.Path(run) / "policy.pt"
    if policy.is_file():
        return str(policy)
    snapshots = sorted((pathlib.Path(run) / "snapshots").glob("step_*.pt"))
    if not snapshots:
        raise SystemExit(f"no policy.pt and no snapshot in {run}")
    print(f"note: {run} has no policy.pt (the run did not finish); scoring its last snapshot {snapshots[-1]}",
          file=sys.stderr)
    return str(snapshots[-1])


def algorithm_row(report: Dict, algorithm: str, runs: Sequence[str]) -> str:
    """The table row of ``algorithm`` from its ``runs``' policies in the eval ``report``: the
    seeds' starts pooled per task, the score's IQM and mean stratified over the tasks."""
    scores: Dict[str, List[float]] = {}
    ratios: Dict[str, List[float]] = {}
    converged: List[bool] = []
    wound: List[bool] = []
    collisions, effort, frames, seconds = [], [], [], []
    for task, entry in report["tasks"].items():
        expert = np.asarray(entry["policies"]["expert"]["per_episode"]["formation_error"])
        for run in runs:
            result = entry["policies"][run_policy(run)]
            episodes = result["per_episode"]
            scores.setdefault(task, []).extend(episodes["score"])
            ratios.setdefault(task, []).extend((np.asarray(episodes["formation_error"]) / expert).tolist())
            converged += [value is not None and math.isfinite(value) for value in episodes["convergence_time"]]
            wound += [value != 1 for value in episodes["winding_number"]]
            collisions.append(result["collision_fraction"])
            effort.append(result["control_effort"])
    for run in runs:
        extra = read_mlp_checkpoint(run_policy(run)).get("extra", {})
        frames.append(extra.get("frames", extra.get("step", 0)))
        seconds.append(extra.get("train_seconds", math.nan))
    pooled = aggregate({task: np.asarray(values, dtype=float) for task, values in scores.items()})
    ratio = geometric_mean({task: np.asarray(values) for task, values in ratios.items()})
    return (f"| {algorithm} | {len(runs)} | {_interval(pooled['iqm'])} | {_interval(pooled['mean'])} | {ratio['value']:.2f} | "
            f"{np.mean(converged):.2f} | {np.mean(wound):.2f} | {np.mean(collisions):.2f} | {np.mean(effort):.3f} | "
            f"{int(np.mean(frames)):,} | {np.mean(seconds) / 60:.1f} min |")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", required=True, help="the folder of the PREFIXALGORITHM-sSEED run folders")
    parser.add_argument("--prefix", default="", help="the run folders' common prefix (e.g. family-)")
    parser.add_argument("--task", default="paper-1-v1", help="the evaluation tasks or suite (eval's --task)")
    parser.add_argument("--algorithms", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--out", required=True, help="PREFIX of the table, the eval report and the curves")
    parser.add_argument("--no-curves", action="store_true", help="the table only")
    args = parser.parse_args(argv)
    runs = {algorithm: [str(pathlib.Path(args.runs) / f"{args.prefix}{algorithm}-s{seed}") for seed in args.seeds]
            for algorithm in args.algorithms}
    eval_folder = f"{args.out}-eval"
    policies = [argument for group in runs.values() for run in group for argument in ("--policy", run_policy(run))]
    if run_eval([*policies, "--task", args.task, "--no-plots", "--out", eval_folder, "--no-progress"]) != 0:
        return 1
    report = json.loads((pathlib.Path(eval_folder) / "scores.json").read_text())
    lines = ["| algorithm | seeds | score IQM [95% CI] | mean [95% CI] | error ratio | converged | wound | collisions | "
             "effort | frames | wall clock per run |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    lines += [algorithm_row(report, algorithm, group) for algorithm, group in runs.items()]
    table = "\n".join(lines) + "\n"
    pathlib.Path(f"{args.out}.md").write_text(table)
    print(table)
    if not args.no_curves:
        labelled = [argument for algorithm, group in runs.items() for run in group
                    for argument in ("--run", f"{algorithm}={run}")]
        return run_curves([*labelled, "--task", args.task, "--out", args.out])
    return 0


if __name__ == "__main__":
    sys.exit(main())
