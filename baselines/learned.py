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
from baselines.networks import build_mlp, build_network
from baselines.normaliser import ObservationNormaliser
from baselines.sb3_files import SB3Actor, VecNormalizeStatistics, read_sb3_actor, read_vecnormalize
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
    """A Stable-Baselines3 PPO ``.zip`` as a policy, the deterministic action per agent row.

    By default the file is read as data (:mod:`baselines.sb3_files`): the ``MlpPolicy``'s actor
    from its weights and the JSON fields of ``data``, with no pickle of the file opened, so a
    stranger's file runs no code; its action is the one SB3's ``predict(obs,
    deterministic=True)`` gives. With ``allow_pickle`` the file is loaded by SB3's own
    ``PPO.load`` and ``VecNormalize.load``, which unpickle (and so may run code stored in the
    file): for the user's own files, custom policy classes included.

    A model trained under ``VecNormalize`` needs its statistics: the file saved beside the
    ``.zip`` (``MODEL_vecnormalize.pkl``, ``MODEL.vecnormalize.pkl``, ``vecnormalize.pkl`` or
    ``vec_normalize.pkl`` in its folder, or ``vecnormalize=PATH``) is read and applied to the
    observations (frozen, as at test time). A model that ``formation-marl train ppo`` marked as
    trained on normalised observations is refused with :class:`PolicyLoadError` when no
    statistics are there. A user's model carries no such mark, so without a statistics file
    beside it it is run on raw observations.

    Attributes:
        actor: the :class:`~baselines.sb3_files.SB3Actor` read from the file (``None`` with ``allow_pickle``).
        statistics: the :class:`~baselines.sb3_files.VecNormalizeStatistics` or ``None``;
        model, vecnormalize: SB3's objects, with ``allow_pickle`` only; vecnormalize_path.
    """

    def __init__(self, path: str, obs_dim: int, vecnormalize: Optional[str] = None, allow_pickle: bool = False):
        import torch

        self.torch = torch
        self.actor: Optional[SB3Actor] = None
        self.statistics: Optional[VecNormalizeStatistics] = None
        self.model: Any = None
        self.vecnormalize: Any = None
        if allow_pickle:
            self._load_with_sb3(path)
            shape = getattr(self.model.observation_space, "shape", None)
            needs_statistics = bool(getattr(self.model, NEEDS_VECNORMALIZE_ATTRIBUTE, False))
        else:
            self.actor = read_sb3_actor(path)
            shape = (self.actor.obs_dim,)
            needs_statistics = self.actor.needs_vecnormalize
        if shape != (obs_dim,):
            raise PolicyLoadError(
                f"cannot load policy from {path}: it expects observations of shape {shape}, the task has ({obs_dim},)"
            )
        self.vecnormalize_path = vecnormalize if vecnormalize is not None else find_vecnormalize(path)
        if self.vecnormalize_path is None:
            if needs_statistics:
                names = ", ".join(pattern.format(stem="MODEL") for pattern in VECNORMALIZE_NAMES)
                raise PolicyLoadError(
                    f"cannot load policy from {path}: the model was trained on VecNormalize-normalised observations "
                    f"and no statistics file is beside it (looked for {names}); copy the run's vecnormalize.pkl next to it"
                )
        elif allow_pickle:
            self._load_vecnormalize_with_sb3(path)
        else:
            self.statistics = read_vecnormalize(self.vecnormalize_path, obs_dim)
        if self.actor is not None:
            self.network = build_mlp(obs_dim, self.actor.hidden_sizes, self.actor.activation)
            try:
                self.network.load_state_dict(self.actor.state_dict)
            except RuntimeError as error:
                raise PolicyLoadError(f"cannot load policy from {path}: its weights do not fit its layers: {error}") from None
            self.network.eval()

    def _load_with_sb3(self, path: str) -> None:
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

    def _load_vecnormalize_with_sb3(self, path: str) -> None:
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
        if self.actor is None:
            if self.vecnormalize is not None:
                rows = self.vecnormalize.normalize_obs(rows)
            actions, _ = self.model.predict(rows, deterministic=True)
        else:
            if self.statistics is not None:
                rows = self.statistics.normalize(rows)
            # SB3's predict: float32 inputs, the Gaussian's mean, clipped into the model's action box.
            with self.torch.no_grad():
                means = self.network(self.torch.as_tensor(rows).float()).numpy()
            actions = np.clip(means, self.actor.action_low, self.actor.action_high)
        return np.asarray(actions, dtype=np.float64).reshape(observations.shape[:-1] + (2,))


# An RLlib algorithm checkpoint folder holds this file; ``formation-marl train rllib`` adds the
# second one (normaliser, observation size, module name) so the folder can be scored alone.


class RLlibPolicy:
    """The shared policy of an RLlib checkpoint (``formation-marl train rllib``), deterministic, CPU.

    RLlib restores a module by unpickling its class and state, which may run code stored in
    the folder, so it is loaded only with ``allow_pickle`` (for the user's own checkpoints);
    otherwise :class:`PolicyLoadError` names the safe routes: the ``policy.pt`` the trainer
    wrote beside the checkpoint (the same network), or ``formation-marl convert``. Needs Ray
    RLlib (the ``[rllib]`` extra). Acts with the Gaussian's mean on observations normalised
    by the statistics saved in the checkpoint.
    """

    def __init__(self, path: str, obs_dim: int, allow_pickle: bool = False):
        import json
        import os

        import torch

        if not allow_pickle:
            raise PolicyLoadError(
                f"cannot load policy from {path}: RLlib restores a checkpoint by unpickling it, which may run code "
                f"stored in it; score the {TRAINING_CHECKPOINT} of its training folder (the same network), or, if "
                f"the checkpoint is your own, pass --allow-pickle or convert it once with "
                f"formation-marl convert --allow-pickle {path} --out policy.pt"
            )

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
