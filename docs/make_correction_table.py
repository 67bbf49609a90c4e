"""Score corrections to a law against that law, start by start: the table of docs/evolution.md.

    python docs/make_correction_table.py --law fitted-law-alternating \\
        --policy runs/es-s0/policy.pt --policy runs/es-s1/policy.pt --policy runs/es-s2/policy.pt \\
        --out docs/figures/es-correction

One ``formation-marl eval --no-plots`` per task set (``--task``, default: the default suite and
``fresh:16``) over the law and every policy, written to ``OUT-TASKS/scores.json``. Per policy and
task set: its suite mean score and the law's, and the paired difference (per start the policy's
score minus the law's, the mean over tasks of the task means, with its 95% stratified bootstrap
interval), and the task whose mean difference is lowest. Prints the markdown table and writes it
to ``OUT.md``. ``--horizon`` runs every episode that many steps instead of the task's (eval's
``--horizon``). ``--from-scores`` makes the table from the ``scores.json`` files already there.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys
from typing import Dict, List, Sequence, Tuple

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from eval.cli import run_eval  # noqa: E402
from eval.scores import aggregate  # noqa: E402


def folder_name(out: str, tasks: str) -> pathlib.Path:
    """The eval folder of one task set (``fresh:16`` -> ``OUT-fresh-16``)."""
    return pathlib.Path(f"{out}-{re.sub(r'[^A-Za-z0-9]+', '-', tasks)}")


def paired_differences(report: Dict, policy: str, law: str) -> Dict[str, np.ndarray]:
    """Per task, the policy's score minus the law's at each start where both are defined."""
    differences = {}
    for task, entry in report["tasks"].items():
        mine = np.asarray(entry["policies"][policy]["per_episode"]["score"], dtype=float)
        theirs = np.asarray(entry["policies"][law]["per_episode"]["score"], dtype=float)
        usable = np.isfinite(mine) & np.isfinite(theirs)
        if usable.any():
            differences[task] = mine[usable] - theirs[usable]
    return differences


def comparison(report: Dict, policy: str, law: str) -> Tuple[float, float, Dict[str, float], str, float]:
    """The policy's and the law's suite mean, the paired difference's mean and interval, and the
    task with the lowest mean difference and that difference."""
    means = [report["aggregate"][name]["mean"]["value"] for name in (policy, law)]
    differences = paired_differences(report, policy, law)
    interval = aggregate(differences)["mean"]
    task_means = {task: float(np.mean(values)) for task, values in differences.items()}
    lowest = min(task_means, key=task_means.get)
    return means[0], means[1], interval, lowest, task_means[lowest]


def table(reports: Dict[str, Dict], policies: Sequence[str], law: str) -> str:
    lines = ["| policy | tasks | mean | law's mean | paired difference [95% CI] | lowest task (difference) |",
             "|---|---|---|---|---|---|"]
    for policy in policies:
        for tasks, report in reports.items():
            mean, law_mean, interval, lowest, low = comparison(report, policy, law)
            lines.append(f"| `{policy}` | {tasks} | {mean:.3f} | {law_mean:.3f} | {interval['value']:+.4f} "
                         f"[{interval['ci_low']:+.4f}, {interval['ci_high']:+.4f}] | {lowest} ({low:+.4f}) |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--law", required=True, help="the law the corrections sit on (a built-in policy name or a policy file)")
    parser.add_argument("--policy", action="append", required=True, help="a correction's policy file (repeatable)")
    parser.add_argument("--task", action="append", help="a task set of eval's --task (repeatable; "
                                                         "default: default and fresh:16)")
    parser.add_argument("--horizon", type=int, help="steps per episode (default: each task's)")
    parser.add_argument("--out", required=True, help="PREFIX of the table and the eval folders")
    parser.add_argument("--from-scores", action="store_true", help="use the eval folders' scores.json as they are")
    args = parser.parse_args(argv)
    task_sets: List[str] = args.task or ["default", "fresh:16"]
    reports = {}
    for tasks in task_sets:
        folder = folder_name(args.out, tasks)
        if not args.from_scores:
            policies = [argument for name in (args.law, *args.policy) for argument in ("--policy", name)]
            horizon = ["--horizon", str(args.horizon)] if args.horizon is not None else []
            if run_eval([*policies, "--task", tasks, *horizon, "--no-plots", "--out", str(folder), "--no-progress"]) != 0:
                return 1
        reports[tasks] = json.loads((folder / "scores.json").read_text())
    text = table(reports, args.policy, args.law)
    pathlib.Path(f"{args.out}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
