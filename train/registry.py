"""The trainers of ``formation-marl train``: the one list that help texts and docs come from.

Each entry names its module and the :class:`~train.common.shell.Trainer` in it. Modules are
imported when a train command runs, not when ``formation-marl`` starts: SB3, TensorBoard and Ray
would add seconds to every command.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Dict, Optional, Sequence

__all__ = ["RegisteredTrainer", "TRAINERS", "trainer_names", "load_trainer", "loaded_trainers", "trainer_lines"]


@dataclass(frozen=True)
class RegisteredTrainer:
    """One ``formation-marl train NAME``: where it lives and one line for ``--help``."""

    name: str
    module: str
    attribute: str
    summary: str


TRAINERS = (
    RegisteredTrainer("bc", "train.imitation.trainer", "BC_TRAINER",
                      "behaviour cloning of the expert (a task, a family or a data set)"),
    RegisteredTrainer("dagger", "train.imitation.trainer", "DAGGER_TRAINER",
                      "DAgger: the expert relabels the states the learner visits"),
    RegisteredTrainer("ppo", "train.ppo.trainer", "PPO_TRAINER",
                      "PPO (Stable-Baselines3) with one policy shared by every agent"),
    RegisteredTrainer("rllib", "train.rllib.trainer", "RLLIB_TRAINER",
                      "PPO on Ray RLlib, on one machine or a cluster (the [rllib] extra)"),
    RegisteredTrainer("benchmarl", "train.benchmarl.trainer", "BENCHMARL_TRAINER",
                      "BenchMARL's MAPPO, IPPO, MASAC, ISAC, MADDPG, IDDPG on the native TorchRL env "
                      "(the [benchmarl] extra)"),
    RegisteredTrainer("offline", "train.offline.trainer", "OFFLINE_TRAINER",
                      "offline RL or BC from a data set's executed actions (bc, td3+bc, iql)"),
    RegisteredTrainer("gains", "train.gains.trainer", "GAINS_TRAINER",
                      "the paper's law with its gains fitted on training formations"),
    RegisteredTrainer("es", "train.es.trainer", "ES_TRAINER",
                      "evolution strategies on a correction to the law, climbing the evaluation's score"),
    RegisteredTrainer("apg", "train.apg.trainer", "APG_TRAINER",
                      "the analytic policy gradient on a correction to the law, through the simulator in torch"),
)
_BY_NAME = {entry.name: entry for entry in TRAINERS}


def trainer_names() -> tuple:
    """Every registered trainer's name, in the registry's order."""
    return tuple(_BY_NAME)


def load_trainer(name: str):
    """The :class:`~train.common.shell.Trainer` named ``name`` (its module imported now);
    ``KeyError`` for an unknown name."""
    entry = _BY_NAME[name]
    return getattr(importlib.import_module(entry.module), entry.attribute)


def trainer_lines(names: Optional[Sequence[str]] = None, indent: str = "  ") -> str:
    """One aligned help line per trainer: ``  NAME  summary``."""
    chosen = [_BY_NAME[name] for name in (names or trainer_names())]
    width = max(len(entry.name) for entry in chosen)
    return "\n".join(f"{indent}{entry.name:<{width}}  {entry.summary}" for entry in chosen)


def loaded_trainers(names: Optional[Sequence[str]] = None) -> Dict[str, object]:
    """The trainers named (default: all), imported on demand."""
    return {name: load_trainer(name) for name in (names or trainer_names())}
