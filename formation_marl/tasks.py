"""The paper's three examples as registered PettingZoo tasks.

The paper leaves the moving target's trajectory open ("the same trajectories of the
moving target in Example 2 and 3"); we use the figure eight of
:class:`~formation_marl.targets.FigureEightTarget` (width 2, height 1, rate 0.1).
"""

from __future__ import annotations

from typing import Any, Dict

import pettingzoo

__all__ = ["PAPER_TASKS", "TASK_SUFFIX", "TASK_VERSION", "TASK_VERSIONS", "register_tasks", "task_id"]

PAPER_TASKS: Dict[str, Dict[str, Any]] = {
    "paper-1": {"formation": "paper-1", "target": "static"},
    "paper-2": {"formation": "paper-2", "target": "figure-eight"},
    "paper-3": {"formation": "paper-3", "target": "figure-eight"},
}

NAMESPACE = "formation_marl"

# The current version of every task id. A task's version changes when what an agent
# experiences in it changes (its dynamics, observations or default reward); the score does
# not depend on the reward, so a task keeps its scores across versions.
TASK_VERSION = 1
# What each version sets on top of the task's own fields: v0 is the untransformed reward
# ``-c`` with no charge for ending early, v1 EnvConfig's defaults: the log reward
# ``-log(1 + c / 0.05²)``, and an early end paying its last reward for every step left.
TASK_VERSIONS: Dict[int, Dict[str, Any]] = {0: {"reward_transform": "none", "termination_reward": "step"}, 1: {}}
# The end of every current task id (``paper-1-v1``, ``random-n8-v1``, ...).
TASK_SUFFIX = f"-v{TASK_VERSION}"


def task_id(name: str, version: int = TASK_VERSION) -> str:
    return f"{NAMESPACE}/{name}-v{version}"


def register_tasks() -> None:
    """Register ``formation_marl/paper-{1,2,3}-v1`` (and the earlier ``-v0``, whose reward is
    the untransformed ``-c``) for ``pettingzoo.make("parallel"|"aec", id)``."""
    for name, version in ((name, version) for name in PAPER_TASKS for version in TASK_VERSIONS):
        kwargs = {**PAPER_TASKS[name], **TASK_VERSIONS[version]}
        identifier = task_id(name, version)
        if identifier not in pettingzoo.parallel_registry:
            pettingzoo.register(
                "parallel", identifier, entry_point="formation_marl.pettingzoo_env:parallel_env", kwargs=kwargs
            )
        if identifier not in pettingzoo.aec_registry:
            pettingzoo.register("aec", identifier, entry_point="formation_marl.pettingzoo_env:raw_env", kwargs=kwargs)
