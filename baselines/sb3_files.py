"""Stable-Baselines3 files read as data: a PPO ``.zip`` and its ``VecNormalize`` statistics, with
no code of the file run.

SB3's own loaders unpickle (``PPO.load`` the ``data`` entry's serialised objects,
``VecNormalize.load`` the whole ``.pkl``), so a file from a stranger could run anything. Here:

* a ``.zip`` is read from two of its entries: ``data``, as JSON, taking only the plain JSON
  fields SB3 writes beside each pickled object (the spaces' shape and bounds, the
  ``policy_kwargs``' ``net_arch`` and ``activation_fn`` name, ``use_sde``), never the
  ``:serialized:`` pickles; and ``policy.pth``, the torch state dict, with
  ``torch.load(weights_only=True)``. ``policy.optimizer.pth`` and ``pytorch_variables.pth``
  are never opened. The actor is rebuilt from the state dict's layers:
  ``mlp_extractor.policy_net`` (linear layers and the named activation) and ``action_net``,
  which is SB3's ``MlpPolicy`` (``ActorCriticPolicy``) and its deterministic action exactly;
* a ``VecNormalize`` ``.pkl`` is read by :class:`DataOnlyUnpickler`, which imports nothing the
  file names: every class or function it names becomes an inert record of its arguments and
  state, except numpy's array reconstruction, so the statistics come back as arrays and
  numbers and nothing else runs.

Files these readers refuse (a custom policy class, a features extractor with weights, a
squashed gSDE output) load with SB3's own loaders only when the user asks for unpickling
(``allow_pickle``), for files of their own.
"""

from __future__ import annotations

import io
import json
import pickle
import re
import zipfile
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from baselines.checkpoints import NEEDS_VECNORMALIZE_ATTRIBUTE, PolicyLoadError

__all__ = ["SB3Actor", "VecNormalizeStatistics", "read_sb3_actor", "read_vecnormalize", "DataOnlyUnpickler",
           "PICKLE_ROUTE"]

# What an error tells a user whose file only SB3's own (unpickling) loader can read.
PICKLE_ROUTE = ("if the file is your own, load it with SB3's loader (formation-marl eval --allow-pickle, "
                "which runs code stored in the file), or convert it once with formation-marl convert --allow-pickle")
# SB3's activation_fn names (as written in ``data``) and the checkpoint format's names for them.
SB3_ACTIVATIONS = {"Tanh": "tanh", "ReLU": "relu"}
POLICY_PREFIX = "mlp_extractor.policy_net."
# State-dict entries of an ActorCriticPolicy that the deterministic action does not use.
VALUE_PREFIXES = ("mlp_extractor.value_net.", "value_net.")


class SB3Actor(NamedTuple):
    """The deterministic actor of an SB3 PPO ``.zip`` (``MlpPolicy``), as data.

    Attributes:
        obs_dim: the model's observation size.
        hidden_sizes: the widths of ``mlp_extractor.policy_net``'s linear layers.
        activation: ``"tanh"`` or ``"relu"``.
        state_dict: the :func:`baselines.networks.build_mlp` network's weights (``0.weight``, ...).
        action_low, action_high: the model's action box ``(2,)`` float32, where SB3's
            ``predict`` clips the action.
        needs_vecnormalize: ``formation-marl train ppo`` marked the model as trained on
            ``VecNormalize``-normalised observations.
    """

    obs_dim: int
    hidden_sizes: List[int]
    activation: str
    state_dict: Dict[str, Any]
    action_low: np.ndarray
    action_high: np.ndarray
    needs_vecnormalize: bool


