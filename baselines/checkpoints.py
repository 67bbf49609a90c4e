"""The learned-policy checkpoint formats: written by ``train/``, loaded by policies, scored by ``eval/``.

* ``*.pt`` — a torch file written by :func:`save_mlp_checkpoint`: a dict with
  ``format = "formation-marl-mlp-v1"``, ``state_dict`` (of :func:`build_mlp`),
  ``config = {"obs_dim", "hidden_sizes", "activation", "obs_mean", "obs_std"}`` and
  ``extra`` (free-form metadata: training config, task or family, package version). The
  network maps a normalised observation ``(obs - obs_mean) / obs_std`` to a Frenet-frame
  acceleration and is shared by all agents. Loaded with ``torch.load(weights_only=True)``,
  so a checkpoint cannot run code.
* ``*.zip`` — a Stable-Baselines3 PPO model, run with ``predict(obs, deterministic=True)``
  on the ``(B·N, obs_dim)`` agent rows (parameter sharing, as in the SB3 adapter).
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Sequence

import numpy as np

from formation_marl.io import atomic_write
from formation_marl.validation import is_integer

__all__ = [
    "MLP_FORMAT",
    "TRAINING_CHECKPOINT",
    "ACTIVATIONS",
    "PolicyLoadError",
    "build_mlp",
    "save_mlp_checkpoint",
    "read_mlp_checkpoint",
    "TorchMLPPolicy",
    "SB3Policy",
]

MLP_FORMAT = "formation-marl-mlp-v1"
# The checkpoint file inside a training output folder (``formation-marl train ... --out DIR``).
TRAINING_CHECKPOINT = "policy.pt"
ACTIVATIONS = ("tanh", "relu")
# The normaliser never divides by less than this: a feature constant in the training data
# (obs_std = 0) passes through centred instead of exploding.
MIN_OBS_STD = 1e-8


class PolicyLoadError(ValueError):
    """A policy name or checkpoint that cannot be turned into a policy; the message says why."""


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
    """Write a ``.pt`` checkpoint that :class:`TorchMLPPolicy` loads (normaliser statistics included).

    The file is written to a temporary name and moved into place, so ``path`` holds the
    previous checkpoint or the new one, never a partial file. ``extra`` must hold only what
    ``torch.load(weights_only=True)`` reads back: numbers, strings, lists, dicts, tensors.
    """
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


def read_mlp_checkpoint(path: str) -> Dict[str, Any]:
    """The raw payload of a ``.pt`` checkpoint (``format``, ``state_dict``, ``config``, ``extra``).

    Raises:
        PolicyLoadError: the file is not a torch file or not a formation-marl MLP checkpoint.
    """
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
    return payload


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
    """A ``.pt`` MLP checkpoint as a policy (deterministic; CPU).

    Args:
        path: the checkpoint file.
        obs_dim: the task's observation size; a checkpoint for another size is refused.

    Attributes:
        network: the torch module (in eval mode).
        obs_mean, obs_std: the normaliser, ``(obs_dim,)`` each, or ``None``.
        extra: the checkpoint's free-form metadata (training config, task, version).
    """

    def __init__(self, path: str, obs_dim: int):
        import torch

        payload = read_mlp_checkpoint(path)
        config = payload.get("config", {})
        if not isinstance(config, dict):
            raise PolicyLoadError(f"cannot load policy from {path}: config must be a dict, got {config!r:.100}")
        checkpoint_dim = config.get("obs_dim")
        if not is_integer(checkpoint_dim):
            raise PolicyLoadError(f"cannot load policy from {path}: config obs_dim must be an integer, got {checkpoint_dim!r}")
        if checkpoint_dim != obs_dim:
            raise PolicyLoadError(
                f"cannot load policy from {path}: it expects observations of size {checkpoint_dim}, "
                f"the task has {obs_dim}"
            )
        hidden_sizes = config.get("hidden_sizes", [])
        if not isinstance(hidden_sizes, (list, tuple)) or not all(is_integer(size) and size >= 1 for size in hidden_sizes):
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
        extra = payload.get("extra", {})
        self.extra: Dict[str, Any] = extra if isinstance(extra, dict) else {}
        self.torch = torch

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        if self.obs_mean is not None:
            observations = (observations - self.obs_mean) / np.maximum(self.obs_std, MIN_OBS_STD)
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
