"""The paper's three examples as registered PettingZoo tasks.

The paper leaves the moving target's trajectory open ("the same trajectories of the
moving target in Example 2 and 3"); we use the figure eight of
:class:`~formation_marl.targets.FigureEightTarget` (width 2, height 1, rate 0.1).
"""

from __future__ import annotations

from typing import Any, Dict

import pettingzoo

__all__ = ["PAPER_TASKS", "register_tasks", "task_id"]

PAPER_TASKS: Dict[str, Dict[str, Any]] = {
    "paper-1": {"formation": "paper-1", "target": "static"},
    "paper-2": {"formation": "paper-2", "target": "figure-eight"},
    "paper-3": {"formation": "paper-3", "target": "figure-eight"},
}

NAMESPACE = "formation_marl"


def task_id(name: str, version: int = 0) -> str:
    return f"{NAMESPACE}/{name}-v{version}"


def register_tasks() -> None:
    """Register ``formation_marl/paper-{1,2,3}-v0`` for ``pettingzoo.make("parallel"|"aec", id)``."""
    for name, kwargs in PAPER_TASKS.items():
        identifier = task_id(name)
        if identifier not in pettingzoo.parallel_registry:
            pettingzoo.register(
                "parallel", identifier, entry_point="formation_marl.pettingzoo_env:parallel_env", kwargs=kwargs
            )
        if identifier not in pettingzoo.aec_registry:
            pettingzoo.register("aec", identifier, entry_point="formation_marl.pettingzoo_env:raw_env", kwargs=kwargs)