class VecNormalizeStatistics(NamedTuple):
    """The observation statistics of a ``VecNormalize`` file; :meth:`normalize` is SB3's
    ``normalize_obs`` (frozen, as at test time)."""

    mean: np.ndarray
    variance: np.ndarray
    epsilon: float
    clip_obs: float
    norm_obs: bool

    def normalize(self, rows: np.ndarray) -> np.ndarray:
        """``rows (..., obs_dim)`` normalised and clipped, float32, as SB3 feeds its policy."""
        if not self.norm_obs:
            return np.asarray(rows)
        scaled = (np.asarray(rows) - self.mean) / np.sqrt(self.variance + self.epsilon)
        return np.clip(scaled, -self.clip_obs, self.clip_obs).astype(np.float32)

    @property
    def divisor(self) -> np.ndarray:
        """``sqrt(variance + epsilon)``, the ``.pt`` format's ``obs_std``."""
        return np.sqrt(self.variance + self.epsilon)


# ---------------------------------------------------------------------------- the .zip
def _json_field(data: Dict[str, Any], name: str) -> Any:
    """A field of SB3's ``data`` JSON: its plain value, or for a pickled object the dict of the
    readable fields SB3 writes beside the pickle (the pickle itself dropped)."""
    value = data.get(name)
    if isinstance(value, dict):
        return {key: item for key, item in value.items() if key != ":serialized:"}
    return value


def _parse_bounds(path: str, text: Any, name: str) -> np.ndarray:
    """A Box bound as SB3 writes it (``str`` of a numpy array, ``"[-1. -1.]"``), float32."""
    if not isinstance(text, str) or not re.fullmatch(r"\s*\[[-+0-9.eEinfa\s]*\]\s*", text):
        raise PolicyLoadError(f"cannot load policy from {path}: the action space's {name} is not readable, got {text!r:.80}")
    try:
        return np.array([float(item) for item in text.strip()[1:-1].split()], dtype=np.float32)
    except ValueError:
        raise PolicyLoadError(f"cannot load policy from {path}: the action space's {name} is not readable, got {text!r:.80}") from None


def _activation(path: str, policy_kwargs: Any) -> str:
    name = "Tanh"  # ActorCriticPolicy's default
    if isinstance(policy_kwargs, dict) and "activation_fn" in policy_kwargs:
        match = re.fullmatch(r"<class 'torch\.nn\.modules\.activation\.(\w+)'>", str(policy_kwargs["activation_fn"]))
        name = match.group(1) if match else str(policy_kwargs["activation_fn"])
    if name not in SB3_ACTIVATIONS:
        raise PolicyLoadError(f"cannot load policy from {path}: activation {name!r} is not one of "
                              f"{list(SB3_ACTIVATIONS)}; {PICKLE_ROUTE}")
    return SB3_ACTIVATIONS[name]


def _actor_layers(path: str, weights: Dict[str, Any]) -> Tuple[List[int], Dict[str, Any]]:
    """The policy net's widths and the weights of the equivalent ``build_mlp`` network."""
    policy_layers = sorted({int(key[len(POLICY_PREFIX):].split(".")[0]) for key in weights if key.startswith(POLICY_PREFIX)})
    expected = {f"{POLICY_PREFIX}{index}.{part}" for index in policy_layers for part in ("weight", "bias")}
    expected |= {"action_net.weight", "action_net.bias"}
    unknown = [key for key in weights if key not in expected and key != "log_std" and not key.startswith(VALUE_PREFIXES)]
    if unknown or not expected <= weights.keys():
        missing = sorted(expected - weights.keys())
        raise PolicyLoadError(f"cannot load policy from {path}: not SB3's MlpPolicy (state dict entries "
                              f"{(unknown or missing)[:4]} {'unexpected' if unknown else 'missing'}); {PICKLE_ROUTE}")
    state: Dict[str, Any] = {}
    hidden_sizes: List[int] = []
    for position, index in enumerate(policy_layers):
        # build_mlp puts an activation after each linear layer, as SB3's policy_net does.
        state[f"{2 * position}.weight"] = weights[f"{POLICY_PREFIX}{index}.weight"]
        state[f"{2 * position}.bias"] = weights[f"{POLICY_PREFIX}{index}.bias"]
        hidden_sizes.append(int(weights[f"{POLICY_PREFIX}{index}.weight"].shape[0]))
    state[f"{2 * len(policy_layers)}.weight"] = weights["action_net.weight"]
    state[f"{2 * len(policy_layers)}.bias"] = weights["action_net.bias"]
    return hidden_sizes, state


