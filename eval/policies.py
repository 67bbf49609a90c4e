"""Policies for evaluation: the bundled baselines by name and learned checkpoints by path.

Every policy has one method, ``act(observations (..., obs_dim)) -> actions (..., 2)``
(the :class:`baselines.Policy` protocol), so one evaluation scores all of them.

Names:

* ``expert`` — :class:`baselines.LimitCycleExpert` (the paper's law);
* ``predictive-expert`` — the same law evaluated half a control period ahead
  (``LimitCycleExpert(predictive=True)``, the sampled-data expert of docs/theory.md);
* ``lookahead-expert`` — the predictive expert predicting across the task's observation delay
  too (``observation_delay + ½`` control periods; ``LimitCycleExpert(predictive=True,
  across_delay=True)``); without a delay it is ``predictive-expert``;
* ``fitted-law`` — the predictive law with the gains λ1 = λ2 = 4, μ = 1.5 (σ = -1), chosen by
  ``formation-marl train gains`` on training formations (:data:`FITTED_LAWS`);
* ``fitted-law-alternating`` — the predictive law with λ1 = 6, λ2 = 10, μ = 1 (σ = -1), chosen
  by the same search with alternating-radii formations added and a limit on wound starts;
* ``zero`` — :class:`baselines.ZeroPolicy`;
* ``random`` — :class:`baselines.RandomPolicy`, seeded;
* ``scaled-expert:F`` — the expert's action times ``F`` (e.g. ``scaled-expert:0.5``), a
  policy that should score between the zero policy and the expert.

Checkpoints (loaded by path; the formats are defined in :mod:`baselines.checkpoints`):

* ``*.pt`` — an MLP checkpoint written by :func:`baselines.checkpoints.save_mlp_checkpoint`;
* ``*.zip`` — a Stable-Baselines3 PPO model, run on the ``(B·N, obs_dim)`` agent rows, with the
  ``VecNormalize`` statistics saved beside it (:class:`baselines.learned.SB3Policy`), read as
  data unless ``allow_pickle``;
* a folder — a training output folder (``formation-marl train``): its ``policy.pt``;
* an RLlib checkpoint folder (``formation-marl train rllib``, ``RUN/checkpoint``), with Ray
  installed and ``allow_pickle`` (RLlib unpickles it).

No file is unpickled unless ``allow_pickle`` is set, so scoring a stranger's checkpoint runs
none of its code.
"""

from __future__ import annotations

import math
import os
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from baselines import LimitCycleExpert, Policy, RandomPolicy, ZeroPolicy
from baselines.checkpoints import TRAINING_CHECKPOINT, PolicyLoadError, is_rllib_checkpoint, save_mlp_checkpoint
from baselines.learned import RLlibPolicy, SB3Policy, TorchMLPPolicy
from baselines.networks import build_mlp
from baselines.residual import load_torch_policy
from formation_marl.controller import ExpertGains
from formation_marl.validation import is_real_number

__all__ = [
    "BUILTIN_POLICIES",
    "BUILTIN_REGISTRY",
    "BuiltinPolicy",
    "FITTED_LAWS",
    "builtin_policy_names",
    "PolicyLoadError",
    "ScaledPolicy",
    "TorchMLPPolicy",
    "SB3Policy",
    "build_mlp",
    "save_mlp_checkpoint",
    "make_policy",
    "is_builtin",
]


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


class BuiltinPolicy(NamedTuple):
    """A built-in policy: its name, its argument's placeholder (``None`` for none), what it is, and its builder.

    ``build(simulator, seed, argument)`` returns the policy; ``argument`` is the text after
    ``name:`` (``None`` for a policy without one).
    """

    name: str
    argument: Optional[str]
    description: str
    build: Callable[[Any, Optional[int], Optional[str]], Policy]

    @property
    def usage(self) -> str:
        """How it is named on the command line: ``expert``, ``scaled-expert:F``."""
        return self.name if self.argument is None else f"{self.name}:{self.argument}"


def _scaled_expert(simulator: Any, seed: Optional[int], text: Optional[str]) -> Policy:
    try:
        factor = float(text or "")
    except ValueError:
        raise PolicyLoadError(f"scaled-expert needs a number after ':', got {text!r}") from None
    if not math.isfinite(factor):
        raise PolicyLoadError(f"scaled-expert needs a finite number after ':', got {text!r}")
    return ScaledPolicy(LimitCycleExpert(simulator), factor)


# The paper's law, evaluated half a control period ahead, with gains that `formation-marl train
# gains` chose by a grid search on training formations (train/configs/fitted-law.json and
# fitted-law-alternating.json; docs/gains.md). Built in by name so that no network file has to
# carry three numbers.
FITTED_LAWS: Dict[str, ExpertGains] = {
    "fitted-law": ExpertGains(lam1=4.0, lam2=4.0, mu=1.5, sigma=-1.0),
    "fitted-law-alternating": ExpertGains(lam1=6.0, lam2=10.0, mu=1.0, sigma=-1.0),
}


