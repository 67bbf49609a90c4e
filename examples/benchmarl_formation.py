"""The paper's three tasks as BenchMARL tasks, and a short BenchMARL MAPPO run on one.

BenchMARL 1.5.2 pins ``torchrl<0.12`` and so does not share a virtual environment with
torchrl 0.15 (the ``torchrl`` extra's newest release); give it its own:

    python -m venv .venv-benchmarl && . .venv-benchmarl/bin/activate
    pip install torch==2.13.0 benchmarl -e .     # resolves torchrl 0.11.1, tensordict 0.11.0
    python examples/benchmarl_formation.py --task paper-1 --frames 12000 --out runs/benchmarl

Each task is ``formation_marl.parallel_env`` with a ``formation_marl.PAPER_TASKS`` config
inside TorchRL's ``PettingZooWrapper`` (one group ``"agent"``, continuous actions, the
centralised ``state()`` for critics, the per-agent infos of docs/environment.md), its
float64 observations and actions converted to float32 for BenchMARL's networks.
``max_steps`` is the evaluation rollout length; the task config may set any
:class:`formation_marl.EnvConfig` field.
"""

from __future__ import annotations

import argparse
import copy
import os
from typing import Callable, Dict, List, Optional

from benchmarl.algorithms import MappoConfig
from benchmarl.environments.common import Task, TaskClass
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from torchrl.data import Composite
from torchrl.envs import DoubleToFloat, EnvBase, Transform
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

import formation_marl

# The training horizon when a task config does not set max_steps (the eval suite uses 600).
DEFAULT_MAX_STEPS = 200


def _specs_named(env: EnvBase, kept: str) -> Composite:
    """``env.observation_spec`` with only the ``kept`` entry of each group and no ``state``."""
    spec = env.observation_spec.clone()
    for group in env.group_map:
        for key in list(spec[group].keys()):
            if key != kept:
                del spec[group][key]
    if "state" in spec.keys():
        del spec["state"]
    return spec


class FormationTaskClass(TaskClass):
    """A paper task (``PAPER_1`` .. ``PAPER_3``) for BenchMARL; ``config`` holds
    :class:`formation_marl.EnvConfig` keywords on top of the task's formation and target."""

    def _env_config(self) -> Dict:
        name = self.name.lower().replace("_", "-")
        return {**formation_marl.PAPER_TASKS[name], "max_steps": DEFAULT_MAX_STEPS, **copy.deepcopy(self.config)}

    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: Optional[int], device
    ) -> Callable[[], EnvBase]:
        config = self._env_config()
        return lambda: PettingZooWrapper(
            env=formation_marl.parallel_env(**config),
            use_mask=False,
            categorical_actions=False,
            return_state=True,
            seed=seed,
            device=device,
        )

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return self._env_config()["max_steps"]

    def has_render(self, env: EnvBase) -> bool:
        return False

    def group_map(self, env: EnvBase) -> Dict[str, List[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        return _specs_named(env, "observation")

    def info_spec(self, env: EnvBase) -> Optional[Composite]:
        return _specs_named(env, "info")

    def state_spec(self, env: EnvBase) -> Optional[Composite]:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    def action_mask_spec(self, env: EnvBase) -> Optional[Composite]:
        return None

    def get_env_transforms(self, env: EnvBase) -> List[Transform]:
        observations = [(group, "observation") for group in env.group_map] + ["state"]
        actions = [(group, "action") for group in env.group_map]
        return [DoubleToFloat(in_keys=observations, in_keys_inv=actions)]

    @staticmethod
    def env_name() -> str:
        return "formation_marl"


class FormationTask(Task):
    """The paper's examples: ``FormationTask.PAPER_1.get_task(config={...})``."""

    PAPER_1 = None
    PAPER_2 = None
    PAPER_3 = None

    @staticmethod
    def associated_class():
        return FormationTaskClass


def main(argv: Optional[List[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", choices=["paper-1", "paper-2", "paper-3"], default="paper-1")
    parser.add_argument("--frames", type=int, default=12_000, help="environment steps in total")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="runs/benchmarl", help="BenchMARL's experiment folder")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)  # BenchMARL makes only the run's own folder

    task = FormationTask[args.task.upper().replace("-", "_")].get_task(config={"max_steps": DEFAULT_MAX_STEPS})
    experiment_config = ExperimentConfig.get_from_yaml()
    experiment_config.max_n_frames = args.frames
    experiment_config.on_policy_collected_frames_per_batch = min(args.frames, 6_000)
    experiment_config.on_policy_n_envs_per_worker = 2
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
