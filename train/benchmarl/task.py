"""Formation tasks for BenchMARL on the native TorchRL env (:mod:`formation_marl.torchrl`).

:class:`FormationTaskClass` is a BenchMARL ``TaskClass`` whose config holds the
:class:`formation_marl.EnvConfig` keywords of one task (``"env"``: formation, target,
``max_steps``, any other field), or of a family of formations with one agent count
(``"envs"``: a list of such keyword sets, the env's rows split over them as evenly as they divide) and, optionally, the observation normaliser
(``"normaliser"``: ``{"mean": [...], "divisor": [...]}``, see :mod:`baselines.normaliser`),
applied to ``("agent", "observation")`` as a fixed ``ObservationNorm``. BenchMARL gets
``num_envs`` formations in one :class:`~formation_marl.torchrl.FormationTorchRLEnv` (no
``SerialEnv`` of wrappers), one group ``"agent"``, continuous actions, and the centralised
``"state"`` for the critics of MAPPO, MASAC and MADDPG.

    from train.benchmarl.task import FormationTask, make_task
    task = FormationTask.PAPER_1.get_task()                 # paper-1-v1, episodes of 200 steps
    task = make_task("random-n6-v1", {"formation": spec, "target": "static", "max_steps": 200})
    task = make_family_task("small-family-n6", [config_a, config_b, ...])   # same N in each

This module imports BenchMARL (the ``[benchmarl]`` extra).
"""

from __future__ import annotations

import copy
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import torch
from benchmarl.environments.common import Task, TaskClass
from torchrl.data import Composite
from torchrl.envs import EnvBase, ObservationNorm, Transform

from baselines.normaliser import ObservationNormaliser
from formation_marl import PAPER_TASKS, EnvConfig
from formation_marl.torchrl import GROUP, FormationTorchRLEnv

__all__ = ["FormationTaskClass", "FormationTask", "make_task", "make_family_task", "DEFAULT_MAX_STEPS", "ENV_NAME"]

ENV_NAME = "formation_marl"
# The training horizon when a task config does not set max_steps (the suite evaluates 600).
DEFAULT_MAX_STEPS = 200


class FormationTaskClass(TaskClass):
    """One formation task for BenchMARL (see the module doc for its config)."""

    def _env_configs(self) -> List[Dict[str, Any]]:
        members = self.config["envs"] if "envs" in self.config else [self.config.get("env", {})]
        return [{"max_steps": DEFAULT_MAX_STEPS, **copy.deepcopy(dict(member))} for member in members]

    def _env_config(self) -> Dict[str, Any]:
        return self._env_configs()[0]

    def normaliser(self) -> Optional[ObservationNormaliser]:
        """The task's observation normaliser, ``None`` when it has none."""
        values = self.config.get("normaliser")
        return None if values is None else ObservationNormaliser.from_checkpoint(values["mean"], values["divisor"])

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: Optional[int],
                    device: Any) -> Callable[[], EnvBase]:
        configs = [EnvConfig.from_kwargs(member) for member in self._env_configs()]
        config = configs[0] if "envs" not in self.config else configs
        return lambda: FormationTorchRLEnv(num_envs, config, seed=seed, device=device)

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return int(self._env_config()["max_steps"])

    def has_render(self, env: EnvBase) -> bool:
        return False

    def group_map(self, env: EnvBase) -> Dict[str, List[str]]:
        return dict(env.group_map)

    def observation_spec(self, env: EnvBase) -> Composite:
        spec = env.full_observation_spec_unbatched.clone()
        del spec["state"]
        return spec

    def info_spec(self, env: EnvBase) -> Optional[Composite]:
        return None

    def state_spec(self, env: EnvBase) -> Optional[Composite]:
        return Composite({"state": env.full_observation_spec_unbatched["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Optional[Composite]:
        return None

    def get_env_transforms(self, env: EnvBase) -> List[Transform]:
        normaliser = self.normaliser()
        if normaliser is None:
            return []
        return [ObservationNorm(loc=torch.as_tensor(normaliser.mean, dtype=torch.float32),
                                scale=torch.as_tensor(normaliser.divisor, dtype=torch.float32),
                                in_keys=[(GROUP, "observation")], standard_normal=True)]

    @staticmethod
    def env_name() -> str:
        return ENV_NAME


class FormationTask(Task):
    """The paper's examples: ``FormationTask.PAPER_1.get_task()`` is ``paper-1-v1``'s formation
    and target with episodes of :data:`DEFAULT_MAX_STEPS`; ``get_task(config={"env": {...}})``
    adds or replaces :class:`EnvConfig` fields."""

    PAPER_1 = None
    PAPER_2 = None
    PAPER_3 = None

    @staticmethod
    def associated_class():
        return FormationTaskClass

    def get_task(self, config: Optional[Dict[str, Any]] = None) -> TaskClass:
        name = self.name.lower().replace("_", "-")
        config = dict(config or {})
        config["env"] = {**PAPER_TASKS[name], **dict(config.get("env", {}))}
        return FormationTaskClass(name=f"{name}-v1", config=config)


def _with_normaliser(config: Dict[str, Any], normaliser: Optional[ObservationNormaliser]) -> Dict[str, Any]:
    if normaliser is not None:
        config["normaliser"] = {"mean": normaliser.mean.tolist(), "divisor": normaliser.divisor.tolist()}
    return config


def make_task(name: str, env_config: Mapping[str, Any],
              normaliser: Optional[ObservationNormaliser] = None) -> FormationTaskClass:
    """A BenchMARL task named ``name`` (BenchMARL's run and JSON names) on the env of
    ``env_config`` (:class:`EnvConfig` keywords), with ``normaliser`` if given."""
    EnvConfig.from_kwargs(dict(env_config))  # a bad field fails here, naming it
    return FormationTaskClass(name=name, config=_with_normaliser({"env": dict(env_config)}, normaliser))


def make_family_task(name: str, env_configs: Sequence[Mapping[str, Any]],
                     normaliser: Optional[ObservationNormaliser] = None) -> FormationTaskClass:
    """A BenchMARL task named ``name`` on a family of formations with one agent count: the
    env's rows are split over ``env_configs`` as evenly as they divide (:class:`EnvConfig` keywords each)."""
    members = [dict(member) for member in env_configs]
    configs = [EnvConfig.from_kwargs(member) for member in members]  # a bad field fails here, naming it
    if not configs:
        raise ValueError("env_configs must hold at least one config, got an empty list")
    counts = sorted({config.num_agents for config in configs})
    if len(counts) > 1:
        raise ValueError(f"env_configs must share one number of agents, got {counts}")
    return FormationTaskClass(name=name, config=_with_normaliser({"envs": members}, normaliser))
