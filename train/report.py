"""Summaries and learning curves from ``formation-marl eval`` reports (``scores.json`` files).

    python -m train.report summary results/bc-general/scores.json
    python -m train.report curve --point bc:LABELS:results/a/scores.json --point dagger:LABELS:results/b/scores.json --out docs/learning_curve.png

Only the report files are read: training never imports the evaluation code.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple

from formation_marl.io import atomic_write

__all__ = ["summarize", "plot_learning_curve", "main"]

REFERENCE_POLICIES = ("expert", "zero")


def _load(path: str) -> Dict[str, Any]:
    with open(path, encoding="utf-8") as stream:
        return json.load(stream)


def _learned_policy(report: Dict[str, Any], policy: Optional[str]) -> str:
    if policy is not None:
        return policy
    learned = [name for name in report["policies"] if name not in REFERENCE_POLICIES and not name.startswith(("random", "scaled-expert"))]
    if len(learned) != 1:
        raise ValueError(f"name the policy to summarise; the report has {report['policies']}")
    return learned[0]


def summarize(path: str, policy: Optional[str] = None) -> Dict[str, Any]:
    """IQM and mean score with intervals, the median over tasks of the error ratio to the
    expert, the lowest task score and its task, for one policy of a report."""
    report = _load(path)
    name = _learned_policy(report, policy)
    aggregate = report["aggregate"][name]
    task_scores = {task: entry["policies"][name]["score"] for task, entry in report["tasks"].items()}
    task_ratios = {task: entry["policies"][name]["error_ratio"]["value"] for task, entry in report["tasks"].items()}
    worst = min(task_scores, key=lambda task: task_scores[task])
    return {
        "policy": name,
        "iqm": aggregate["iqm"],
        "mean": aggregate["mean"],
        "median_error_ratio": statistics.median(task_ratios.values()),
        "worst_task": worst,
        "worst_score": task_scores[worst],
        "task_scores": task_scores,
        "task_error_ratios": task_ratios,
        "score_definition": report.get("score_definition", ""),
    }


def plot_learning_curve(points: Sequence[Tuple[str, int, str]], out: str, policy: Optional[str] = None) -> str:
    """Two panels against expert-labelled agent-steps, one line per method: the suite's IQM
    score with its 95% interval, and the mean score of the per-task means with the lowest task score."""
    import matplotlib.pyplot as plt

    methods: Dict[str, List[Tuple[int, Dict[str, Any]]]] = {}
    for method, labels, path in points:
        methods.setdefault(method, []).append((labels, summarize(path, policy)))
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for index, (method, rows) in enumerate(methods.items()):
        rows.sort(key=lambda row: row[0])
        color = f"C{index}"
        labels = [row[0] for row in rows]
        left.plot(labels, [row[1]["iqm"]["value"] for row in rows], marker="o", color=color, label=method)
        left.fill_between(labels, [row[1]["iqm"]["ci_low"] for row in rows], [row[1]["iqm"]["ci_high"] for row in rows],
                          color=color, alpha=0.2)
        right.plot(labels, [row[1]["mean"]["value"] for row in rows], marker="o", color=color, label=f"{method}: mean")
        right.plot(labels, [row[1]["worst_score"] for row in rows], marker="v", linestyle=":", color=color,
                   label=f"{method}: lowest task")
    for axis, title in ((left, "IQM score [95% CI]"), (right, "mean score and lowest task score")):
        axis.axhline(1.0, color="grey", linestyle="--", linewidth=1)
        axis.set_xscale("log")
        axis.set_xlabel("expert-labelled agent-steps")
        axis.set_title(title)
        axis.legend(fontsize=8)
    left.set_ylabel("score (log scale, 1 = expert, 0 = zero action)")
    figure.tight_layout()
    atomic_write(out, lambda temporary: figure.savefig(temporary, dpi=120, format="png"))
    plt.close(figure)
    return out


def _point(text: str) -> Tuple[str, int, str]:
    method, labels, path = text.split(":", 2)
    return method, int(labels), path


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.report")
    commands = parser.add_subparsers(dest="command", required=True)
    summary = commands.add_parser("summary", help="one policy's aggregate figures from a scores.json")
    summary.add_argument("report")
    summary.add_argument("--policy")
    curve = commands.add_parser("curve", help="suite scores against expert-labelled steps")
    curve.add_argument("--point", action="append", type=_point, required=True, metavar="METHOD:LABELS:SCORES_JSON")
    curve.add_argument("--policy")
    curve.add_argument("--out", required=True)
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.command == "summary":
        result = summarize(args.report, args.policy)
        print(f"policy {result['policy']}: IQM {result['iqm']['value']:.3f} [{result['iqm']['ci_low']:.3f}, "
              f"{result['iqm']['ci_high']:.3f}], mean {result['mean']['value']:.3f}, median error ratio "
              f"{result['median_error_ratio']:.3f}, lowest task {result['worst_task']} {result['worst_score']:.3f}")
        for task, score in result["task_scores"].items():
            print(f"  {task}: score {score:.3f}, error ratio {result['task_error_ratios'][task]:.3f}")
        return 0
    print(plot_learning_curve(args.point, args.out, args.policy))
    return 0


if __name__ == "__main__":
    sys.exit(main())
