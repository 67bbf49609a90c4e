"""How far ahead a predictive law should predict under an observation delay: the table of
docs/challenges.md.

    python docs/make_lead_table.py --delay 2 --delay 5 --lead 0.5 1.5 2.5 3.5 5.5 --out docs/figures/lead-table

For each delay ``k``, each law (the paper's gains and ``fitted-law``'s) and each lead (control
periods the law predicts ahead, :func:`formation_marl.prediction.predictive_expert_action`):

* on training formations, its score against the paper's law under the same delay: 30 held-out
  formations of the small family (the block that snapshot selection scores on, which no trainer
  trains on), 4 starts each, the mean of the per-formation mean log scores
  (:func:`train.data.scoring.score_learners`). This is where a lead may be chosen;
* on the evaluation's ``challenge-delay-k-v1`` task (8 held-out starts), its mean log score
  against the paper's law there, for reading only.

Prints the markdown table and writes it to ``OUT.md`` with the numbers in ``OUT.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Dict, List, Sequence

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from baselines import LimitCycleExpert  # noqa: E402
from eval.policies import FITTED_LAWS, make_policy  # noqa: E402
from eval.scores import evaluate_policy, log_scores  # noqa: E402
from eval.suite import get_task  # noqa: E402
from formation_marl import ObservationLayout  # noqa: E402
from formation_marl.controller import ExpertGains  # noqa: E402
from formation_marl.io import atomic_write_text  # noqa: E402
from formation_marl.prediction import predictive_expert_action  # noqa: E402
from train.data.family import START_ROUNDS, snapshot_selection_scenarios  # noqa: E402
from train.data.scoring import score_learners  # noqa: E402

LAWS: Dict[str, ExpertGains] = {"paper's gains": ExpertGains(), "fitted-law gains": FITTED_LAWS["fitted-law"]}
FRENET = ObservationLayout.for_action_frame("frenet")
HORIZON = 300


def training_scores(delay: int, leads: Sequence[float], formations: int, episodes: int) -> Dict[str, List[float]]:
    """Per law, the score of each lead on held-out training formations under ``delay``."""
    scenarios = [scenario.under({"observation_delay": delay})
                 for scenario in snapshot_selection_scenarios("small", formations, [])]
    # The control period the formations run at, which the law's prediction must use.
    dt = scenarios[0].env_config(HORIZON).dt
    scores = {}
    for name, gains in LAWS.items():
        learners = [lambda observations, gains=gains, lead=lead: predictive_expert_action(
            np.asarray(observations, dtype=np.float64), FRENET, gains, dt, lead=lead) for lead in leads]
        rows, _ = score_learners(learners, scenarios, HORIZON, episodes, 0, START_ROUNDS["snapshot_selection"])
        scores[name] = [row["objective"] for row in rows]
    return scores


def challenge_scores(delay: int, leads: Sequence[float]) -> Dict[str, List[float]]:
    """Per law, the mean log score of each lead on ``challenge-delay-{delay}-v1``."""
    task = get_task(f"challenge-delay-{delay}-v1")
    expert, zero = (evaluate_policy(task, name, lambda simulator, name=name: make_policy(name, simulator)).metrics[
        "formation_error"] for name in ("expert", "zero"))
    scores = {}
    for name, gains in LAWS.items():
        scores[name] = []
        for lead in leads:
            result = evaluate_policy(task, "law", lambda simulator, gains=gains, lead=lead: LimitCycleExpert(
                simulator, lam1=gains.lam1, lam2=gains.lam2, mu=gains.mu, sigma=gains.sigma, predictive=True,
                lead=lead))
            scores[name].append(float(np.nanmean(log_scores(result.metrics["formation_error"], expert, zero))))
    return scores


def table(results: Dict[str, Dict], leads: Sequence[float]) -> str:
    lines = ["| delay | law | " + " | ".join(f"lead {lead:g}" for lead in leads) + " |",
             "|---|---|" + "---|" * len(leads)]
    for delay, parts in results.items():
        for name in LAWS:
            training, challenge = parts["training"][name], parts["challenge"][name]
            best = int(np.argmax(training))
            cells = [f"{'**' if index == best else ''}{train:.3f}{'**' if index == best else ''} / {test:.3f}"
                     for index, (train, test) in enumerate(zip(training, challenge))]
            lines.append(f"| {delay} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--delay", type=int, action="append", required=True, help="observation delay in steps")
    parser.add_argument("--lead", type=float, nargs="+", required=True, help="leads in control periods")
    parser.add_argument("--formations", type=int, default=30)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--out", required=True, help="writes OUT.md and OUT.json")
    args = parser.parse_args(argv)
    results = {}
    for delay in args.delay:
        results[str(delay)] = {"training": training_scores(delay, args.lead, args.formations, args.episodes),
                               "challenge": challenge_scores(delay, args.lead)}
        print(f"delay {delay}: done", file=sys.stderr)
    text = table(results, args.lead)
    atomic_write_text(f"{args.out}.md", text + "\n")
    atomic_write_text(f"{args.out}.json", json.dumps({"leads": args.lead, "results": results}, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
