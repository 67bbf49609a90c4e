"""Transforms of the env's reward that trainers and the reward-alignment check share.

The env's reward is minus a cost ``c >= 0`` (weighted squared errors and excess effort). The
``log`` transform is ``-log(1 + c / floor²)``: near the formation (``c << floor²``) it is the
cost itself over ``floor²``, and far from it halving the cost pays the same whatever its size,
as the score's log scale does.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from formation_marl.formulas import MIN_REWARD, log_reward

__all__ = ["REWARD_TRANSFORMS", "lowest_reward", "transformed_reward"]

REWARD_TRANSFORMS = ("none", "log")


def transformed_reward(rewards: Any, transform: str, log_floor: float) -> np.ndarray:
    """``rewards`` (any shape) under ``transform``: ``none`` (as they are) or ``log``
    (``-log(1 + max(-r, 0) / log_floor²)``), float64."""
    rewards = np.asarray(rewards, dtype=np.float64)
    if transform == "none":
        return rewards
    if transform == "log":
        return log_reward(rewards, float(log_floor) ** 2)
    raise ValueError(f"reward transform must be one of {list(REWARD_TRANSFORMS)}, got {transform!r}")


def lowest_reward(transform: str, log_floor: float) -> float:
    """The reward of a step that overflowed (``MIN_REWARD``, the floor of every reward, under
    ``transform``): no finite outcome has a lower one."""
    return float(transformed_reward(MIN_REWARD, transform, log_floor))
