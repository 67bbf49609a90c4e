"""Policies for evaluation: the bundled baselines by name and learned checkpoints by path.

Every policy has one method, ``act(observations (..., obs_dim)) -> actions (..., 2)``
(the :class:`baselines.Policy` protocol), so one evaluation scores all of them.

Names:

* ``expert`` — :class:`baselines.LimitCycleExpert` (the paper's law);
* ``zero`` — :class:`baselines.ZeroPolicy`;
* ``random`` — :class:`baselines.RandomPolicy`, seeded;
* ``scaled-expert:F`` — the expert's action times ``F`` (e.g. ``scaled-expert:0.5``), a
  policy that should score between the zero policy and the expert.

Checkpoint files (loaded by path):

* ``*.pt`` — a torch file written by :func:`save_mlp_checkpoint`: a dict with
  ``format = "formation-marl-mlp-v1"``, ``state_dict`` (of :func:`build_mlp`) and
  ``config = {"obs_dim", "hidden_sizes", "activation", "obs_mean", "obs_std"}``; the
  network maps a (normalised) observation to a Frenet-frame acceleration, shared by all agents.
* ``*.zip`` — a Stable-Baselines3 PPO model, run with ``predict(obs, deterministic=True)``
  on the ``(B·N, obs_dim)`` rows (parameter sharing).
"""

from __future__ import annotations

import math
import os
from typing import Any, Dict, Optional, Sequence

import numpy as np

from baselines import LimitCycleExpert, Policy, RandomPolicy, ZeroPolicy
from formation_marl.io import atomic_write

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

BUILTIN_POLICIES = ("expert", "zero", "random")
MLP_FORMAT = "formation-marl-mlp-v1"
ACTIVATIONS = ("tanh", "relu")


class PolicyLoadError(ValueError):
    """A policy name or checkpoint that cannot be turned into a policy; the message says why."""


class ScaledPolicy:
    """``factor`` times the actions of ``base`` (``factor = 0.5`` halves the expert)."""

    def __init__(self, base: Policy, factor: float):
        if isinstance(factor, (bool, np.bool_)) or not isinstance(factor, (int, float, np.integer, np.floating)):
            raise TypeError(f"ScaledPolicy factor must be a number, got {factor!r}")
        if not math.isfinite(factor):
            raise ValueError(f"ScaledPolicy factor must be finite, got {factor!r}")
        self.base = base
        self.factor = float(factor)

    def act(self, observations: np.ndarray) -> np.ndarray:
        return self.factor * np.asarray(self.base.act(observations))


def build_mlp(obs_dim: int, hidden_sizes: Sequence[int], activation: str = "tanh") -> Any:
    """A torch MLP ``obs_dim → hidden_sizes → 2`` (the ``.pt`` checkpoint's network)."""
    import torch

    if activation not in ACTIVATIONS:
        raise PolicyLoadError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
    layers = []
    width = int(obs_dim)
    for size in hidden_sizes:
        layers += [torch.nn.Linear(width, int(size)), torch.nn.Tanh() if activation == "tanh" else torch.nn.ReLU()]
        width = int(size)
    layers.append(torch.nn.Linear(width, 2))
    return torch.nn.Sequential(*layers)


def save_mlp_checkpoint(
    path: str,
    model: Any,
    obs_dim: int,
    hidden_sizes: Sequence[int],
    activation: str = "tanh",
    obs_mean: Optional[np.ndarray] = None,
    obs_std: Optional[np.ndarray] = None,
    extra: Optional[Dict[str, Any]] = None,
) -> None:
    """Write a ``.pt`` checkpoint that :func:`make_policy` loads (normaliser statistics included)."""
    import torch

    config = {
        "obs_dim": int(obs_dim),
        "hidden_sizes": [int(size) for size in hidden_sizes],
        "activation": activation,
        "obs_mean": None if obs_mean is None else np.asarray(obs_mean, dtype=np.float64).tolist(),
        "obs_std": None if obs_std is None else np.asarray(obs_std, dtype=np.float64).tolist(),
    }
    payload = {"format": MLP_FORMAT, "state_dict": model.state_dict(), "config": config, "extra": extra or {}}
    atomic_write(path, lambda temporary: torch.save(payload, temporary))


