"""The ``formation-marl`` command: ``eval``, ``tasks``, ``leaderboard``, ``paper``, ``analyze``,
``dataset``, ``train``, ``curves``, ``alignment`` and ``convert`` subcommands.

``formation-marl eval`` scores policies against the expert on the task suite
(:func:`eval.cli.run_eval`), ``tasks`` lists the suite (:func:`eval.cli.run_tasks`),
``leaderboard`` rebuilds the results pages from committed score files
(:func:`eval.leaderboard.run_leaderboard`),
``paper`` simulates the paper's three examples (:func:`eval.paper_examples.main`),
``analyze`` prints the paper's theory for a formation
(:func:`formation_marl_cli.analyze.run_analyze`), ``dataset`` collects expert episodes
(:func:`train.cli.run_dataset`) and ``train`` runs a trainer of the trainer shell
(:func:`train.cli.run_train`). Exit codes: 0 on success, 2 for a usage error. Plots are drawn with matplotlib's non-interactive ``Agg`` backend unless the
``MPLBACKEND`` environment variable names another.
"""

from __future__ import annotations

import os
import sys
from typing import Optional, Sequence

import matplotlib

if "MPLBACKEND" not in os.environ:
    # The commands only write image files; an interactive backend would need a display.
    matplotlib.use("Agg")

# Imported after the backend is chosen: eval's plotting modules import pyplot.
from eval.cli import run_eval, run_tasks  # noqa: E402
from eval.leaderboard import run_leaderboard  # noqa: E402
from eval.paper_examples import main as run_paper  # noqa: E402
from formation_marl_cli.alignment import run_alignment  # noqa: E402
from formation_marl_cli.analyze import run_analyze  # noqa: E402
from formation_marl_cli.convert import run_convert  # noqa: E402
from formation_marl_cli.curves import run_curves  # noqa: E402
from train.cli import run_dataset, run_train  # noqa: E402
from train.registry import trainer_names  # noqa: E402

__all__ = ["USAGE", "main"]

USAGE = f"""usage: formation-marl {{eval,tasks,paper,analyze,dataset,train,curves,leaderboard,alignment,convert}} [options]

  eval         score policies against the expert on the task suite (scores.json, scores.md, plots)
  tasks        list the evaluation tasks and suites
  paper        simulate the paper's three examples with the expert (figures + final-error table)
  analyze      the paper's theory for a formation: eigenvalues, convergence rates, stability
  dataset      collect expert episodes into a data set (native HDF5 or Minari)
  train        train a policy: train {{{'|'.join(trainer_names())}}}, or train --resume DIR (any trainer)
  curves       learning curves of training runs' snapshots on held-out starts (JSON, marl-eval JSON, PNG)
  leaderboard  rebuild docs/results.md, the README's leaderboard and its figure from docs/leaderboard/
  alignment    whether a reward orders policies as the score does (pairs ordered alike, per task)
  convert      an SB3 .zip or an RLlib checkpoint as a .pt checkpoint, the format that loads without running code

Run `formation-marl COMMAND --help` for a command's options."""


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Console entry point ``formation-marl``; ``argv`` defaults to ``sys.argv[1:]``.
    Returns the exit code."""
    try:
        return _dispatch(argv)
    except BrokenPipeError:
        # The reader went away (``formation-marl tasks | head``): not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _dispatch(argv: Optional[Sequence[str]]) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    if not arguments or arguments[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if arguments else 2
    command, rest = arguments[0], arguments[1:]
    if command == "eval":
        return run_eval(rest)
    if command == "tasks":
        return run_tasks(rest)
    if command == "leaderboard":
        return run_leaderboard(rest)
    if command == "paper":
        return run_paper(rest)
    if command == "analyze":
        return run_analyze(rest)
    if command == "dataset":
        return run_dataset(rest)
    if command == "train":
        return run_train(rest)
    if command == "curves":
        return run_curves(rest)
    if command == "alignment":
        return run_alignment(rest)
    if command == "convert":
        return run_convert(rest)
    print(f"formation-marl: unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
