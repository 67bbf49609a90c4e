"""PPO with parameter sharing: one Stable-Baselines3 policy for every agent row.

    formation-marl train ppo --task paper-1 --timesteps 8000000 --seed 0 --out runs/ppo-paper-1-s0
    formation-marl train ppo --config train/configs/ppo-paper-1.json --seed 1 --out runs/ppo-paper-1-s1
    formation-marl train ppo --family small --init runs/bc-small/policy.pt --timesteps 4000000 --seed 0 --out runs/bc-ppo
    formation-marl train ppo --resume runs/ppo-paper-1-s0

Training runs SB3's ``PPO`` on the rows of :func:`formation_marl.sb3_vec_env` (a task), or
on :class:`FamilyVecEnv`, one ``sb3_vec_env`` per agent count of a training family of
:mod:`train.family` whose formations are redrawn during training (a family). Starts come
from the training seed streams of :mod:`train.family`, never from the evaluation suite.

## Observation normalisation

SB3's ``VecNormalize``; rewards are transformed (``reward_transform``, by default the log of
the cost, which keeps paying for precision near the formation as the score does), multiplied
by ``reward_scale`` and, from scratch, also
divided by the running scale of the discounted return (SB3's ``norm_reward``), so the value
loss stays of order one and does not take over the shared gradient-norm clip. Its divisor is ``sqrt(var + obs_std_floor²)``: an input that is constant
in training (the desired radius of a single task, a static target's zero acceleration)
is divided by at least ``obs_std_floor`` (default 1), never amplified, so a formation
or target unlike the training one does not blow its inputs up. Observations are not
clipped (``clip_obs`` is 10⁶), so the exported network sees what the SB3 model sees.

## Outputs (``--out DIR``)

* ``policy.pt`` — the deterministic action (the Gaussian's mean) as the MLP checkpoint of
  :mod:`baselines.checkpoints` with the normaliser's mean and divisor, so
  ``formation-marl eval --policy DIR`` scores it like any other policy;
* ``model.zip`` and ``vecnormalize.pkl`` — the SB3 model and its ``VecNormalize``
  statistics, as SB3 users save them (``formation-marl eval --policy DIR/model.zip`` loads
  the statistics beside the model);
* ``config.json`` — the :class:`PPOConfig`; ``log.csv`` — one row per rollout (agent-steps, the
  environment's reward after the transform, the action noise, the PPO losses, KL and clip
  fraction, the learning rate, training seconds);
* ``snapshots/step_XXXXXXXXXX.pt`` — the exported policy every ``snapshot_every`` agent-steps,
  its step and training wall clock in ``extra`` (``formation-marl curves`` scores them on
  the suite's held-out starts, so the training clock holds training only);
* ``checkpoint/`` — every ``checkpoint_every`` agent-steps: the model, the normaliser, the
  simulators, the last observations and every random generator, so ``--resume`` continues
  a killed run to the weights an uninterrupted run reaches (tested).

## Warm start (``--init BC.pt``)

The policy's mean network is the BC network (same layers, same weights, and the BC
normaliser kept fixed for the whole run), so the PPO policy's deterministic action equals
the BC action at step 0. The value network starts from SB3's orthogonal initialisation and
learns alone for the first ``critic_warmup_steps`` agent-steps (the policy is frozen, so
PPO's first updates do not follow a random critic's advantages); the action noise starts at
``exp(init_log_std)`` in every component and is learned afterwards.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import pickle
import random
import shutil
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from baselines.checkpoints import (
    TRAINING_CHECKPOINT,
    PolicyLoadError,
    build_mlp,
    read_mlp_checkpoint,
    save_mlp_checkpoint,
)
from formation_marl.io import atomic_write, atomic_write_text
from formation_marl.validation import is_integer, is_real_number
from formation_marl.vec_env import FormationVecEnv
from train.config_files import field_docs, flag_type, read_config_file
from train.family import FAMILIES, TrainingScenario, family_scenarios, reset_seed, resolve_task_name, task_scenario

__all__ = [
    "PPOConfig",
    "PPOConfigError",
    "FamilyVecEnv",
    "train_ppo",
    "export_policy",
    "run_ppo",
    "MODEL_FILE",
    "VECNORMALIZE_FILE",
]

MODEL_FILE = "model.zip"
VECNORMALIZE_FILE = "vecnormalize.pkl"
CONFIG_FILE = "config.json"
LOG_FILE = "log.csv"
SNAPSHOT_FOLDER = "snapshots"
CHECKPOINT_FOLDER = "checkpoint"
STATE_FILE = "state.pkl"
LOG_FIELDS = ("step", "iteration", "mean_transformed_reward", "episodes", "abs_radial_error_at_episode_ends", "action_std",
              "policy_loss", "value_loss", "approx_kl", "clip_fraction", "learning_rate", "seconds")
RUN_FILES = (TRAINING_CHECKPOINT, MODEL_FILE, VECNORMALIZE_FILE, CONFIG_FILE, LOG_FILE)
# Observations are not clipped: the exported .pt network has no clip, and the two must agree.
NO_CLIP = 1e6
# Family slots draw their formations from a block of the family far from those BC data use.
FAMILY_POOL_FIRST = 10_000


class PPOConfigError(ValueError):
    """A PPO configuration value or file that is not valid; the message names the field."""


@dataclass
class PPOConfig:
    """One PPO run. Every field can be set in a ``--config`` JSON file or by its flag."""

    task: Optional[str] = None
    """A paper task to train on (``paper-1``, ``paper-2``, ``paper-3`` or the ``-v0`` id); or use ``family``."""
    family: Optional[str] = None
    """A training family of :mod:`train.family` (``small``: N from 3 to 12) to train on."""
    timesteps: int = 4_000_000
    """Agent-steps of training (SB3's ``num_timesteps``: one per agent row per control step)."""
    seed: int = 0
    """Seeds the network, the action noise, the minibatches, the starts and the family draws."""
    init: Optional[str] = None
    """A BC ``.pt`` checkpoint whose network becomes the policy's mean (warm start); None: from scratch."""
    num_envs: int = 32
    """Formations simulated in parallel for a task (rows = num_envs · N)."""
    envs_per_agent_count: int = 4
    """Family: formations simulated per agent count N (rows = this · Σ N)."""
    resample_every: int = 5
    """Family: rollouts between redraws of each slot's formation."""
    horizon: int = 300
    """Steps per training episode (truncated, with the value bootstrapped)."""
    dt: float = 0.05
    """Control period of the training environments (the suite's tasks use 0.05)."""
    reward: str = "local"
    """The environment's reward: ``local`` (each agent's own errors) or ``team`` (their mean)."""
    radial_weight: float = 1.0
    """The reward's weight on the squared radial error."""
    gap_weight: float = 1.0
    """The reward's weight on the squared gap errors (to both ring neighbours)."""
    rate_weight: float = 1.0
    """The reward's weight on the squared angular-rate error."""
    effort_weight: float = 0.01
    """The reward's weight on the excess control effort."""
    reward_transform: str = "none"
    """``log``: PPO sees ``-log(1 + c/reward_log_floor²)`` of the environment's cost ``c = -reward``,
    so halving a small error pays as much as halving a large one (the score's log scale);
    ``none``: the environment's reward itself."""
    reward_log_floor: float = 0.05
    """The error size below which the ``log`` transform is nearly linear again."""
    reward_scale: float = 1.0
    """Rewards (after the transform) are multiplied by this before PPO sees them."""
    hidden_sizes: List[int] = field(default_factory=lambda: [64, 64])
    """Hidden widths of the policy and of the value network (a warm start takes the BC network's)."""
    activation: str = "tanh"
    """``tanh`` or ``relu`` (a warm start takes the BC network's)."""
    init_log_std: float = -0.5
    """The log standard deviation of the action noise at step 0, every component."""
    obs_std_floor: float = 1.0
    """The normaliser never divides an observation by less than this."""
    n_steps: int = 64
    """Steps per row per rollout (a rollout holds n_steps · rows agent-steps)."""
    batch_size: int = 4096
    """Agent-steps per minibatch."""
    n_epochs: int = 5
    """Passes over each rollout."""
    learning_rate: float = 3e-4
    """Adam's learning rate at step 0; it falls linearly to ``learning_rate · final_lr_fraction``."""
    final_lr_fraction: float = 0.1
    """The learning rate at the last step as a fraction of the first."""
    gamma: float = 0.99
    """Discount per control step."""
    gae_lambda: float = 0.95
    """GAE's λ."""
    clip_range: float = 0.2
    """PPO's ratio clip."""
    ent_coef: float = 0.0
    """Entropy bonus weight."""
    vf_coef: float = 0.5
    """Value loss weight."""
    max_grad_norm: float = 0.5
    """Gradient norm clip."""
    target_kl: Optional[float] = None
    """Stop a rollout's epochs early when the approximate KL exceeds this; None: never."""
    critic_warmup_steps: int = 0
    """Agent-steps at the start during which only the value network learns (the policy is frozen)."""
    checkpoint_every: int = 1_000_000
    """Agent-steps between resumable checkpoints."""
    snapshot_every: int = 500_000
    """Agent-steps between policy snapshots for learning curves (0: none)."""
    threads: int = 1
    """torch CPU threads."""

    def validate(self) -> PPOConfig:
        """Check every field; :class:`PPOConfigError` naming the first bad one."""
        if (self.task is None) == (self.family is None):
            raise PPOConfigError(f"give exactly one of task or family (got task {self.task!r}, family {self.family!r})")
        if self.task is not None:
            try:
                resolve_task_name(self.task)
            except ValueError as error:
                raise PPOConfigError(str(error)) from None
        if self.family is not None and self.family not in FAMILIES:
            raise PPOConfigError(f"unknown training family {self.family!r}; known families: {', '.join(FAMILIES)}")
        if self.family == "general":
            raise PPOConfigError("family 'general' has large-N formations of every size; PPO trains on 'small' (N 3-12)")
        for name in ("timesteps", "num_envs", "envs_per_agent_count", "resample_every", "horizon", "n_steps",
                     "batch_size", "n_epochs", "checkpoint_every", "threads"):
            value = getattr(self, name)
            if not is_integer(value) or value < 1:
                raise PPOConfigError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("seed", "critic_warmup_steps", "snapshot_every"):
            value = getattr(self, name)
            if not is_integer(value) or value < 0:
                raise PPOConfigError(f"{name} must be an integer >= 0, got {value!r}")
        for name, low, high in (("dt", 0.0, math.inf), ("effort_weight", 0.0, math.inf), ("radial_weight", 0.0, math.inf),
                                ("gap_weight", 0.0, math.inf), ("rate_weight", 0.0, math.inf), ("reward_scale", 0.0, math.inf),
                                ("init_log_std", -20.0, 5.0), ("obs_std_floor", 0.0, math.inf),
                                ("learning_rate", 0.0, math.inf), ("final_lr_fraction", 0.0, 1.0), ("gamma", 0.0, 1.0),
                                ("gae_lambda", 0.0, 1.0), ("clip_range", 0.0, math.inf), ("ent_coef", 0.0, math.inf),
                                ("vf_coef", 0.0, math.inf), ("max_grad_norm", 0.0, math.inf)):
            value = getattr(self, name)
            if not is_real_number(value) or not math.isfinite(value) or not low <= value <= high:
                raise PPOConfigError(f"{name} must be a number in [{low}, {high}], got {value!r}")
        for name in ("dt", "reward_scale", "learning_rate", "obs_std_floor", "clip_range"):
            if getattr(self, name) <= 0.0:
                raise PPOConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.target_kl is not None and (not is_real_number(self.target_kl) or not self.target_kl > 0):
            raise PPOConfigError(f"target_kl must be a number > 0 or null, got {self.target_kl!r}")
        if self.reward_transform not in ("log", "none"):
            raise PPOConfigError(f"reward_transform must be 'log' or 'none', got {self.reward_transform!r}")
        if not is_real_number(self.reward_log_floor) or not 0.0 < self.reward_log_floor < math.inf:
            raise PPOConfigError(f"reward_log_floor must be a number > 0, got {self.reward_log_floor!r}")
        if self.reward not in ("local", "team"):
            raise PPOConfigError(f"reward must be 'local' or 'team', got {self.reward!r}")
        if not isinstance(self.hidden_sizes, (list, tuple)) or not self.hidden_sizes or not all(
            is_integer(size) and size >= 1 for size in self.hidden_sizes
        ):
            raise PPOConfigError(f"hidden_sizes must be a non-empty list of integers >= 1, got {self.hidden_sizes!r}")
        self.hidden_sizes = [int(size) for size in self.hidden_sizes]
        if self.activation not in ("tanh", "relu"):
            raise PPOConfigError(f"activation must be 'tanh' or 'relu', got {self.activation!r}")
        if self.init is not None and not os.path.isfile(self.init):
            raise PPOConfigError(f"init: BC checkpoint not found: {self.init}")
        return self

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)


