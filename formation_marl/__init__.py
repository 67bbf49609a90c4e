"""formation-marl: a multi-agent RL benchmark for general formation control.

Entry points:

* :func:`parallel_env` / :func:`env` — PettingZoo parallel / AEC environments.
* :func:`batched_env` — ``B`` environments at once, arrays ``(B, N, ...)``.
* :func:`sb3_vec_env` — an SB3 ``VecEnv`` of ``B·N`` parameter-sharing rows.
* :func:`torchrl_env` — a TorchRL ``EnvBase`` of ``B`` formations (the ``[torchrl]`` extra).
* :class:`FormationSpec` — an admissible general formation ``(R, d, Ω)``.
"""

from __future__ import annotations

from typing import Any

from formation_marl.config import EnvConfig
from formation_marl.controller import ExpertGains, expert_action, limit_cycle_frenet_acceleration
from formation_marl.observation import ObservationLayout
from formation_marl.pettingzoo_env import FormationParallelEnv, TerminationCause, env, parallel_env, raw_env
from formation_marl.simulator import FormationSimulator
from formation_marl.spec import FORMATION_PRESETS, FormationSpec, make_formation
from formation_marl.targets import (
    CircleTarget,
    ConstantVelocityTarget,
    FigureEightTarget,
    StaticTarget,
    Target,
    make_target,
)
from formation_marl.tasks import PAPER_TASKS, TASK_SUFFIX, register_tasks, task_id

__version__ = "0.1.0"

__all__ = [
    "EnvConfig",
    "ExpertGains",
    "FORMATION_PRESETS",
    "FormationParallelEnv",
    "FormationSimulator",
    "FormationSpec",
    "ObservationLayout",
    "PAPER_TASKS",
    "TASK_SUFFIX",
    "Target",
    "TerminationCause",
    "StaticTarget",
    "ConstantVelocityTarget",
    "CircleTarget",
    "FigureEightTarget",
    "batched_env",
    "env",
    "expert_action",
    "limit_cycle_frenet_acceleration",
    "make_formation",
    "make_target",
    "parallel_env",
    "raw_env",
    "sb3_vec_env",
    "task_id",
    "torchrl_env",
]


def batched_env(num_envs: int, **config: Any) -> FormationSimulator:
    """``num_envs`` environments stepped together; keywords are :class:`EnvConfig` fields.

    ``reset(seed=None, options=None) -> (obs (B, N, obs_dim), infos)`` and
    ``step(actions (B, N, 2)) -> (obs, rewards (B, N), terminated (B,), truncated (B,), infos)``;
    finished environments are reset inside ``step`` (see :mod:`formation_marl.simulator`).
    """
    return FormationSimulator(num_envs, EnvConfig.from_kwargs(config), autoreset=True)


register_tasks()


def sb3_vec_env(num_envs: int, **config: Any):
    """An SB3 ``VecEnv`` of ``num_envs`` formations × ``N`` agents as ``num_envs·N`` rows
    sharing one policy (see :mod:`formation_marl.vec_env`); keywords are :class:`EnvConfig`
    fields. Imported lazily so that ``import formation_marl`` does not import SB3 and torch."""
    from formation_marl.vec_env import sb3_vec_env as make_vec_env

    return make_vec_env(num_envs, **config)


def torchrl_env(num_envs: int, **config: Any):
    """A TorchRL ``EnvBase`` of ``num_envs`` formations with ``PettingZooWrapper``'s keys (see
    :mod:`formation_marl.torchrl`; ``seed``, ``device``, ``return_state`` and the
    :class:`EnvConfig` fields as keywords). Imported lazily: ``import formation_marl`` does not
    import torchrl."""
    from formation_marl.torchrl import torchrl_env as make_torchrl_env

    return make_torchrl_env(num_envs, **config)