def read_sb3_actor(path: str) -> SB3Actor:
    """The deterministic actor of the SB3 PPO model ``path`` (``MlpPolicy``), read without unpickling.

    Raises:
        PolicyLoadError: not an SB3 archive, or a policy this reader does not rebuild (the
            message names the unpickling route for the user's own files).
    """
    import torch

    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
            weights_bytes = archive.read("policy.pth")
    except (zipfile.BadZipFile, KeyError, OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise PolicyLoadError(f"cannot load policy from {path}: not a Stable-Baselines3 PPO model ({type(error).__name__}: "
                              f"{error}; expected a zip archive with the entries data and policy.pth)") from None
    if not isinstance(data, dict):
        raise PolicyLoadError(f"cannot load policy from {path}: its data entry is not a JSON object")
    try:
        weights = torch.load(io.BytesIO(weights_bytes), map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises UnpicklingError, RuntimeError, ... for what is not plain weights
        raise PolicyLoadError(f"cannot load policy from {path}: policy.pth is not a state dict of tensors "
                              f"({type(error).__name__})") from None
    if not isinstance(weights, dict) or not all(isinstance(value, torch.Tensor) for value in weights.values()):
        raise PolicyLoadError(f"cannot load policy from {path}: policy.pth is not a state dict of tensors")
    policy_class = _json_field(data, "policy_class")
    if not (isinstance(policy_class, dict) and "ActorCriticPolicy." in str(policy_class.get("__init__", ""))):
        raise PolicyLoadError(f"cannot load policy from {path}: its policy class is not SB3's MlpPolicy "
                              f"(ActorCriticPolicy); {PICKLE_ROUTE}")
    policy_kwargs = _json_field(data, "policy_kwargs")
    if isinstance(policy_kwargs, dict) and policy_kwargs.get("squash_output"):
        raise PolicyLoadError(f"cannot load policy from {path}: a squashed gSDE output is not read; {PICKLE_ROUTE}")
    hidden_sizes, state = _actor_layers(path, weights)
    observation_space = _json_field(data, "observation_space")
    shape = observation_space.get("_shape") if isinstance(observation_space, dict) else None
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int)):
        raise PolicyLoadError(f"cannot load policy from {path}: its observation space is not a flat Box, shape {shape!r:.80}")
    action_space = _json_field(data, "action_space")
    if not isinstance(action_space, dict) or action_space.get("_shape") != [2]:
        raise PolicyLoadError(f"cannot load policy from {path}: its action space is not a Box of shape (2,)")
    low = _parse_bounds(path, action_space.get("low"), "low")
    high = _parse_bounds(path, action_space.get("high"), "high")
    if low.shape != (2,) or high.shape != (2,):
        raise PolicyLoadError(f"cannot load policy from {path}: the action space's bounds are not of shape (2,)")
    first = state["0.weight"]
    if first.ndim != 2 or first.shape[1] != shape[0] or state[f"{2 * len(hidden_sizes)}.weight"].shape[0] != 2:
        raise PolicyLoadError(f"cannot load policy from {path}: its weights do not match its spaces")
    return SB3Actor(shape[0], hidden_sizes, _activation(path, policy_kwargs), state, low, high,
                    data.get(NEEDS_VECNORMALIZE_ATTRIBUTE) is True)


# ---------------------------------------------------------------------------- pickles as data
class _Record:
    """What a pickle names, kept as data: the global's name, the arguments it was called or
    built with, and the state set on it. Nothing named is imported or called."""

    global_name = "?"

    def __init__(self, *args: Any, **kwargs: Any):
        self.args = args
        self.kwargs = kwargs
        self.state: Any = None

    def __new__(cls, *args: Any, **kwargs: Any) -> _Record:
        record = super().__new__(cls)
        record.args, record.kwargs, record.state = args, kwargs, None
        return record

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def field(self, name: str) -> Any:
        """``name`` from the state the pickle set (a dict, or ``(dict, slots)``)."""
        state = self.state
        if isinstance(state, tuple) and len(state) == 2:
            merged = dict(state[0] or {})
            merged.update(state[1] or {})
            state = merged
        return state.get(name) if isinstance(state, dict) else None