def load_config(path: str) -> Dict[str, Any]:
    """The fields of a JSON config file; :class:`PPOConfigError` naming the file and an unknown key."""
    return read_config_file(path, PPOConfig, PPOConfigError)


# ---------------------------------------------------------------------------- environments
def _env_overrides(config: PPOConfig) -> Dict[str, Any]:
    return {"dt": float(config.dt), "reward": config.reward, "effort_weight": float(config.effort_weight),
            "radial_weight": float(config.radial_weight), "gap_weight": float(config.gap_weight),
            "rate_weight": float(config.rate_weight)}


def _task_env(config: PPOConfig) -> Any:
    scenario = task_scenario(config.task)
    venv = FormationVecEnv(config.num_envs, scenario.env_config(config.horizon, **_env_overrides(config)))
    venv.seed(reset_seed(scenario, config.seed))
    return venv


def _make_vec_env_base() -> Any:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv

    return VecEnv


class FamilyVecEnv(_make_vec_env_base()):  # type: ignore[misc]
    """Formations of a training family as one SB3 ``VecEnv`` of a fixed number of rows.

    One slot per agent count ``N`` of the family (3..12 for ``small``), each an
    ``sb3_vec_env`` of ``envs_per_agent_count`` formations of ``N`` agents. Every
    ``resample_every`` rollouts (:meth:`request_resample`) each slot's formation is replaced by
    the next formation of that ``N`` in the family, drawn in a seeded order; the episodes
    cut by a redraw end as time-limit truncations (their value is bootstrapped), so the
    number of rows never changes. Rows are the slots' rows in order of ``N``.

    Args:
        family: the family name; config: the run's :class:`PPOConfig`.
        pool_size: formations of the family to draw from.
    """

    def __init__(self, family: str, config: PPOConfig, pool_size: int = 2_000):
        self.config = config
        pool = family_scenarios(family, pool_size, first=FAMILY_POOL_FIRST)
        self.pools: Dict[int, List[TrainingScenario]] = {}
        for scenario in pool:
            if scenario.start_spread is None:
                self.pools.setdefault(scenario.formation.num_agents, []).append(scenario)
        self.agent_counts = sorted(self.pools)
        self.rng = np.random.default_rng([7_304, int(config.seed)])
        for count in self.agent_counts:
            self.rng.shuffle(self.pools[count])
        self.draws = {count: 0 for count in self.agent_counts}
        self.resets = 0
        self.slots: List[Any] = [self._new_slot(count, FormationVecEnv) for count in self.agent_counts]
        self.rows = [slot.num_envs for slot in self.slots]
        self.layout = self.slots[0].layout
        self._resample_pending = False
        self._actions: Optional[np.ndarray] = None
        super().__init__(sum(self.rows), self.slots[0].observation_space, self.slots[0].action_space)

    def _new_slot(self, count: int, vec_env_class: Any = None) -> Any:
        if vec_env_class is None:
            from formation_marl.vec_env import FormationVecEnv as vec_env_class
        pool = self.pools[count]
        scenario = pool[self.draws[count] % len(pool)]
        self.draws[count] += 1
        slot = vec_env_class(self.config.envs_per_agent_count,
                             scenario.env_config(self.config.horizon, **_env_overrides(self.config)))
        slot.seed(reset_seed(scenario, self.config.seed, round_index=self.draws[count]))
        return slot

    def request_resample(self) -> None:
        """Redraw every slot's formation at the next step."""
        self._resample_pending = True

    def reset(self) -> np.ndarray:
        return np.concatenate([slot.reset() for slot in self.slots])

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray, List[Dict[str, Any]]]:
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        actions, self._actions = self._actions, None
        observations, rewards, dones, infos = [], [], [], []
        first = 0
        resample, self._resample_pending = self._resample_pending, False
        for index, slot in enumerate(self.slots):
            rows = self.rows[index]
            slot.step_async(actions[first:first + rows])
            obs, reward, done, info = slot.step_wait()
            if resample:
                for row in range(rows):
                    if not done[row]:
                        info[row] = {"terminal_observation": obs[row], "TimeLimit.truncated": True}
                done = np.ones(rows, dtype=bool)
                slot = self.slots[index] = self._new_slot(self.agent_counts[index])
                obs = slot.reset()
            observations.append(obs)
            rewards.append(reward)
            dones.append(done)
            infos.extend(info)
            first += rows
        return np.concatenate(observations), np.concatenate(rewards), np.concatenate(dones), infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: Any = None) -> List[Any]:
        return [getattr(self.slots[0], attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError("FamilyVecEnv rows belong to several simulators; set_attr is not supported")

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> List[Any]:
        raise AttributeError("FamilyVecEnv rows belong to several simulators; env_method is not supported")

    def env_is_wrapped(self, wrapper_class: Any, indices: Any = None) -> List[bool]:
        return [False for _ in self._get_indices(indices)]

    def seed(self, seed: Optional[int] = None) -> List[Optional[int]]:
        return [None for _ in range(self.num_envs)]

    def get_images(self) -> List[Any]:
        return [None for _ in range(self.num_envs)]


def _reward_scaler(venv: Any, config: PPOConfig) -> Any:
    from stable_baselines3.common.vec_env import VecEnvWrapper

    scale = float(config.reward_scale)
    floor_squared = float(config.reward_log_floor) ** 2
    log_transform = config.reward_transform == "log"

    class RewardTransform(VecEnvWrapper):
        """The configured reward transform and scale (not pickled with the normaliser: both
        live in the config)."""

        def reset(self) -> Any:
            return self.venv.reset()

        def step_wait(self) -> Any:
            observations, rewards, dones, infos = self.venv.step_wait()
            rewards = np.asarray(rewards, dtype=np.float64)
            if log_transform:
                rewards = -np.log1p(np.maximum(-rewards, 0.0) / floor_squared)
            return observations, (rewards * scale).astype(np.float32), dones, infos

    return RewardTransform(venv)


def _normalizer(venv: Any, config: PPOConfig) -> Any:
    from stable_baselines3.common.vec_env import VecNormalize

    # Rewards are normalised by the running return scale only while the statistics learn
    # (from scratch); a warm start freezes BC's statistics and keeps the fixed scale alone.
    return VecNormalize(_reward_scaler(venv, config), norm_obs=True, norm_reward=config.init is None,
                        clip_obs=NO_CLIP, gamma=config.gamma, epsilon=config.obs_std_floor ** 2)


def _raw_env(normalizer: Any) -> Any:
    return normalizer.venv.venv


# ---------------------------------------------------------------------------- export and warm start
def _policy_layers(policy: Any) -> List[Any]:
    import torch

    return [module for module in policy.mlp_extractor.policy_net if isinstance(module, torch.nn.Linear)] + [policy.action_net]


def export_network(policy: Any, hidden_sizes: Sequence[int], activation: str) -> Any:
    """The SB3 policy's mean network as a :func:`baselines.checkpoints.build_mlp` network (a copy)."""
    import torch

    obs_dim = policy.observation_space.shape[0]
    network = build_mlp(obs_dim, hidden_sizes, activation)
    targets = [module for module in network if isinstance(module, torch.nn.Linear)]
    sources = _policy_layers(policy)
    with torch.no_grad():
        for target, source in zip(targets, sources):
            target.weight.copy_(source.weight)
            target.bias.copy_(source.bias)
    return network


def normalizer_statistics(normalizer: Any) -> Tuple[np.ndarray, np.ndarray]:
    """``(obs_mean, obs_divisor)`` of a ``VecNormalize``: what its ``normalize_obs`` subtracts and divides by."""
    mean = np.asarray(normalizer.obs_rms.mean, dtype=np.float64)
    divisor = np.sqrt(np.asarray(normalizer.obs_rms.var, dtype=np.float64) + normalizer.epsilon)
    return mean, divisor


def export_policy(path: str, model: Any, normalizer: Any, config: PPOConfig, extra: Optional[Dict[str, Any]] = None) -> str:
    """Write the deterministic PPO policy to ``path`` in the ``.pt`` format (atomically)."""
    from formation_marl import __version__

    hidden_sizes, activation = _network_shape(config)
    mean, divisor = normalizer_statistics(normalizer)
    network = export_network(model.policy, hidden_sizes, activation)
    metadata = {"algorithm": "ppo" if config.init is None else "bc+ppo", "task": config.task, "family": config.family,
                "config": json.dumps(config.to_dict()), "package_version": __version__}
    metadata.update(extra or {})
    save_mlp_checkpoint(path, network, mean.size, hidden_sizes, activation, obs_mean=mean, obs_std=divisor, extra=metadata)
    return path


def _network_shape(config: PPOConfig) -> Tuple[List[int], str]:
    if config.init is None:
        return list(config.hidden_sizes), config.activation
    payload = read_mlp_checkpoint(config.init)
    return [int(size) for size in payload["config"]["hidden_sizes"]], str(payload["config"].get("activation", "tanh"))


def _warm_start(model: Any, normalizer: Any, config: PPOConfig) -> None:
    """Copy the BC network into the policy's mean network and fix the normaliser to BC's."""
    import torch

    payload = read_mlp_checkpoint(config.init)
    bc_config = payload["config"]
    obs_dim = model.observation_space.shape[0]
    if bc_config.get("obs_dim") != obs_dim:
        raise PPOConfigError(f"init: {config.init} expects observations of size {bc_config.get('obs_dim')}, the task has {obs_dim}")
    network = build_mlp(obs_dim, bc_config["hidden_sizes"], bc_config.get("activation", "tanh"))
    network.load_state_dict(payload["state_dict"])
    sources = [module for module in network if isinstance(module, torch.nn.Linear)]
    with torch.no_grad():
        for target, source in zip(_policy_layers(model.policy), sources):
            target.weight.copy_(source.weight)
            target.bias.copy_(source.bias)
    mean = np.zeros(obs_dim) if bc_config.get("obs_mean") is None else np.asarray(bc_config["obs_mean"], dtype=np.float64)
    std = np.ones(obs_dim) if bc_config.get("obs_std") is None else np.asarray(bc_config["obs_std"], dtype=np.float64)
    # VecNormalize divides by sqrt(var + epsilon); choose var so that the divisor is BC's.
    normalizer.epsilon = 1e-12
    normalizer.obs_rms.mean = mean.copy()
    normalizer.obs_rms.var = np.maximum(std, 1e-6) ** 2 - normalizer.epsilon
    normalizer.training = False


def _set_policy_trainable(policy: Any, trainable: bool) -> None:
    for module in (policy.mlp_extractor.policy_net, policy.action_net):
        for parameter in module.parameters():
            parameter.requires_grad_(trainable)
    policy.log_std.requires_grad_(trainable)


# ---------------------------------------------------------------------------- the run
def _linear_schedule(initial: float, final_fraction: float) -> Any:
    def schedule(progress_remaining: float) -> float:
        # The last rollout may run past ``timesteps`` (SB3 collects whole rollouts): hold the final rate.
        return initial * (final_fraction + (1.0 - final_fraction) * min(max(progress_remaining, 0.0), 1.0))

    return schedule


def _save_model(path: str, model: Any) -> str:
    """``model.save`` (atomically), marked as needing its ``VecNormalize`` statistics at test time."""
    from baselines.checkpoints import NEEDS_VECNORMALIZE_ATTRIBUTE

    setattr(model, NEEDS_VECNORMALIZE_ATTRIBUTE, True)
    return atomic_write(path, lambda temporary: model.save(temporary))


def _build_model(config: PPOConfig, normalizer: Any) -> Any:
    import torch
    from stable_baselines3 import PPO

    hidden_sizes, activation = _network_shape(config)
    rows = normalizer.num_envs
    batch_size = min(config.batch_size, config.n_steps * rows)
    policy_kwargs = {
        "net_arch": {"pi": hidden_sizes, "vf": list(config.hidden_sizes) if config.init is None else hidden_sizes},
        "activation_fn": torch.nn.Tanh if activation == "tanh" else torch.nn.ReLU,
        "log_std_init": float(config.init_log_std),
    }
    return PPO("MlpPolicy", normalizer, learning_rate=_linear_schedule(config.learning_rate, config.final_lr_fraction),
               n_steps=config.n_steps, batch_size=batch_size, n_epochs=config.n_epochs, gamma=config.gamma,
               gae_lambda=config.gae_lambda, clip_range=config.clip_range, ent_coef=config.ent_coef,
               vf_coef=config.vf_coef, max_grad_norm=config.max_grad_norm, target_kl=config.target_kl,
               policy_kwargs=policy_kwargs, seed=config.seed, device="cpu", verbose=0)


def _random_states() -> Dict[str, Any]:
    import torch

    return {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}


def _set_random_states(states: Dict[str, Any]) -> None:
    import torch

    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])


