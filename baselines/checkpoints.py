"""The learned-policy checkpoint formats: written by ``train/``, loaded by policies, scored by ``eval/``.

* ``*.pt`` — a torch file written by :func:`save_mlp_checkpoint`: a dict with
  ``format = "formation-marl-mlp-v1"``, ``state_dict`` (of :func:`build_mlp`),
  ``config = {"obs_dim", "hidden_sizes", "activation", "obs_mean", "obs_std"}`` and
  ``extra`` (free-form metadata: training config, task or family, package version). The
  network maps a normalised observation ``(obs - obs_mean) / obs_std`` to a Frenet-frame
  acceleration and is shared by all agents. Loaded with ``torch.load(weights_only=True)``,
  so a checkpoint cannot run code.
* ``*.pt`` with ``format = "formation-marl-residual-v2"`` — a **residual policy on the expert**
  (:class:`ResidualPolicy`): the same payload, plus ``config["residual"] = {"gate_scale",
  "expert_gains", "law", "dt"}``. Its action is the expert's law from the observation (``law``
  one of :data:`formation_marl.prediction.EXPERT_LAWS` with the gains ``expert_gains``; ``dt``,
  the control period, for the predictive law, else ``None``) plus the network's correction
  scaled by :func:`correction_gate`, which vanishes at the agent's desired state. Files of
  ``formation-marl-residual-v1`` (no ``law`` or ``dt``: the plain law) load as before.
* ``*.pt`` with ``format = "formation-marl-gap-scaled-v1"`` — a learned policy whose network
  is :class:`baselines.gap_scaled.GapScaledNetwork` (its feedback on the gaps scales with the
  desired gaps); the same payload, ``config["architecture"] = "gap-scaled"``, the normaliser
  required. No expert inside: it is loaded and scored as any :class:`TorchMLPPolicy`.
* ``*.zip`` — a Stable-Baselines3 PPO model, run with ``predict(obs, deterministic=True)``
  on the ``(B·N, obs_dim)`` agent rows (parameter sharing, as in the SB3 adapter), on
  observations normalised by the ``VecNormalize`` statistics saved beside it when there are
  any (:class:`SB3Policy`).
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Sequence

import numpy as np

from baselines.normaliser import ObservationNormaliser
from formation_marl import ObservationLayout
from formation_marl.controller import ExpertGains
from formation_marl.io import atomic_write
from formation_marl.prediction import EXPERT_LAWS, law_action
from formation_marl.validation import is_integer, is_real_number

__all__ = [
    "MLP_FORMAT",
    "RESIDUAL_FORMAT",
    "RESIDUAL_FORMAT_V1",
    "RESIDUAL_FORMATS",
    "GAP_SCALED_FORMAT",
    "ARCHITECTURES",
    "build_network",
    "ResidualPolicy",
    "correction_gate",
    "load_torch_policy",
    "TRAINING_CHECKPOINT",
    "ACTIVATIONS",
    "PolicyLoadError",
    "build_mlp",
    "save_mlp_checkpoint",
    "read_mlp_checkpoint",
    "TorchMLPPolicy",
    "SB3Policy",
    "RLlibPolicy",
    "is_rllib_checkpoint",
    "VECNORMALIZE_NAMES",
    "find_vecnormalize",
]

MLP_FORMAT = "formation-marl-mlp-v1"
RESIDUAL_FORMAT = "formation-marl-residual-v2"
# The first residual format: the plain law only (no ``law`` or ``dt`` in its config).
RESIDUAL_FORMAT_V1 = "formation-marl-residual-v1"
RESIDUAL_FORMATS = (RESIDUAL_FORMAT_V1, RESIDUAL_FORMAT)
GAP_SCALED_FORMAT = "formation-marl-gap-scaled-v1"
CHECKPOINT_FORMATS = (MLP_FORMAT, RESIDUAL_FORMAT_V1, RESIDUAL_FORMAT, GAP_SCALED_FORMAT)
# Network architectures of a .pt policy: a plain MLP, or GapScaledNetwork.
ARCHITECTURES = ("mlp", "gap-scaled")
# The checkpoint file inside a training output folder (``formation-marl train ... --out DIR``).
TRAINING_CHECKPOINT = "policy.pt"
ACTIVATIONS = ("tanh", "relu")


class PolicyLoadError(ValueError):
    """A policy name or checkpoint that cannot be turned into a policy; the message says why."""


def build_mlp(obs_dim: int, hidden_sizes: Sequence[int], activation: str = "tanh") -> Any:
    """A torch MLP ``obs_dim → hidden_sizes → 2`` (the ``.pt`` checkpoint's network)."""
    if activation not in ACTIVATIONS:
        raise PolicyLoadError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
    # torch is imported only where a torch policy is built (the package runs without it).
    from baselines.mlp import mlp

    return mlp(obs_dim, hidden_sizes, activation)


def build_network(obs_dim: int, hidden_sizes: Sequence[int], activation: str = "tanh", architecture: str = "mlp",
                  obs_mean: Optional[np.ndarray] = None, obs_divisor: Optional[np.ndarray] = None) -> Any:  # fmt: skip
    """The policy network of ``architecture``: :func:`build_mlp`, or a
    :class:`~baselines.gap_scaled.GapScaledNetwork` (which needs the normaliser's statistics)."""
    if architecture not in ARCHITECTURES:
        raise PolicyLoadError(f"architecture must be one of {list(ARCHITECTURES)}, got {architecture!r}")
    if architecture == "mlp":
        return build_mlp(obs_dim, hidden_sizes, activation)
    if activation not in ACTIVATIONS:
        raise PolicyLoadError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
    if obs_mean is None or obs_divisor is None:
        raise PolicyLoadError("a gap-scaled network needs the observation normaliser (obs_mean and obs_std)")
    # torch is imported only where a torch policy is built (the package runs without it).
    from baselines.gap_scaled import GapScaledNetwork

    try:
        return GapScaledNetwork(obs_dim, hidden_sizes, activation, obs_mean, obs_divisor)
    except ValueError as error:
        raise PolicyLoadError(str(error)) from None


def save_mlp_checkpoint(
    path: str,
    model: Any,
    obs_dim: int,
    hidden_sizes: Sequence[int],
    activation: str = "tanh",
    obs_mean: Optional[np.ndarray] = None,
    obs_std: Optional[np.ndarray] = None,
    extra: Optional[Dict[str, Any]] = None,
    residual: Optional[Dict[str, Any]] = None,
    architecture: str = "mlp",
) -> None:
    """Write a ``.pt`` checkpoint that :class:`TorchMLPPolicy` loads (normaliser statistics included);
    with ``residual`` (``{"gate_scale": s, "expert_gains": {"lam1", "lam2", "mu", "sigma"}}``, and
    optionally ``"law"`` (default ``"expert"``) and ``"dt"`` (required by the predictive law))
    a residual policy's checkpoint that :class:`ResidualPolicy` loads; with ``architecture``
    ``"gap-scaled"`` a ``formation-marl-gap-scaled-v1`` checkpoint of that network.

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
    if residual is not None:
        law = residual.get("law", "expert")
        dt = residual.get("dt")
        problem = residual_law_problem(law, dt)
        if problem is not None:
            raise ValueError(f"save_mlp_checkpoint: {problem}")
        config["residual"] = {"gate_scale": float(residual["gate_scale"]),
                              "expert_gains": {name: float(value) for name, value in residual["expert_gains"].items()},
                              "law": law, "dt": None if dt is None else float(dt)}
    checkpoint_format = MLP_FORMAT if residual is None else RESIDUAL_FORMAT
    if architecture == "gap-scaled":
        if residual is not None:
            raise ValueError("save_mlp_checkpoint: a residual policy's network is an MLP, got architecture 'gap-scaled'")
        checkpoint_format = GAP_SCALED_FORMAT
        config["architecture"] = architecture
    payload = {"format": checkpoint_format, "state_dict": model.state_dict(), "config": config, "extra": extra or {}}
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
    if not isinstance(payload, dict) or payload.get("format") not in CHECKPOINT_FORMATS or "state_dict" not in payload:
        raise PolicyLoadError(
            f"cannot load policy from {path}: not a formation-marl MLP checkpoint "
            f"(expected a dict with format one of {list(CHECKPOINT_FORMATS)}, 'state_dict' and 'config')"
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


def residual_law_problem(law: Any, dt: Any) -> Optional[str]:
    """What is wrong with a residual's ``law`` and control period ``dt``, or ``None``."""
    if law not in EXPERT_LAWS:
        return f"residual law must be one of {list(EXPERT_LAWS)}, got {law!r}"
    if law == "predictive-expert" and not (is_real_number(dt) and 0 < dt < float("inf")):
        return f"the predictive law needs the control period dt > 0, got {dt!r}"
    return None


def correction_gate(observations: np.ndarray, layout: ObservationLayout, scale: float) -> np.ndarray:
    """``tanh(e / scale)`` per agent ``(...,)``, ``e`` the norm of the agent's own formation
    errors read from its observation (radial error, both gap errors, angular-rate error):
    0 at the agent's desired state, so a gated correction keeps the expert's equilibrium."""
    radial = layout.get(observations, "radial_error")
    gap_next = layout.get(observations, "gap_next") - layout.get(observations, "desired_gap_next")
    gap_prev = layout.get(observations, "gap_prev") - layout.get(observations, "desired_gap_prev")
    rate = layout.get(observations, "angular_rate") - layout.get(observations, "desired_rate")
    return np.tanh(np.sqrt(radial ** 2 + gap_next ** 2 + gap_prev ** 2 + rate ** 2) / scale)


class ResidualPolicy(TorchMLPPolicy):
    """A residual policy on the expert (:data:`RESIDUAL_FORMATS`): the expert's law (its gains,
    plain or predictive) from each agent's observation plus the network's correction times
    :func:`correction_gate`. Frenet-frame actions; the env clips them to its action box as it
    clips any policy's."""

    def __init__(self, path: str, obs_dim: int):
        super().__init__(path, obs_dim)
        residual = self.config.get("residual")
        try:
            self.gate_scale = float(residual["gate_scale"])
            self.gains = ExpertGains(**{name: float(residual["expert_gains"][name])
                                        for name in ("lam1", "lam2", "mu", "sigma")})
        except (TypeError, KeyError, ValueError):
            raise PolicyLoadError(f"cannot load policy from {path}: config residual must hold gate_scale and "
                                  f"expert_gains (lam1, lam2, mu, sigma), got {residual!r:.200}") from None
        if not self.gate_scale > 0:
            raise PolicyLoadError(f"cannot load policy from {path}: residual gate_scale must be > 0, got {self.gate_scale}")
        # A v1 file predates the law and dt: it is the plain law.
        self.law = residual.get("law") if self.format == RESIDUAL_FORMAT else "expert"
        self.dt = residual.get("dt") if self.format == RESIDUAL_FORMAT else None
        problem = residual_law_problem(self.law, self.dt)
        if problem is not None:
            raise PolicyLoadError(f"cannot load policy from {path}: {problem}")
        self.layout = ObservationLayout.for_action_frame("frenet")
        if self.layout.size != obs_dim:
            raise PolicyLoadError(f"cannot load policy from {path}: a residual policy acts in the Frenet frame "
                                  f"(observations of size {self.layout.size}), the task has {obs_dim}")

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        gate = correction_gate(observations, self.layout, self.gate_scale)
        base = law_action(observations, self.layout, self.gains, self.law, self.dt)
        return base + gate[..., None] * super().act(observations)


def load_torch_policy(path: str, obs_dim: int) -> TorchMLPPolicy:
    """The policy of a ``.pt`` checkpoint: :class:`ResidualPolicy` or :class:`TorchMLPPolicy` by its format."""
    if read_mlp_checkpoint(path)["format"] in RESIDUAL_FORMATS:
        return ResidualPolicy(path, obs_dim)
    return TorchMLPPolicy(path, obs_dim)


# Where a model's VecNormalize statistics are looked for, beside the .zip ({stem} is its name
# without .zip): the names SB3 users and the RL Zoo save them under.
VECNORMALIZE_NAMES = ("{stem}_vecnormalize.pkl", "{stem}.vecnormalize.pkl", "vecnormalize.pkl", "vec_normalize.pkl")
# Set on a saved SB3 model by train.ppo.trainer: the model was trained on normalised observations.
NEEDS_VECNORMALIZE_ATTRIBUTE = "formation_marl_vecnormalize"


def find_vecnormalize(path: str) -> Optional[str]:
    """The ``VecNormalize`` file saved beside the SB3 model ``path`` (see ``VECNORMALIZE_NAMES``), or ``None``."""
    import os

    folder = os.path.dirname(os.path.abspath(path))
    stem = os.path.basename(path)[: -len(".zip")] if path.endswith(".zip") else os.path.basename(path)
    for pattern in VECNORMALIZE_NAMES:
        candidate = os.path.join(folder, pattern.format(stem=stem))
        if os.path.isfile(candidate):
            return candidate
    return None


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
RLLIB_CHECKPOINT_MARKER = "rllib_checkpoint.json"
RLLIB_POLICY_METADATA = "formation_marl_policy.json"


def is_rllib_checkpoint(path: str) -> bool:
    """``path`` is an RLlib checkpoint folder written by ``formation-marl train rllib``."""
    import os

    return os.path.isfile(os.path.join(path, RLLIB_CHECKPOINT_MARKER)) and os.path.isfile(
        os.path.join(path, RLLIB_POLICY_METADATA))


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