def _numpy_globals() -> Dict[Tuple[str, str], Any]:
    """numpy's array, dtype and scalar reconstruction, the one thing a pickle may call here,
    under the module names numpy 1 and numpy 2 write."""
    reconstruct = np.ndarray.__reduce__(np.zeros(0))[0]
    scalar = np.float64(0).__reduce__()[0]
    allowed: Dict[Tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(module, "_reconstruct")] = reconstruct
        allowed[(module, "scalar")] = scalar
    return allowed


class DataOnlyUnpickler(pickle.Unpickler):
    """An unpickler that runs no code from the file: every global the pickle names becomes a
    :class:`_Record` subclass (so calling or building it only records), except numpy's array
    reconstruction. The result holds arrays, numbers, strings, containers and records."""

    _allowed = _numpy_globals()

    def find_class(self, module: str, name: str) -> Any:
        allowed = self._allowed.get((module, name))
        if allowed is not None:
            return allowed
        return type(name, (_Record,), {"global_name": f"{module}.{name}"})

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("persistent ids are not read")


def _float_array(path: str, value: Any, name: str) -> np.ndarray:
    if not isinstance(value, np.ndarray) or value.dtype.kind != "f" or value.ndim != 1:
        raise PolicyLoadError(f"cannot load the VecNormalize statistics {path}: {name} is not a 1-d float array")
    return value.astype(np.float64)


def read_vecnormalize(path: str, obs_dim: Optional[int] = None) -> VecNormalizeStatistics:
    """The observation statistics of the ``VecNormalize`` file ``path``, read by :class:`DataOnlyUnpickler`.

    Raises:
        PolicyLoadError: not a ``VecNormalize`` pickle, statistics of another size, or non-finite values.
    """
    try:
        with open(path, "rb") as handle:
            root = DataOnlyUnpickler(handle).load()
    except Exception as error:  # a damaged or foreign pickle fails in many ways
        raise PolicyLoadError(f"cannot load the VecNormalize statistics {path}: {type(error).__name__}: {error}") from None
    statistics = root.field("obs_rms") if isinstance(root, _Record) else None
    if not isinstance(statistics, _Record):
        raise PolicyLoadError(f"cannot load the VecNormalize statistics {path}: not a pickled VecNormalize "
                              f"(its observation statistics obs_rms are missing)")
    mean = _float_array(path, statistics.field("mean"), "obs_rms.mean")
    variance = _float_array(path, statistics.field("var"), "obs_rms.var")
    values = {name: root.field(name) for name in ("epsilon", "clip_obs", "norm_obs")}
    if not all(isinstance(values[name], (float, int)) and not isinstance(values[name], bool) for name in ("epsilon", "clip_obs")):
        raise PolicyLoadError(f"cannot load the VecNormalize statistics {path}: epsilon and clip_obs must be numbers, "
                              f"got {values['epsilon']!r:.40}, {values['clip_obs']!r:.40}")
    if not isinstance(values["norm_obs"], bool):
        raise PolicyLoadError(f"cannot load the VecNormalize statistics {path}: norm_obs must be true or false")
    if mean.shape != variance.shape or (obs_dim is not None and mean.shape != (obs_dim,)):
        raise PolicyLoadError(f"cannot load the VecNormalize statistics {path}: statistics of shape {mean.shape}, "
                              f"{variance.shape} for observations of size {obs_dim}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(variance)) and np.all(variance >= 0)):
        raise PolicyLoadError(f"cannot load the VecNormalize statistics {path}: the mean and variance must be finite, "
                              f"the variance >= 0")
    return VecNormalizeStatistics(mean, variance, float(values["epsilon"]), float(values["clip_obs"]), values["norm_obs"])