class _Run:
    """The callback state of one training run: log, snapshots, checkpoints, progress."""

    def __init__(self, config: PPOConfig, out: str, seconds: float, stop_at_step: Optional[int], progress: Any):
        self.config = config
        self.out = out
        self.seconds_before = seconds
        self.started = time.perf_counter()
        self.stop_at_step = stop_at_step
        self.progress = progress
        self.iteration = 0
        self.episode_errors: List[float] = []
        self.rewards: List[float] = []

    @property
    def seconds(self) -> float:
        return self.seconds_before + time.perf_counter() - self.started

    def next_multiple(self, step: int, every: int) -> int:
        return (step // every + 1) * every if every > 0 else sys.maxsize


def _make_callback(run: _Run) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class PPOCallback(BaseCallback):
        """Logs each rollout, saves snapshots and checkpoints at rollout boundaries, stops at ``stop_at_step``."""

        def _on_training_start(self) -> None:
            self.next_checkpoint = run.next_multiple(self.model.num_timesteps, run.config.checkpoint_every)
            self.next_snapshot = run.next_multiple(self.model.num_timesteps, run.config.snapshot_every)
            self.last_logged = self.model.num_timesteps
            if self.model.num_timesteps == 0 and run.config.snapshot_every > 0:
                self._snapshot()

        def _on_rollout_start(self) -> None:
            model = self.model
            step = model.num_timesteps
            if step > self.last_logged:
                self._log()
                self.last_logged = step
            warming = step < run.config.critic_warmup_steps
            _set_policy_trainable(model.policy, not warming)
            if isinstance(_raw_env(model.get_env()), FamilyVecEnv) and run.iteration % run.config.resample_every == 0 and run.iteration > 0:
                _raw_env(model.get_env()).request_resample()
            if step >= self.next_snapshot:
                self._snapshot()
                self.next_snapshot = run.next_multiple(step, run.config.snapshot_every)
            if step >= self.next_checkpoint:
                save_checkpoint(run.out, model, run)
                self.next_checkpoint = run.next_multiple(step, run.config.checkpoint_every)
            run.iteration += 1

        def _on_step(self) -> bool:
            # The environment's own reward, before the scale and the return normalisation.
            run.rewards.append(float(np.mean(self.model.get_env().get_original_reward())) / run.config.reward_scale)
            dones = self.locals.get("dones")
            if dones is not None and np.any(dones):
                raw = _raw_env(self.model.get_env())
                errors = getattr(raw, "last_infos", {})
                if "radial_error" in errors:
                    run.episode_errors.append(float(np.mean(np.abs(errors["radial_error"]))))
            if run.progress is not None:
                run.progress.n = min(self.model.num_timesteps, run.config.timesteps)
                if self.n_calls % 200 == 0:
                    run.progress.refresh()
            if run.stop_at_step is not None and self.model.num_timesteps >= run.stop_at_step:
                return False
            return True

        def _snapshot(self) -> None:
            model = self.model
            path = os.path.join(run.out, SNAPSHOT_FOLDER, f"step_{model.num_timesteps:010d}.pt")
            export_policy(path, model, model.get_env(), run.config,
                          {"step": int(model.num_timesteps), "train_seconds": round(run.seconds, 2)})

        def _log(self) -> None:
            model = self.model
            values = model.logger.name_to_value
            path = os.path.join(run.out, LOG_FILE)
            new = not os.path.exists(path)
            std = float(np.exp(model.policy.log_std.detach().numpy()).mean())
            with open(path, "a", newline="", encoding="utf-8") as stream:
                writer = csv.writer(stream)
                if new:
                    writer.writerow(LOG_FIELDS)
                writer.writerow([model.num_timesteps, run.iteration, f"{np.mean(run.rewards) if run.rewards else math.nan:.5g}",
                                 len(run.episode_errors),
                                 f"{np.mean(run.episode_errors) if run.episode_errors else math.nan:.5g}", f"{std:.4g}",
                                 f"{values.get('train/policy_gradient_loss', math.nan):.5g}",
                                 f"{values.get('train/value_loss', math.nan):.5g}",
                                 f"{values.get('train/approx_kl', math.nan):.5g}",
                                 f"{values.get('train/clip_fraction', math.nan):.4g}",
                                 f"{values.get('train/learning_rate', math.nan):.4g}", f"{run.seconds:.1f}"])
            run.rewards.clear()
            run.episode_errors.clear()

    return PPOCallback()


def save_checkpoint(out: str, model: Any, run: _Run) -> None:
    """Everything a resumed run needs, written into ``checkpoint/`` (each file atomically; the
    state file last, so a checkpoint without one is not used)."""
    folder = os.path.join(out, CHECKPOINT_FOLDER)
    os.makedirs(folder, exist_ok=True)
    state_path = os.path.join(folder, STATE_FILE)
    if os.path.exists(state_path):
        os.remove(state_path)
    normalizer = model.get_env()
    _save_model(os.path.join(folder, MODEL_FILE), model)
    atomic_write(os.path.join(folder, VECNORMALIZE_FILE), lambda temporary: normalizer.save(temporary))
    state = {
        "num_timesteps": int(model.num_timesteps),
        "iteration": run.iteration,
        "seconds": run.seconds,
        "last_obs": model._last_obs,
        "last_episode_starts": model._last_episode_starts,
        "raw_env": _raw_env(normalizer),
        "old_obs": getattr(normalizer, "old_obs", None),
        # VecNormalize.save leaves out the running discounted returns its reward scale follows.
        "returns": getattr(normalizer, "returns", None),
        "random": _random_states(),
    }

    def write(temporary: str) -> None:
        with open(temporary, "wb") as stream:
            pickle.dump(state, stream)

    atomic_write(state_path, write)


def _truncate_log(path: str, step: int) -> None:
    if not os.path.exists(path):
        return
    with open(path, newline="", encoding="utf-8") as stream:
        rows = list(csv.reader(stream))
    kept = ([rows[0]] + [row for row in rows[1:] if row and int(row[0]) <= step]) if rows else []
    atomic_write_text(path, "".join(",".join(row) + "\n" for row in kept))


def _drop_snapshots_after(out: str, step: int) -> None:
    folder = os.path.join(out, SNAPSHOT_FOLDER)
    if not os.path.isdir(folder):
        return
    for name in os.listdir(folder):
        if name.startswith("step_") and name.endswith(".pt") and int(name[5:-3]) > step:
            os.remove(os.path.join(folder, name))


def train_ppo(config: PPOConfig, out: str, resume: bool = False, stop_at_step: Optional[int] = None,
              show_progress: bool = True) -> str:
    """Train (or, with ``resume``, continue) a PPO run in ``out``; returns the path of ``policy.pt``.

    ``stop_at_step`` ends the run at the first rollout boundary at or after that many
    agent-steps without writing the final outputs (a stand-in for a killed run in tests).
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize
    from tqdm import tqdm

    config.validate()
    torch.set_num_threads(config.threads)
    os.makedirs(out, exist_ok=True)
    if resume:
        folder = os.path.join(out, CHECKPOINT_FOLDER)
        with open(os.path.join(folder, STATE_FILE), "rb") as stream:
            state = pickle.load(stream)  # noqa: S301 - our own run folder
        normalizer = VecNormalize.load(os.path.join(folder, VECNORMALIZE_FILE),
                                       _reward_scaler(state["raw_env"], config))
        if state["old_obs"] is not None:
            normalizer.old_obs = state["old_obs"]
        if state.get("returns") is not None:
            normalizer.returns = state["returns"]
        model = PPO.load(os.path.join(folder, MODEL_FILE), env=normalizer, device="cpu")
        model._last_obs = state["last_obs"]
        model._last_episode_starts = state["last_episode_starts"]
        model.num_timesteps = state["num_timesteps"]
        _set_random_states(state["random"])
        seconds = float(state["seconds"])
        _truncate_log(os.path.join(out, LOG_FILE), model.num_timesteps)
        _drop_snapshots_after(out, model.num_timesteps)
    else:
        atomic_write_text(os.path.join(out, CONFIG_FILE), json.dumps(config.to_dict(), indent=2) + "\n")
        raw = _task_env(config) if config.task is not None else FamilyVecEnv(config.family, config)
        normalizer = _normalizer(raw, config)
        model = _build_model(config, normalizer)
        if config.init is not None:
            _warm_start(model, normalizer, config)
        seconds = 0.0
        state = {"iteration": 0}
    remaining = config.timesteps - model.num_timesteps
    with tqdm(total=config.timesteps, initial=model.num_timesteps, desc="ppo", unit="step", unit_scale=True,
              disable=not show_progress) as bar:
        run = _Run(config, out, seconds, stop_at_step, bar)
        run.iteration = int(state["iteration"])
        if remaining > 0:
            model.learn(remaining, callback=_make_callback(run), reset_num_timesteps=not resume)
    if stop_at_step is not None and model.num_timesteps < config.timesteps:
        return os.path.join(out, TRAINING_CHECKPOINT)
    _final_log(out, model, run)
    _save_model(os.path.join(out, MODEL_FILE), model)
    atomic_write(os.path.join(out, VECNORMALIZE_FILE), lambda temporary: model.get_env().save(temporary))
    if config.snapshot_every > 0:
        export_policy(os.path.join(out, SNAPSHOT_FOLDER, f"step_{model.num_timesteps:010d}.pt"), model,
                      model.get_env(), config, {"step": int(model.num_timesteps), "train_seconds": round(run.seconds, 2)})
    return export_policy(os.path.join(out, TRAINING_CHECKPOINT), model, model.get_env(), config,
                         {"step": int(model.num_timesteps), "train_seconds": round(run.seconds, 1)})


def _final_log(out: str, model: Any, run: _Run) -> None:
    path = os.path.join(out, LOG_FILE)
    if os.path.exists(path):
        with open(path, newline="", encoding="utf-8") as stream:
            rows = list(csv.reader(stream))
        if rows and rows[-1] and rows[-1][0] == str(model.num_timesteps):
            return
    callback = _make_callback(run)
    callback.init_callback(model)
    callback._log()


# ---------------------------------------------------------------------------- command line
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="formation-marl train ppo",
        description="PPO (Stable-Baselines3) with one policy shared by every agent, on a paper task or a training family.",
    )
    parser.add_argument("--config", metavar="FILE", help="a JSON file of PPOConfig fields (flags override it)")
    parser.add_argument("--out", metavar="DIR", help="output folder (policy.pt, model.zip, vecnormalize.pkl, log.csv, ...)")
    parser.add_argument("--resume", metavar="DIR", help="continue the killed run in DIR from its last checkpoint")
    parser.add_argument("--force", action="store_true", help="overwrite an existing run in --out")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    docs = field_docs(PPOConfig)
    group = parser.add_argument_group("training configuration (train.ppo.PPOConfig)")
    for config_field in dataclasses.fields(PPOConfig):
        group.add_argument(f"--{config_field.name.replace('_', '-')}", dest=config_field.name,
                           type=flag_type(config_field, {"target_kl": float}), default=None, help=docs.get(config_field.name, ""))
    return parser


def _error(message: str) -> int:
    print(f"formation-marl train ppo: error: {message}", file=sys.stderr)
    return 2


def _existing_run(folder: str) -> bool:
    return os.path.isdir(folder) and any(
        os.path.exists(os.path.join(folder, name)) for name in RUN_FILES + (SNAPSHOT_FOLDER, CHECKPOINT_FOLDER)
    )


def _clear_run(folder: str) -> None:
    for name in RUN_FILES:
        path = os.path.join(folder, name)
        if os.path.exists(path):
            os.remove(path)
    for name in (SNAPSHOT_FOLDER, CHECKPOINT_FOLDER):
        path = os.path.join(folder, name)
        if os.path.isdir(path):
            shutil.rmtree(path)


def _check_init(path: str, config: PPOConfig) -> Optional[str]:
    try:
        payload = read_mlp_checkpoint(path)
    except PolicyLoadError as error:
        return f"init: {error}"
    if config.init is not None and (payload["config"].get("hidden_sizes") is None):
        return f"init: {path} has no hidden_sizes in its config"
    return None


def run_ppo(argv: Sequence[str]) -> int:
    """``formation-marl train ppo``; returns the exit code (0 success, 2 usage error)."""
    parser = _parser()
    args = parser.parse_args(list(argv))
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(PPOConfig) if getattr(args, f.name) is not None}
    if args.resume is not None:
        if args.config is not None or args.out is not None or overrides or args.force:
            parser.error("argument --resume: continues a run with its saved config; give no other option but --no-progress")
        folder = args.resume
        state = os.path.join(folder, CHECKPOINT_FOLDER, STATE_FILE)
        if not os.path.isfile(state) or not os.path.isfile(os.path.join(folder, CONFIG_FILE)):
            return _error(f"cannot resume: {folder} holds no {CONFIG_FILE} and {CHECKPOINT_FOLDER}/{STATE_FILE} of a PPO run")
        try:
            config = PPOConfig(**load_config(os.path.join(folder, CONFIG_FILE))).validate()
        except (PPOConfigError, TypeError) as error:
            return _error(str(error))
        path = train_ppo(config, folder, resume=True, show_progress=not args.no_progress)
        print(f"wrote {path}")
        return 0
    if args.out is None:
        parser.error("the following arguments are required: --out")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"argument --out: {args.out!r} exists and is not a folder")
    try:
        values = load_config(args.config) if args.config is not None else {}
        values.update(overrides)
        config = PPOConfig(**values).validate()
    except (PPOConfigError, TypeError) as error:
        return _error(str(error))
    if config.init is not None:
        problem = _check_init(config.init, config)
        if problem is not None:
            return _error(problem)
    if _existing_run(args.out):
        if not args.force:
            return _error(f"{args.out} already holds a training run; pass --force to overwrite it or --resume {args.out}")
        _clear_run(args.out)
    path = train_ppo(config, args.out, show_progress=not args.no_progress)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_ppo(sys.argv[1:]))
