"""Learned policies from checkpoint files: a ``.pt`` network (:class:`TorchMLPPolicy`), an SB3
``.zip`` model (:class:`SB3Policy`) and an RLlib checkpoint folder (:class:`RLlibPolicy`).

The files' formats and their versions are :mod:`baselines.checkpoints`; a residual policy (the
expert's law plus a learned correction) is :mod:`baselines.residual`.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import numpy as np

from baselines.checkpoints import (
    ACTIVATIONS,
    GAP_SCALED_FORMAT,
    NEEDS_VECNORMALIZE_ATTRIBUTE,
    RLLIB_POLICY_METADATA,
    TRAINING_CHECKPOINT,
    VECNORMALIZE_NAMES,
    PolicyLoadError,
    checkpoint_statistic,
    find_vecnormalize,
    read_mlp_checkpoint,
)
from baselines.networks import build_network
from baselines.normaliser import ObservationNormaliser
from formation_marl.validation import is_integer

__all__ = ["TorchMLPPolicy", "SB3Policy", "RLlibPolicy"]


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
        obs_mean = checkpoint_statistic(path, config, "obs_mean", obs_dim)
        obs_std = checkpoint_statistic(path, config, "obs_std", obs_dim)
        if (obs_mean is None) != (obs_std is None):
            raise PolicyLoadError(f"cannot load policy from {path}: config needs both obs_mean and obs_std, or neither")
        if obs_std is not None and np.any(obs_std < 0):
            raise PolicyLoadError(f"cannot load policy from {path}: config obs_std must be >= 0, got {obs_std.tolist()}")
        architecture = "gap-scaled" if payload["format"] == GAP_SCALED_FORMAT else "mlp"
        try:
            self.network = build_network(obs_dim, hidden_sizes, activation, architecture, obs_mean, obs_std)
        except PolicyLoadError as error:
            raise PolicyLoadError(f"cannot load policy from {path}: {error}") from None
        try:
            self.network.load_state_dict(payload["state_dict"])
        except RuntimeError as error:
            raise PolicyLoadError(f"cannot load policy from {path}: state_dict does not match its config: {error}") from None
        self.network.eval()
        self.obs_mean = obs_mean
        self.obs_std = obs_std
        self.normaliser = ObservationNormaliser.from_checkpoint(obs_mean, obs_std)
        extra = payload.get("extra", {})
        self.extra: Dict[str, Any] = extra if isinstance(extra, dict) else {}
        self.config = config
        self.format = payload["format"]
        self.torch = torch

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        if self.normaliser is not None:
            observations = self.normaliser.apply(observations)
        with self.torch.no_grad():
            actions = self.network(self.torch.as_tensor(observations, dtype=self.torch.float32))
        return actions.numpy().astype(np.float64)


def _spaces_only_vec_env(observation_space: Any, action_space: Any) -> Any:
    """A one-row VecEnv with a model's spaces, enough for SB3's ``VecNormalize.load`` to check
    them against the statistics; it is never reset or stepped."""
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    class SpacesOnlyVecEnv(VecEnv):
        def reset(self) -> Any:
            raise RuntimeError("a spaces-only VecEnv cannot be reset")

        def step_async(self, actions: Any) -> None:
            raise RuntimeError("a spaces-only VecEnv cannot be stepped")

        def step_wait(self) -> Any:
            raise RuntimeError("a spaces-only VecEnv cannot be stepped")

        def close(self) -> None:
            pass

        def get_attr(self, attr_name: str, indices: Any = None) -> Any:
            return [None]  # render_mode and the like: nothing is rendered

        def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
            raise AttributeError(attr_name)

        def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> Any:
            raise AttributeError(method_name)

        def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> Any:
            return [False]

    return SpacesOnlyVecEnv(1, observation_space, action_space)


class SB3Policy:
    """A Stable-Baselines3 PPO ``.zip`` as a policy, ``predict(obs, deterministic=True)`` per agent row.

    A model trained under ``VecNormalize`` needs its statistics: the file saved beside the
    ``.zip`` (``MODEL_vecnormalize.pkl``, ``MODEL.vecnormalize.pkl``, ``vecnormalize.pkl`` or
    ``vec_normalize.pkl`` in its folder, or ``vecnormalize=PATH``) is loaded with SB3's own
    ``VecNormalize.load`` and applied to the observations (frozen, as at test time). A model
    that ``formation-marl train ppo`` marked as trained on normalised observations is refused
    with :class:`PolicyLoadError` when no statistics are there. A user's model carries no
    such mark, so without a statistics file beside it it is run on raw observations.

    Attributes:
        model: the SB3 model; vecnormalize: the ``VecNormalize`` or ``None``; vecnormalize_path.
    """

    def __init__(self, path: str, obs_dim: int, vecnormalize: Optional[str] = None):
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
        self.vecnormalize_path = vecnormalize if vecnormalize is not None else find_vecnormalize(path)
        self.vecnormalize: Any = None
        if self.vecnormalize_path is None:
            if getattr(self.model, NEEDS_VECNORMALIZE_ATTRIBUTE, False):
                names = ", ".join(pattern.format(stem="MODEL") for pattern in VECNORMALIZE_NAMES)
                raise PolicyLoadError(
                    f"cannot load policy from {path}: the model was trained on VecNormalize-normalised observations "
                    f"and no statistics file is beside it (looked for {names}); copy the run's vecnormalize.pkl next to it"
                )
            return
        from stable_baselines3.common.vec_env import VecNormalize

        try:
            self.vecnormalize = VecNormalize.load(
                self.vecnormalize_path, _spaces_only_vec_env(self.model.observation_space, self.model.action_space)
            )
        except Exception as error:  # pickle, attribute and space-mismatch errors
            raise PolicyLoadError(
                f"cannot load the VecNormalize statistics {self.vecnormalize_path} of {path}: {type(error).__name__}: {error}"
            ) from None
        self.vecnormalize.training = False
        self.vecnormalize.norm_reward = False

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations)
        rows = observations.reshape(-1, observations.shape[-1])
        if self.vecnormalize is not None:
            rows = self.vecnormalize.normalize_obs(rows)
        actions, _ = self.model.predict(rows, deterministic=True)
        return np.asarray(actions, dtype=np.float64).reshape(observations.shape[:-1] + (2,))


# An RLlib algorithm checkpoint folder holds this file; ``formation-marl train rllib`` adds the
# second one (normaliser, observation size, module name) so the folder can be scored alone.


class RLlibPolicy:
    """The shared policy of an RLlib checkpoint (``formation-marl train rllib``), deterministic, CPU.

    Needs Ray RLlib (the ``[rllib]`` extra); without it, score the ``policy.pt`` the trainer
    wrote beside the checkpoint, which holds the same network. Acts with the Gaussian's mean
    on observations normalised by the statistics saved in the checkpoint.
    """

    def __init__(self, path: str, obs_dim: int):
        import json
        import os

        import torch

        try:
            with open(os.path.join(path, RLLIB_POLICY_METADATA), encoding="utf-8") as handle:
                metadata = json.load(handle)
            obs_mean = np.asarray(metadata["obs_mean"], dtype=np.float64)
            obs_std = np.asarray(metadata["obs_std"], dtype=np.float64)
            module_id = str(metadata.get("policy_id", "shared"))
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise PolicyLoadError(f"cannot load policy from {path}: unreadable {RLLIB_POLICY_METADATA} ({error})") from None
        if obs_mean.shape != (obs_dim,) or obs_std.shape != (obs_dim,):
            raise PolicyLoadError(
                f"cannot load policy from {path}: it expects observations of size {obs_mean.size}, the task has {obs_dim}")
        try:
            from ray.rllib.core.rl_module.rl_module import RLModule
        except ImportError:
            raise PolicyLoadError(
                f"cannot load policy from {path}: an RLlib checkpoint needs Ray RLlib (pip install -e '.[rllib]'); "
                f"without Ray, score the {TRAINING_CHECKPOINT} of its training folder instead"
            ) from None
        folder = os.path.join(path, "learner_group", "learner", "rl_module", module_id)
        try:
            self.module = RLModule.from_checkpoint(folder)
        except Exception as error:  # RLlib raises many types for a damaged checkpoint
            raise PolicyLoadError(f"cannot load policy from {path}: {type(error).__name__}: {error}") from None
        self.module.eval()
        self.normaliser = ObservationNormaliser.from_checkpoint(obs_mean, obs_std)
        self.torch = torch

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        rows = self.normaliser.apply(observations).reshape(-1, observations.shape[-1])
        with self.torch.no_grad():
            inputs = self.module.forward_inference({"obs": self.torch.as_tensor(rows, dtype=self.torch.float32)})
        means = inputs["action_dist_inputs"][:, :2].numpy().astype(np.float64)
        return means.reshape(observations.shape[:-1] + (2,))
