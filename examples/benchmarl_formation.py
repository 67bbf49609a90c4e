"""The paper's three tasks as BenchMARL tasks on the native TorchRL env, and a short BenchMARL MAPPO run on one.

BenchMARL 1.5.2 pins ``torchrl<0.12`` and so does not share a virtual environment with
torchrl 0.15 (the ``torchrl`` extra's newest release); give it its own:

    python3 -m venv .venv-benchmarl && . .venv-benchmarl/bin/activate
    pip install torch==2.13.0 && pip install -e ".[dev,benchmarl]" torch==2.13.0   # torchrl 0.11.1
    python examples/benchmarl_formation.py --task paper-1 --frames 12000 --out runs/benchmarl

Each task is :class:`train.benchmarl.task.FormationTask` (``PAPER_1`` .. ``PAPER_3``): BenchMARL
gets ``num_envs`` formations in one ``formation_marl.torchrl_env`` (one group ``"agent"``,
continuous actions, the centralised ``state`` for critics), not a ``SerialEnv`` of
``PettingZooWrapper`` envs. ``formation-marl train benchmarl`` runs the same experiments with
the trainer shell's run folder, an observation normaliser and a ``.pt`` export.
"""

from __future__ import annotations

import argparse
import os
from typing import List, Optional

from benchmarl.algorithms import MappoConfig
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig

from train.benchmarl.task import DEFAULT_MAX_STEPS, FormationTask


def main(argv: Optional[List[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", choices=["paper-1", "paper-2", "paper-3"], default="paper-1")
    parser.add_argument("--frames", type=int, default=12_000, help="environment steps in total")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/benchmarl", help="BenchMARL's experiment folder")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)  # BenchMARL makes only the run's own folder

    task = FormationTask[args.task.upper().replace("-", "_")].get_task(
        config={"env": {"max_steps": DEFAULT_MAX_STEPS, "backend": "numpy"}})
    experiment_config = ExperimentConfig.get_from_yaml()
    experiment_config.max_n_frames = args.frames
    experiment_config.on_policy_collected_frames_per_batch = min(args.frames, 6_000)
    experiment_config.on_policy_n_envs_per_worker = 30
    experiment_config.on_policy_n_minibatch_iters = 4
    experiment_config.evaluation = False
    experiment_config.loggers = ["csv"]
    experiment_config.save_folder = args.out
    experiment_config.checkpoint_at_end = False
    experiment = Experiment(
        task=task,
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=args.seed,
        config=experiment_config,
    )
    experiment.run()


if __name__ == "__main__":
    main()