def _is_integer(value: Any) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def _statistic(path: str, config: Dict[str, Any], name: str, obs_dim: int) -> Optional[np.ndarray]:
    """``config[name]`` (``obs_mean`` or ``obs_std``) as a finite ``(obs_dim,)`` array, or ``None``."""
    value = config.get(name)
    if value is None:
        return None
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise PolicyLoadError(f"cannot load policy from {path}: config {name} must be a list of numbers, got {value!r:.100}") from None
    if array.shape != (obs_dim,):
        raise PolicyLoadError(
            f"cannot load policy from {path}: config {name} must have shape ({obs_dim},), got {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise PolicyLoadError(f"cannot load policy from {path}: config {name} must be finite, got {array.tolist()}")
    return array


class TorchMLPPolicy:
    """A ``.pt`` MLP checkpoint as a policy (deterministic; CPU)."""

    def __init__(self, path: str, obs_dim: int):
        import torch

        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # torch raises many types for foreign files
            raise PolicyLoadError(
                f"cannot load policy from {path}: not a torch checkpoint ({type(error).__name__})"
            ) from None
        if not isinstance(payload, dict) or payload.get("format") != MLP_FORMAT or "state_dict" not in payload:
            raise PolicyLoadError(
                f"cannot load policy from {path}: not a formation-marl MLP checkpoint "
                f"(expected a dict with format={MLP_FORMAT!r}, 'state_dict' and 'config')"
            )
        config = payload.get("config", {})
        if not isinstance(config, dict):
            raise PolicyLoadError(f"cannot load policy from {path}: config must be a dict, got {config!r:.100}")
        checkpoint_dim = config.get("obs_dim")
        if not _is_integer(checkpoint_dim):
            raise PolicyLoadError(f"cannot load policy from {path}: config obs_dim must be an integer, got {checkpoint_dim!r}")
        if checkpoint_dim != obs_dim:
            raise PolicyLoadError(
                f"cannot load policy from {path}: it expects observations of size {checkpoint_dim}, "
                f"the task has {obs_dim}"
            )
        hidden_sizes = config.get("hidden_sizes", [])
        if not isinstance(hidden_sizes, (list, tuple)) or not all(_is_integer(size) and size >= 1 for size in hidden_sizes):
            raise PolicyLoadError(
                f"cannot load policy from {path}: config hidden_sizes must be a list of integers >= 1, got {hidden_sizes!r:.100}"
            )
        activation = config.get("activation", "tanh")
        if activation not in ACTIVATIONS:
            raise PolicyLoadError(
                f"cannot load policy from {path}: config activation must be one of {list(ACTIVATIONS)}, got {activation!r}"
            )
        obs_mean = _statistic(path, config, "obs_mean", obs_dim)
        obs_std = _statistic(path, config, "obs_std", obs_dim)
        if (obs_mean is None) != (obs_std is None):
            raise PolicyLoadError(f"cannot load policy from {path}: config needs both obs_mean and obs_std, or neither")
        if obs_std is not None and np.any(obs_std < 0):
            raise PolicyLoadError(f"cannot load policy from {path}: config obs_std must be >= 0, got {obs_std.tolist()}")
        self.network = build_mlp(obs_dim, hidden_sizes, activation)
        try:
            self.network.load_state_dict(payload["state_dict"])
        except RuntimeError as error:
            raise PolicyLoadError(f"cannot load policy from {path}: state_dict does not match its config: {error}") from None
        self.network.eval()
        self.obs_mean = obs_mean
        self.obs_std = obs_std
        self.torch = torch

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        if self.obs_mean is not None:
            observations = (observations - self.obs_mean) / np.maximum(self.obs_std, 1e-8)
        with self.torch.no_grad():
            actions = self.network(self.torch.as_tensor(observations, dtype=self.torch.float32))
        return actions.numpy().astype(np.float64)


class SB3Policy:
    """A Stable-Baselines3 PPO ``.zip`` as a policy, ``predict(obs, deterministic=True)`` per agent row."""

    def __init__(self, path: str, obs_dim: int):
        try:
            from stable_baselines3 import PPO
        except ImportError:
            raise PolicyLoadError(f"cannot load policy from {path}: stable_baselines3 is not installed") from None
        try:
            self.model = PPO.load(path, device="cpu")
        except Exception as error:  # SB3 raises zipfile/pickle/key errors for foreign files
            raise PolicyLoadError(
                f"cannot load policy from {path}: not a Stable-Baselines3 PPO model ({type(error).__name__}: {error})"
            ) from None
        shape = getattr(self.model.observation_space, "shape", None)
        if shape != (obs_dim,):
            raise PolicyLoadError(
                f"cannot load policy from {path}: it expects observations of shape {shape}, the task has ({obs_dim},)"
            )

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations)
        rows = observations.reshape(-1, observations.shape[-1])
        actions, _ = self.model.predict(rows, deterministic=True)
        return np.asarray(actions, dtype=np.float64).reshape(observations.shape[:-1] + (2,))


def is_builtin(name: str) -> bool:
    return name in BUILTIN_POLICIES or name.startswith("scaled-expert:")


def make_policy(name_or_path: str, simulator: Any, seed: Optional[int] = None) -> Policy:
    """A policy for ``simulator`` (a :class:`~formation_marl.FormationSimulator` or env).

    Args:
        name_or_path: a built-in name (see module doc) or a ``.pt`` / ``.zip`` checkpoint path.
        simulator: its observation layout, action frame and action bound are read.
        seed: seeds the random policy.

    Raises:
        PolicyLoadError: unknown name, missing file, or a file that is not a policy checkpoint.
    """
    if name_or_path == "expert":
        return LimitCycleExpert(simulator)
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
    if not os.path.isfile(name_or_path):
        raise PolicyLoadError(f"checkpoint not found: {name_or_path}")
    obs_dim = simulator.layout.size
    if name_or_path.endswith(".zip"):
        return SB3Policy(name_or_path, obs_dim)
    if name_or_path.endswith(".pt"):
        return TorchMLPPolicy(name_or_path, obs_dim)
    raise PolicyLoadError(f"cannot load policy from {name_or_path}: expected a .pt or .zip checkpoint")
