"""Transforms of the env's reward that trainers and the reward-alignment check share.

The env's reward is minus a cost ``c >= 0`` (weighted squared errors and excess effort). The
``log`` transform is ``-log(1 + c / floor²)``: near the formation (``c << floor²``) it is the
cost itself over ``floor²``, and far from it halving the cost pays the same whatever its size,
as the score's log scale does.

An episode that ends early (an agent beyond the bound, a non-finite state) is scored as if
its last state stayed for the rest of the episode; under ``termination_reward = "frozen"``
its last step's reward counts that way too (:func:`with_frozen_termination`), so that a
learner cannot trade a short flight out of bounds for the negative rewards it would have
collected by staying.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from formation_marl.formulas import MIN_REWARD, log_reward

__all__ = ["REWARD_TRANSFORMS", "TERMINATION_REWARDS", "lowest_reward", "transformed_reward", "with_frozen_termination"]

REWARD_TRANSFORMS = ("none", "log")
TERMINATION_REWARDS = ("frozen", "step")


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
    """The reward of a step that overflowed (``MIN_REWARD``, the floor of every step's reward,
    under ``transform``): no finite outcome of one step has a lower one. Under the frozen end
    (:func:`with_frozen_termination`) the step that overflows pays it once per step left too."""
    return float(transformed_reward(MIN_REWARD, transform, log_floor))


def with_frozen_termination(rewards: np.ndarray, terminated: np.ndarray, steps_left: np.ndarray) -> np.ndarray:
    """``rewards`` ``(B, N)`` where each terminated row ``(B,)`` pays its step's reward once
    more for each of its ``steps_left`` ``(B,)`` steps before the episode's end (a new array
    where any row terminated, else ``rewards`` itself)."""
    if not terminated.any():
        return rewards
    repeats = np.where(terminated, 1 + np.maximum(steps_left, 0), 1).astype(rewards.dtype)
    return rewards * repeats[:, None]
