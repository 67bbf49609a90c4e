"""The learned-policy checkpoint formats (save, read, versions): written by ``train/``, turned into
policies by :mod:`baselines.learned` and :mod:`baselines.residual`, scored by ``eval/``. Six formats:

* ``*.pt`` — a torch file written by :func:`save_mlp_checkpoint`: a dict with
  ``format = "formation-marl-mlp-v1"``, ``state_dict`` (of :func:`baselines.networks.build_mlp`),
  ``config = {"obs_dim", "hidden_sizes", "activation", "obs_mean", "obs_std"}`` and
  ``extra`` (free-form metadata: training config, task or family, package version). The
  network maps a normalised observation ``(obs - obs_mean) / obs_std`` to a Frenet-frame
  acceleration and is shared by all agents. Loaded with ``torch.load(weights_only=True)``,
  so a checkpoint cannot run code.
* ``*.pt`` with ``format = "formation-marl-residual-v2"`` — a **residual policy on the expert**
  (:class:`baselines.residual.ResidualPolicy`): the same payload, plus ``config["residual"] = {"gate_scale",
  "expert_gains", "law", "dt"}``. Its action is the expert's law from the observation (``law``
  one of :data:`formation_marl.prediction.EXPERT_LAWS` with the gains ``expert_gains``; ``dt``,
  the control period, for the predictive law, else ``None``) plus the network's correction
  scaled by :func:`correction_gate`, which vanishes at the agent's desired state. Files of
  ``formation-marl-residual-v1`` (no ``law`` or ``dt``: the plain law) load as before.
* ``*.pt`` with ``format = "formation-marl-gap-scaled-v1"`` — a learned policy whose network
  is :class:`baselines.gap_scaled.GapScaledNetwork` (its feedback on the gaps scales with the
  desired gaps); the same payload, ``config["architecture"] = "gap-scaled"``, the normaliser
  required. No expert inside: it is loaded and scored as any :class:`baselines.learned.TorchMLPPolicy`.
* ``*.zip`` — a Stable-Baselines3 PPO model, run with ``predict(obs, deterministic=True)``
  on the ``(B·N, obs_dim)`` agent rows (parameter sharing, as in the SB3 adapter), on
  observations normalised by the ``VecNormalize`` statistics saved beside it when there are
  any (:class:`baselines.learned.SB3Policy`).
* an RLlib checkpoint folder (``rllib_checkpoint.json`` inside) with the run's normaliser in
  ``formation_marl_policy.json`` (:class:`baselines.learned.RLlibPolicy`).
"""

from __future__ import annotations

import io
from typing import Any, Dict, Optional, Sequence

import numpy as np

from formation_marl.io import atomic_write_bytes
from formation_marl.prediction import DEFAULT_LEAD, EXPERT_LAWS
from formation_marl.validation import is_real_number

__all__ = [
    "MLP_FORMAT",
    "RESIDUAL_FORMAT",
    "RESIDUAL_FORMAT_V1",
    "RESIDUAL_FORMATS",
    "GAP_SCALED_FORMAT",
    "ARCHITECTURES",
    "TRAINING_CHECKPOINT",
    "ACTIVATIONS",
    "PolicyLoadError",
    "save_mlp_checkpoint",
    "read_mlp_checkpoint",
    "is_rllib_checkpoint",
    "VECNORMALIZE_NAMES",
    "find_vecnormalize",
    "checkpoint_statistic",
    "torch_file_bytes",
    "CHECKPOINT_FORMATS",
    "NEEDS_VECNORMALIZE_ATTRIBUTE",
    "RLLIB_CHECKPOINT_MARKER",
    "RLLIB_POLICY_METADATA",
    "residual_law_problem",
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
    optionally ``"law"`` (default ``"expert"``), ``"dt"`` (required by the predictive law) and
    ``"lead"`` (how many control periods ahead the predictive law predicts, default ½))
    a residual policy's checkpoint that :class:`ResidualPolicy` loads; with ``architecture``
    ``"gap-scaled"`` a ``formation-marl-gap-scaled-v1`` checkpoint of that network.

    The file is written to a temporary name and moved into place, so ``path`` holds the
    previous checkpoint or the new one, never a partial file. ``extra`` must hold only what
    ``torch.load(weights_only=True)`` reads back: numbers, strings, lists, dicts, tensors.
    """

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
        lead = residual.get("lead", DEFAULT_LEAD)
        problem = residual_law_problem(law, dt, lead)
        if problem is not None:
            raise ValueError(f"save_mlp_checkpoint: {problem}")
        config["residual"] = {"gate_scale": float(residual["gate_scale"]),
                              "expert_gains": {name: float(value) for name, value in residual["expert_gains"].items()},
                              "law": law, "dt": None if dt is None else float(dt)}
        if lead != DEFAULT_LEAD:
            config["residual"]["lead"] = float(lead)
    checkpoint_format = MLP_FORMAT if residual is None else RESIDUAL_FORMAT
    if architecture == "gap-scaled":
        if residual is not None:
            raise ValueError("save_mlp_checkpoint: a residual policy's network is an MLP, got architecture 'gap-scaled'")
        checkpoint_format = GAP_SCALED_FORMAT
        config["architecture"] = architecture
    payload = {"format": checkpoint_format, "state_dict": model.state_dict(), "config": config, "extra": extra or {}}
    atomic_write_bytes(path, torch_file_bytes(payload))


def torch_file_bytes(payload: Any) -> bytes:
    """``torch.save(payload)`` as bytes. Saved to a buffer, not to the temporary file of the atomic
    write, whose random name torch would record inside the archive: the same payload gives the
    same bytes."""
    import torch

    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return buffer.getvalue()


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


def checkpoint_statistic(path: str, config: Dict[str, Any], name: str, obs_dim: int) -> Optional[np.ndarray]:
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


def residual_law_problem(law: Any, dt: Any, lead: Any = DEFAULT_LEAD) -> Optional[str]:
    """What is wrong with a residual's ``law``, control period ``dt`` and prediction ``lead``
    (control periods), or ``None``."""
    if law not in EXPERT_LAWS:
        return f"residual law must be one of {list(EXPERT_LAWS)}, got {law!r}"
    if law == "predictive-expert" and not (is_real_number(dt) and 0 < dt < float("inf")):
        return f"the predictive law needs the control period dt > 0, got {dt!r}"
    if not (is_real_number(lead) and 0 <= lead < float("inf")):
        return f"the residual law's lead must be a finite number of control periods >= 0, got {lead!r}"
    if lead != DEFAULT_LEAD and law != "predictive-expert":
        return f"a lead sets how far the predictive law predicts: the {law!r} law takes none, got {lead!r}"
    return None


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


RLLIB_CHECKPOINT_MARKER = "rllib_checkpoint.json"
RLLIB_POLICY_METADATA = "formation_marl_policy.json"


def is_rllib_checkpoint(path: str) -> bool:
    """``path`` is an RLlib checkpoint folder written by ``formation-marl train rllib``."""
    import os

    return os.path.isfile(os.path.join(path, RLLIB_CHECKPOINT_MARKER)) and os.path.isfile(
        os.path.join(path, RLLIB_POLICY_METADATA))