def _fitted_law(name: str) -> BuiltinPolicy:
    gains = FITTED_LAWS[name]
    return BuiltinPolicy(
        name, None,
        f"the predictive law with fitted gains λ1 = {gains.lam1:g}, λ2 = {gains.lam2:g}, μ = {gains.mu:g}",
        lambda simulator, seed, _: LimitCycleExpert(simulator, lam1=gains.lam1, lam2=gains.lam2, mu=gains.mu,
                                                    sigma=gains.sigma, predictive=True),
    )  # fmt: skip


# The one list of built-in policies: make_policy, the --policy help and the error for an
# unknown name all read it.
BUILTIN_REGISTRY: Dict[str, BuiltinPolicy] = {
    policy.name: policy
    for policy in (
        BuiltinPolicy("expert", None, "the paper's limit-cycle law",
                      lambda simulator, seed, _: LimitCycleExpert(simulator)),
        BuiltinPolicy("predictive-expert", None, "the same law evaluated half a control period ahead",
                      lambda simulator, seed, _: LimitCycleExpert(simulator, predictive=True)),
        BuiltinPolicy("lookahead-expert", None,
                      "the predictive expert, predicting across the observation delay too",
                      lambda simulator, seed, _: LimitCycleExpert(simulator, predictive=True, across_delay=True)),
        *(_fitted_law(name) for name in FITTED_LAWS),
        BuiltinPolicy("zero", None, "no action", lambda simulator, seed, _: ZeroPolicy(simulator)),
        BuiltinPolicy("random", None, "uniform random actions, seeded",
                      lambda simulator, seed, _: RandomPolicy(simulator, seed=seed)),
        BuiltinPolicy("scaled-expert", "F", "the expert's action times F", _scaled_expert),
    )
}  # fmt: skip
# The built-in names that take no argument.
BUILTIN_POLICIES = tuple(name for name, policy in BUILTIN_REGISTRY.items() if policy.argument is None)


def builtin_policy_names() -> List[str]:
    """Every built-in policy as named on the command line: ``["expert", ..., "scaled-expert:F"]``."""
    return [policy.usage for policy in BUILTIN_REGISTRY.values()]


def _builtin(name: str) -> Tuple[Optional[BuiltinPolicy], Optional[str]]:
    """The registry entry ``name`` calls for and its argument, or ``(None, None)``."""
    base, colon, argument = name.partition(":")
    policy = BUILTIN_REGISTRY.get(base)
    if policy is None or (policy.argument is None) != (not colon):
        return None, None
    return policy, (argument if colon else None)


def is_builtin(name: str) -> bool:
    return _builtin(name)[0] is not None


def make_policy(name_or_path: str, simulator: Any, seed: Optional[int] = None, allow_pickle: bool = False) -> Policy:
    """A policy for ``simulator`` (a :class:`~formation_marl.FormationSimulator` or env).

    Args:
        name_or_path: a built-in name (:data:`BUILTIN_REGISTRY`, see module doc), a ``.pt`` /
            ``.zip`` checkpoint path, or a training output folder holding ``policy.pt``.
        simulator: its observation layout, action frame and action bound are read.
        seed: seeds the random policy.
        allow_pickle: load SB3 ``.zip`` files, ``VecNormalize`` statistics and RLlib checkpoints
            with their libraries' own loaders, which unpickle and so may run code stored in the
            file: for the user's own files only. Without it no file runs code: ``.pt`` files are
            read with ``torch.load(weights_only=True)``, SB3 files as data
            (:mod:`baselines.sb3_files`), and an RLlib checkpoint is refused with the safe routes.

    Raises:
        PolicyLoadError: unknown name, missing file, or a file that is not a policy checkpoint.
    """
    builtin, argument = _builtin(name_or_path)
    if builtin is not None:
        return builtin.build(simulator, seed, argument)
    looks_like_path = os.sep in name_or_path or name_or_path.endswith((".pt", ".zip"))
    if not looks_like_path:
        raise PolicyLoadError(
            f"unknown policy {name_or_path!r}; built-in policies: {', '.join(builtin_policy_names())}, "
            "or a path to a .pt / .zip checkpoint"
        )
    if os.path.isdir(name_or_path) and is_rllib_checkpoint(name_or_path):
        return RLlibPolicy(name_or_path, simulator.layout.size, allow_pickle=allow_pickle)
    if os.path.isdir(name_or_path):
        folder_checkpoint = os.path.join(name_or_path, TRAINING_CHECKPOINT)
        if not os.path.isfile(folder_checkpoint):
            raise PolicyLoadError(
                f"checkpoint not found: {name_or_path} is a folder without {TRAINING_CHECKPOINT} "
                "(a training output folder holds one)"
            )
        return load_torch_policy(folder_checkpoint, simulator.layout.size)
    if not os.path.isfile(name_or_path):
        raise PolicyLoadError(f"checkpoint not found: {name_or_path}")
    obs_dim = simulator.layout.size
    if name_or_path.endswith(".zip"):
        return SB3Policy(name_or_path, obs_dim, allow_pickle=allow_pickle)
    if name_or_path.endswith(".pt"):
        return load_torch_policy(name_or_path, obs_dim)
    raise PolicyLoadError(f"cannot load policy from {name_or_path}: expected a .pt or .zip checkpoint")
