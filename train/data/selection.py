"""The one policy selector of every trainer: among a run's candidate policies (DAgger's rounds,
PPO's snapshots), ship the one that scores highest against the paper's law on held-out training
formations (:func:`train.data.scoring.score_learners`, never the evaluation's formations or
starts), with every candidate's figures in a report file. With ``max_formation_drop``, only
candidates that score on no held-out formation more than that below the first candidate (the
law a residual run starts from) are chosen from."""

from __future__ import annotations

import json
import math
import shutil
from typing import Optional, Sequence

from baselines.checkpoints import TRAINING_CHECKPOINT
from baselines.residual import load_torch_policy
from formation_marl.io import atomic_write, atomic_write_text
from train.common.shell import RunFolder
from train.data.collect import FRENET_LAYOUT
from train.data.family import TrainingScenario
from train.data.scoring import score_learners

__all__ = ["write_selected_policy"]


def write_selected_policy(folder: RunFolder, names: Sequence[str], paths: Sequence[str],
                          scenarios: Sequence[TrainingScenario], horizon: int, episodes: int, seed: int,
                          start_round: int, report_name: str, show_progress: bool = False,
                          max_formation_drop: Optional[float] = None) -> str:
    """Score the candidates at ``paths`` (named ``names``) on ``scenarios`` from the starts of
    ``seed`` and ``start_round``, write every candidate's figures to ``report_name`` in the run
    folder and copy the best one to ``policy.pt``; returns that path.

    The report holds ``selected``, ``candidates`` (name -> its :func:`~train.data.scoring.score_row`),
    ``paper_wound_fraction``, ``formations`` and ``episodes``. When no start is scored (the paper's
    law never holds the formation twice as well as no action), the last candidate is shipped.
    """
    learners = [load_torch_policy(path, FRENET_LAYOUT.size).act for path in paths]
    rows, paper_wound = score_learners(learners, scenarios, horizon, episodes, seed, start_round,
                                       show_progress=show_progress)
    # Which starts count depends on the paper's law and the zero policy only: every candidate is scored or none is.
    scored = rows[0]["objective"] is not None
    eligible = [index for index in range(len(names))
                if max_formation_drop is None or index == 0 or _within(rows[index], rows[0], max_formation_drop)]
    best = max(eligible, key=lambda index: rows[index]["objective"]) if scored else len(names) - 1
    report = {"selected": names[best], "candidates": dict(zip(names, rows)), "paper_wound_fraction": paper_wound,
              "formations": [scenario.name for scenario in scenarios], "episodes": episodes,
              "max_formation_drop": max_formation_drop, "eligible": [names[index] for index in eligible]}
    atomic_write_text(folder.file(report_name), json.dumps(report, indent=1) + "\n")
    path = folder.file(TRAINING_CHECKPOINT)
    atomic_write(path, lambda temporary: shutil.copyfile(paths[best], temporary))
    if scored:
        print(f"selection: {names[best]} (score {rows[best]['objective']:.3f} against the paper's law; "
              f"the last candidate {rows[-1]['objective']:.3f}; every candidate in {report_name})")
    else:
        print(f"selection: on no selection start does the paper's law hold the formation twice as well as no "
              f"action within horizon {horizon}, so policy.pt is the last candidate, {names[best]}")
    return path


def _within(row: dict, first: dict, drop: float) -> bool:
    """Whether ``row`` scores on every formation at most ``drop`` below ``first`` (formations neither scores
    are skipped)."""
    return all(mine >= theirs - drop for mine, theirs in zip(row["formation_scores"], first["formation_scores"])
               if mine is not None and theirs is not None and math.isfinite(mine) and math.isfinite(theirs))
