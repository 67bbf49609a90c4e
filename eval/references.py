"""The MARL references of the results page: learners trained from scratch at a citable budget, several seeds each.

The data lives beside the leaderboard's (``docs/leaderboard/``): a manifest,
``references.json``, and one ``scores.json`` of ``formation-marl eval`` per reference, in
which every seed's run is one ``--policy``. The manifest lists each reference: its ``label``,
the ``algorithm`` and ``library``, what it was ``trained_on``, its ``agent_steps`` (per seed),
``runs`` (training seed → the ``--policy`` name its run has in the score file), the ``scores``
file (relative to the data folder), the ``train`` command, the ``curves`` (marl-eval JSON files,
relative to ``docs/``) and the ``docs`` page that discusses it.

A reference's score pools its seeds: per task, the starts of every seed form one stratum of
the same stratified bootstrap as a single policy's (:func:`eval.scores.aggregate`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Sequence

import numpy as np

from eval.report_files import format_interval, format_number, load_score_file, read_manifest
from eval.scores import aggregate

__all__ = ["REFERENCES_MANIFEST", "Reference", "ReferenceDataError", "load_references", "references_section"]

REFERENCES_MANIFEST = "references.json"
REFERENCE_KEYS = ("label", "algorithm", "library", "trained_on", "agent_steps", "runs", "scores", "train", "curves", "docs")


class ReferenceDataError(ValueError):
    """Reference data that cannot make the page; the message names the file and why."""


@dataclass(frozen=True)
class Reference:
    """One reference: its manifest fields and the score file of its seeds' runs."""

    label: str
    algorithm: str
    library: str
    trained_on: str
    agent_steps: int
    runs: Mapping[int, str]
    scores: str
    train: str
    curves: Sequence[str]
    docs: str
    report: Mapping[str, Any]

    @property
    def tasks(self) -> List[str]:
        return list(self.report["tasks"])

    def seed_summary(self, seed: int) -> Mapping[str, Any]:
        """The score file's aggregate of one training seed's run."""
        return self.report["aggregate"][self.runs[seed]]

    def pooled(self) -> Dict[str, Any]:
        """IQM and mean over tasks × seeds × starts, each task's starts of every seed one stratum."""
        by_task = {
            task_id: np.concatenate([_scores(task["policies"][policy]) for policy in self.runs.values()])
            for task_id, task in self.report["tasks"].items()
        }
        return aggregate(by_task, seed=self.report["seed"], resamples=self.report["bootstrap_resamples"])

    def converged(self) -> float:
        """Mean over seeds of the fraction of starts that converged (mean over tasks)."""
        return float(np.mean([self.seed_summary(seed)["converged_fraction"] for seed in self.runs]))


def _scores(summary: Mapping[str, Any]) -> np.ndarray:
    # scores.json writes an undefined score as null.
    return np.array([np.nan if value is None else value for value in summary["per_episode"]["score"]], dtype=np.float64)


def _read_manifest(path: str) -> List[Dict[str, Any]]:
    references = read_manifest(path, "references", REFERENCE_KEYS, ReferenceDataError, "references", "reference")
    for index, item in enumerate(references):
        runs = item["runs"]
        if not isinstance(runs, dict) or len(runs) < 2 or not all(key.isdigit() for key in runs):
            raise ReferenceDataError(f"{path}: references[{index}].runs must map two or more training seeds to "
                                 f"the runs' --policy names, got {runs!r}")  # fmt: skip
        if not isinstance(item["agent_steps"], int) or item["agent_steps"] <= 0:
            raise ReferenceDataError(f"{path}: references[{index}].agent_steps must be a positive integer, got {item['agent_steps']!r}")
    return references


def load_references(data_dir: str) -> List[Reference]:
    """The references in ``data_dir``, in the manifest's order.

    Raises:
        ReferenceDataError: a missing or unreadable file, a score file that does not score a run the
            manifest names, or one whose runs were not scored on the same starts.
    """
    manifest = os.path.join(data_dir, REFERENCES_MANIFEST)
    references = []
    for item in _read_manifest(manifest):
        path = os.path.join(data_dir, item["scores"])
        report = load_score_file(path, ReferenceDataError, f"named by {manifest} for {item['label']}")
        runs = {int(seed): policy for seed, policy in sorted(item["runs"].items(), key=lambda pair: int(pair[0]))}
        missing = [policy for policy in runs.values() if policy not in report["policies"]]
        if missing:
            raise ReferenceDataError(f"{path}: does not score {missing} (the runs of {item['label']} in {manifest}); "
                                 f"it scores {report['policies']}")  # fmt: skip
        references.append(Reference(report=report, **{**item, "runs": runs, "curves": list(item["curves"])}))
    return references


def _scored_on(reference: Reference) -> str:
    tasks = reference.report["tasks"]
    starts = sum(task["episodes"] for task in tasks.values())
    names = f"`{reference.tasks[0]}`" if len(tasks) == 1 else f"{len(tasks)} tasks, N ≤ {max(t['num_agents'] for t in tasks.values())}"
    return f"{names}, {starts} starts per seed"


def references_section(references: Sequence[Reference], data_link: str) -> List[str]:
    """The results page's section on the references: one row each, then the commands behind them."""
    lines = [
        "## MARL references from scratch",
        "",
        "Learners with no demonstration or law inside, trained for the agent-steps shown on each seed. IQM and "
        "mean pool the seeds: per task, every seed's starts form one stratum of the bootstrap. Each is scored on "
        "the tasks it is meant for (one formation: that task's held-out starts; the small family: the suite's "
        "tasks with N ≤ 12), where the expert scores 1.",
        "",
        "| reference | algorithm | library | trained on | agent-steps per seed | scored on | seeds | IQM [95% CI] | "
        "mean [95% CI] | IQM per seed | converged | curves |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for reference in references:
        pooled = reference.pooled()
        per_seed = ", ".join(format_number(reference.seed_summary(seed)["iqm"]["value"]) for seed in reference.runs)
        curves = ", ".join(f"[{os.path.basename(path)}]({path})" for path in reference.curves)
        lines.append(
            f"| [`{reference.label}`]({reference.docs}) | {reference.algorithm} | {reference.library} | "
            f"{reference.trained_on} | {reference.agent_steps / 1e6:.1f} M | {_scored_on(reference)} | "
            f"{', '.join(str(seed) for seed in reference.runs)} | {format_interval(pooled['iqm'])} | "
            f"{format_interval(pooled['mean'])} | {per_seed} | {format_number(reference.converged(), 2)} | {curves} |"
        )
    lines += ["", "| reference | training command | score file | scoring command |", "|---|---|---|---|"]
    for reference in references:
        command = reference.report.get("command")
        scoring = " ".join(str(part) for part in command) if command else "not recorded"
        lines.append(f"| `{reference.label}` | `{reference.train}` | [{reference.scores}]({data_link}/{reference.scores}) | "
                     f"`{scoring}` |")  # fmt: skip
    return lines + [""]
