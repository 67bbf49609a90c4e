"""``formation-marl alignment``: does a reward order policies as the score does?

    formation-marl alignment --out results/alignment
    formation-marl alignment --env reward_transform=none --gamma 0.99 1 --out results/alignment-untransformed
    formation-marl alignment --task paper-1-v1 --policy expert --policy scaled-expert:0.8 --policy checkpoints/x.pt

Writes ``alignment.json`` (every start's scores and returns) and ``alignment.md`` (the fraction of
pairs ordered as the score, overall and per task) into ``--out`` (:mod:`eval.alignment`).
Exit codes: 0 on success, 2 for a usage error.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Dict, Sequence

from tqdm import tqdm

from eval.alignment import (
    DEFAULT_LADDER,
    REWARD_FIELDS,
    RewardSpec,
    alignment_markdown,
    measure_alignment,
    write_alignment,
)
from eval.cli import MAX_EPISODES
from eval.policies import PolicyLoadError, builtin_policy_names, make_policy
from eval.suite import UnknownTaskError, resolve_tasks

__all__ = ["run_alignment"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="formation-marl alignment",
        description="The fraction of pairs of policies (per start, scores apart by --min-score-gap) whose returns "
                    "under a reward order them as their scores do.",
    )
    parser.add_argument("--task", action="append", metavar="TASK",
                        help="task id, suite or fresh:K[:S] (repeatable; default: the default suite)")
    parser.add_argument("--policy", action="append", metavar="NAME_OR_PATH",
                        help=f"a policy of the ladder: a built-in ({', '.join(builtin_policy_names())}) or a checkpoint "
                             f"(repeatable; default: {', '.join(DEFAULT_LADDER)})")
    parser.add_argument("--env", action="append", default=[], metavar="FIELD=VALUE",
                        help=f"a reward field of the env ({', '.join(REWARD_FIELDS)}), VALUE read as JSON (repeatable)")
    parser.add_argument("--gamma", type=float, nargs="+", default=[0.99, 1.0], metavar="G",
                        help="discounts per control step, each in (0, 1] (default 0.99 1)")
    parser.add_argument("--episodes", type=int, default=4, metavar="K", help="starts per task (default 4)")
    parser.add_argument("--min-score-gap", type=float, default=0.02, metavar="D",
                        help="a pair counts where the two scores differ by at least D (default 0.02)")
    parser.add_argument("--score-range", type=float, nargs=2, default=[0.5, 2.0], metavar=("LOW", "HIGH"),
                        help="both scores of a pair lie in [LOW, HIGH] (the near-expert policies; default 0.5 2)")
    parser.add_argument("--out", default="results/alignment", metavar="DIR", help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def _env_fields(entries: Sequence[str], parser: argparse.ArgumentParser) -> Dict[str, Any]:
    values: Dict[str, Any] = {}
    for entry in entries:
        name, separator, text = entry.partition("=")
        if not separator or not name:
            parser.error(f"argument --env: {entry!r} is not FIELD=VALUE")
        try:
            values[name] = json.loads(text)
        except json.JSONDecodeError:
            values[name] = text
    return values


def run_alignment(argv: Sequence[str]) -> int:
    """``formation-marl alignment``; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(list(argv))
    if not 1 <= args.episodes <= MAX_EPISODES:
        parser.error(f"argument --episodes: must be in 1..{MAX_EPISODES}, got {args.episodes}")
    if not math.isfinite(args.min_score_gap) or args.min_score_gap < 0:
        parser.error(f"argument --min-score-gap: must be a number >= 0, got {args.min_score_gap}")
    low, high = args.score_range
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        parser.error(f"argument --score-range: must be two finite numbers LOW < HIGH, got {low} {high}")
    try:
        spec = RewardSpec(_env_fields(args.env, parser), tuple(args.gamma))
        tasks = resolve_tasks(args.task or ["default"])
    except (ValueError, TypeError, UnknownTaskError) as error:
        print(f"formation-marl alignment: error: {error.args[0] if error.args else error}", file=sys.stderr)
        return 2
    ladder = list(dict.fromkeys(args.policy or DEFAULT_LADDER))
    if len(ladder) < 2:
        parser.error(f"argument --policy: the ladder needs at least 2 policies, got {ladder}")
    references = len({"expert", "zero"} - set(ladder))
    with tqdm(total=len(tasks) * (len(ladder) + references), desc="alignment", unit="rollout",
              disable=args.no_progress) as bar:
        def progress(task_id: str, policy: str) -> None:
            bar.set_postfix_str(f"{task_id} {policy}")
            bar.update(1)

        try:
            report = measure_alignment(tasks, ladder, spec, make_policy, args.episodes, args.min_score_gap,
                                       (low, high), progress)
        except PolicyLoadError as error:
            print(f"formation-marl alignment: error: {error}", file=sys.stderr)
            return 2
    paths = write_alignment(report, args.out)
    print(alignment_markdown(report).split("\n| task")[0].strip())
    for gamma, cell in report["overall"].items():
        fraction = "no pair" if cell["fraction"] is None else f"{100 * cell['fraction']:.1f}%"
        print(f"gamma {gamma}: {fraction} of {cell['pairs']} pairs ordered as the score")
    print(f"wrote {', '.join(paths)}")
    return 0
