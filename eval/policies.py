"""Policies for evaluation: the bundled baselines by name and learned checkpoints by path.

Every policy has one method, ``act(observations (..., obs_dim)) -> actions (..., 2)``
(the :class:`baselines.Policy` protocol), so one evaluation scores all of them.

Names:

* ``expert`` — :class:`baselines.LimitCycleExpert` (the paper's law);
* ``predictive-expert`` — the same law evaluated half a control period ahead
  (``LimitCycleExpert(predictive=True)``, the sampled-data expert of docs/theory.md);
* ``zero`` — :class:`baselines.ZeroPolicy`;
* ``random`` — :class:`baselines.RandomPolicy`, seeded;
* ``scaled-expert:F`` — the expert's action times ``F`` (e.g. ``scaled-expert:0.5``), a
  policy that should score between the zero policy and the expert.

Checkpoints (loaded by path; the formats are defined in :mod:`baselines.checkpoints`):

* ``*.pt`` — an MLP checkpoint written by :func:`baselines.checkpoints.save_mlp_checkpoint`;
* ``*.zip`` — a Stable-Baselines3 PPO model, run on the ``(B·N, obs_dim)`` agent rows, with the
  ``VecNormalize`` statistics saved beside it (:class:`baselines.checkpoints.SB3Policy`);
* a folder — a training output folder (``formation-marl train``): its ``policy.pt``;
* an RLlib checkpoint folder (``formation-marl train rllib``, ``RUN/checkpoint``), with Ray installed.
"""

from __future__ import annotations

import math
import os
from typing import Any, Optional

import numpy as np

from baselines import LimitCycleExpert, Policy, RandomPolicy, ZeroPolicy
from baselines.checkpoints import (
    TRAINING_CHECKPOINT,
    PolicyLoadError,
    RLlibPolicy,
    SB3Policy,
    TorchMLPPolicy,
    build_mlp,
    is_rllib_checkpoint,
    save_mlp_checkpoint,
)
from formation_marl.validation import is_real_number

__all__ = [
    "BUILTIN_POLICIES",
    "PolicyLoadError",
    "ScaledPolicy",
    "TorchMLPPolicy",
    "SB3Policy",
    "build_mlp",
    "save_mlp_checkpoint",
    "make_policy",
    "is_builtin",
]

BUILTIN_POLICIES = ("expert", "predictive-expert", "zero", "random")


class ScaledPolicy:
    """``factor`` times the actions of ``base`` (``factor = 0.5`` halves the expert)."""

    def __init__(self, base: Policy, factor: float):
        if not is_real_number(factor):
            raise TypeError(f"ScaledPolicy factor must be a number, got {factor!r}")
        if not math.isfinite(factor):
            raise ValueError(f"ScaledPolicy factor must be finite, got {factor!r}")
        self.base = base
        self.factor = float(factor)

    def act(self, observations: np.ndarray) -> np.ndarray:
        return self.factor * np.asarray(self.base.act(observations))


def is_builtin(name: str) -> bool:
    return name in BUILTIN_POLICIES or name.startswith("scaled-expert:")


def make_policy(name_or_path: str, simulator: Any, seed: Optional[int] = None) -> Policy:
    """A policy for ``simulator`` (a :class:`~formation_marl.FormationSimulator` or env).

    Args:
        name_or_path: a built-in name (see module doc), a ``.pt`` / ``.zip`` checkpoint path, or
            a training output folder holding ``policy.pt``.
        simulator: its observation layout, action frame and action bound are read.
        seed: seeds the random policy.

    Raises:
        PolicyLoadError: unknown name, missing file, or a file that is not a policy checkpoint.
    """
    if name_or_path == "expert":
        return LimitCycleExpert(simulator)
    if name_or_path == "predictive-expert":
        return LimitCycleExpert(simulator, predictive=True)
    if name_or_path == "zero":
        return ZeroPolicy(simulator)
    if name_or_path == "random":
        return RandomPolicy(simulator, seed=seed)
    if name_or_path.startswith("scaled-expert:"):
        text = name_or_path.split(":", 1)[1]
        try:
            factor = float(text)
        except ValueError:
            raise PolicyLoadError(f"scaled-expert needs a number after ':', got {text!r}") from None
        if not math.isfinite(factor):
            raise PolicyLoadError(f"scaled-expert needs a finite number after ':', got {text!r}")
        return ScaledPolicy(LimitCycleExpert(simulator), factor)
    looks_like_path = os.sep in name_or_path or name_or_path.endswith((".pt", ".zip"))
    if not looks_like_path:
        raise PolicyLoadError(
            f"unknown policy {name_or_path!r}; built-in policies: {', '.join(BUILTIN_POLICIES)}, "
            "scaled-expert:FACTOR, or a path to a .pt / .zip checkpoint"
        )
    if os.path.isdir(name_or_path) and is_rllib_checkpoint(name_or_path):
        return RLlibPolicy(name_or_path, simulator.layout.size)
    if os.path.isdir(name_or_path):
        folder_checkpoint = os.path.join(name_or_path, TRAINING_CHECKPOINT)
        if not os.path.isfile(folder_checkpoint):
            raise PolicyLoadError(
                f"checkpoint not found: {name_or_path} is a folder without {TRAINING_CHECKPOINT} "
                "(a training output folder holds one)"
            )
        return TorchMLPPolicy(folder_checkpoint, simulator.layout.size)
    if not os.path.isfile(name_or_path):
        raise PolicyLoadError(f"checkpoint not found: {name_or_path}")
    obs_dim = simulator.layout.size
    if name_or_path.endswith(".zip"):
        return SB3Policy(name_or_path, obs_dim)
    if name_or_path.endswith(".pt"):
        return TorchMLPPolicy(name_or_path, obs_dim)
    raise PolicyLoadError(f"cannot load policy from {name_or_path}: expected a .pt or .zip checkpoint")
