"""The table of docs/challenges.md: how far each challenge task's perturbation degrades the
paper's law, and the predictive and lookahead experts beside it.

    python -m eval.challenges --episodes 8 > /tmp/challenges.md

Per task: the expert's mean formation error on the task and on the same task without its
perturbation (:meth:`eval.suite.EvalTask.without_perturbations`: the same starts), their
ratio, the expert's converged, wound and collision fractions, the predictive expert's score
(1 = the expert, 0 = the zero policy, both under the same conditions) and error ratio, and the
lookahead expert's score (the predictive expert predicting across the observation delay too).
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional, Sequence

import numpy as np

from eval.policies import make_policy
from eval.scores import evaluate_policy, expert_ratios, log_scores
from eval.suite import SUITES, TASKS

__all__ = ["challenge_table"]

HEADER = (
    "| task | N | expert error | without the perturbation | degradation | converged | wound | collisions "
    "| predictive-expert score | predictive-expert error ratio | lookahead-expert score |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|"
)


def _run(task, name: str, episodes: Optional[int]):
    return evaluate_policy(task, name, lambda simulator: make_policy(name, simulator, seed=0), episodes)


def challenge_table(task_ids: Sequence[str], episodes: Optional[int] = None) -> str:
    """The Markdown table for ``task_ids`` with the first ``episodes`` starts of each."""
    rows: List[str] = [HEADER]
    for task_id in task_ids:
        task = TASKS[task_id]
        expert, predictive, lookahead, zero = (_run(task, name, episodes)
                                               for name in ("expert", "predictive-expert", "lookahead-expert", "zero"))
        nominal = _run(task.without_perturbations(), "expert", episodes)
        error, nominal_error = (result.metrics["formation_error"] for result in (expert, nominal))
        scores, lookahead_scores = (log_scores(result.metrics["formation_error"], error, zero.metrics["formation_error"])
                                    for result in (predictive, lookahead))
        ratio = np.exp(np.mean(np.log(expert_ratios(predictive.metrics["formation_error"], error))))
        metrics = expert.metrics
        rows.append(
            f"| {task_id} | {task.num_agents} | {error.mean():.4f} | {nominal_error.mean():.4f} "
            f"| {np.exp(np.mean(np.log(error / nominal_error))):.2f} | {np.mean(~np.isnan(metrics['convergence_time'])):.2f} "
            f"| {np.mean(metrics['winding_number'] != 1):.2f} | {np.mean(metrics['collided']):.2f} "
            f"| {np.nanmean(scores):.3f} | {ratio:.2f} | {np.nanmean(lookahead_scores):.3f} |"
        )
    return "\n".join(rows)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.challenges", description=__doc__.splitlines()[0])
    parser.add_argument("--task", action="append", help="task ids (default: the challenge suite)")
    parser.add_argument("--episodes", type=int, default=None, help="starts per task (default: the task's)")
    args = parser.parse_args(argv)
    task_ids = [name for entry in (args.task or SUITES["challenge"]) for name in str(entry).split(",") if name]
    print(challenge_table(task_ids, args.episodes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
