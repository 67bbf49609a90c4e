"""PPO with parameter sharing: one Stable-Baselines3 policy for every agent row.

    formation-marl train ppo --task paper-1 --timesteps 8000000 --seed 0 --out runs/ppo-paper-1-s0
    formation-marl train ppo --config train/configs/paper-1-ppo.json --seed 1 --out runs/paper-1-ppo-s1
    formation-marl train ppo --family small --init runs/bc-small/policy.pt --timesteps 4000000 --seed 0 --out runs/bc-ppo
    formation-marl train --resume runs/ppo-paper-1-s0

Training runs SB3's ``PPO`` on the rows of :func:`formation_marl.sb3_vec_env` (a task), or
on :class:`FamilyVecEnv`, one ``sb3_vec_env`` per agent count of a training family of
:mod:`train.data.family` whose formations are redrawn during training (a family). Starts come
from the training seed streams of :mod:`train.data.family`, never from the evaluation suite.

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

## Outputs (``--out DIR``, a :mod:`train.common.shell` run folder)

* ``policy.pt`` — the deterministic action (the Gaussian's mean) as the MLP checkpoint of
  :mod:`baselines.checkpoints` with the normaliser's mean and divisor, so
  ``formation-marl eval --policy DIR`` scores it like any other policy;
* ``model.zip`` and ``vecnormalize.pkl`` — the SB3 model and its ``VecNormalize``
  statistics, as SB3 users save them (``formation-marl eval --policy DIR/model.zip`` loads
  the statistics beside the model);
* ``log.csv`` and ``tensorboard/`` (:mod:`train.common.run_logger`) — one row per rollout:
  ``charts/mean_reward`` (the environment's reward after the transform),
  ``charts/episodes`` (the episodes that ended in the rollout) and
  ``charts/abs_radial_error_at_episode_ends`` (their mean absolute radial error at their
  last step), ``charts/action_std``,
  ``losses/policy_loss``, ``losses/value_loss``, ``charts/approx_kl``,
  ``charts/clip_fraction``, ``charts/learning_rate``;
* ``snapshots/step_XXXXXXXXXX.pt`` — the exported policy every ``snapshot_every_agent_steps`` agent-steps,
  its step and training wall clock in ``extra`` (``formation-marl curves`` scores them on
  the suite's held-out starts, so the training clock holds training only);
* ``snapshot_selection.json`` — with ``select_snapshot``, every snapshot's score against the
  paper's law on held-out training formations (:func:`train.data.selection.write_selected_policy`), its lowest
  formation and wound fraction, and which snapshot ``policy.pt`` is (the highest score);
* ``checkpoint/`` — every ``checkpoint_every_agent_steps`` agent-steps, the resume state: SB3's model
  (weights and optimiser) and ``VecNormalize`` statistics as SB3 saves them, and
  ``state.pt`` holding the agent-step count, the rollout index, the wall clock, the rows'
  state (:meth:`train.ppo.envs.TaskVecEnv.get_state`: simulator arrays and counters), the
  normaliser's running returns and last raw observations, SB3's last observations and
  episode starts (read by :func:`sb3_rollout_state`, the one place that touches SB3's
  private attributes), with ``use_sde`` the exploration matrices of the rollout under way
  (:func:`exploration_state`), and the python, numpy and torch generators. ``formation-marl train
  --resume DIR`` continues a killed run to the weights an uninterrupted run reaches (tested).

## Warm start (``--init POLICY.pt``)

The policy's mean network is the init's network, a BC policy or another PPO run's (same
layers, same weights, and the init's normaliser kept fixed for the whole run), so the PPO
policy's deterministic action equals the init's action at step 0. Continuing a PPO policy
this way runs a second stage with other settings (a smaller reward floor, less noise, a
lower learning rate: ``ppo-small-precision.json``); the result is still PPO from scratch.
The value network starts from SB3's orthogonal initialisation and learns alone for the first
``critic_warmup_agent_steps`` agent-steps (the policy is frozen, so PPO's first updates do not
follow a random critic's advantages); the action noise starts at ``exp(init_log_std)`` in
every component and is learned afterwards.
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import sys
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecNormalize
from tqdm import tqdm

from baselines.checkpoints import NEEDS_VECNORMALIZE_ATTRIBUTE, TRAINING_CHECKPOINT, read_mlp_checkpoint
from baselines.networks import build_mlp
from baselines.normaliser import ObservationNormaliser
from train.common.config import parse_env_fields
from train.common.export import policy_metadata, write_policy
from train.common.run_logger import RunLogger, read_log
from train.common.shell import LOG_FILE, TENSORBOARD_FOLDER, ConfigError, RunFolder, Trainer, python_run_folder
from train.data.family import START_ROUNDS, TrainingScenario, snapshot_selection_scenarios
from train.data.selection import write_selected_policy
from train.ppo.config import OWNED_ENV_FIELDS, PPOConfig, residual_gains
from train.ppo.envs import FamilyVecEnv, make_normalizer, raw_env, residual_wrapper, training_vec_env, wrap_rows

__all__ = ["PPOConfig", "PPO_TRAINER", "train_ppo", "export_policy", "export_network", "normalizer_statistics",
           "sb3_rollout_state", "MODEL_FILE", "VECNORMALIZE_FILE", "OUTPUTS"]

MODEL_FILE = "model.zip"
VECNORMALIZE_FILE = "vecnormalize.pkl"
SNAPSHOT_FOLDER = "snapshots"
CHECKPOINT_FOLDER = "checkpoint"
STATE_FILE = "state.pt"
SELECTION_FILE = "snapshot_selection.json"


# ---------------------------------------------------------------------------- export and warm start
def _policy_layers(policy: Any) -> List[Any]:
    return [module for module in policy.mlp_extractor.policy_net if isinstance(module, torch.nn.Linear)] + [policy.action_net]


def export_network(policy: Any, hidden_sizes: Sequence[int], activation: str) -> Any:
    """The SB3 policy's mean network as a :func:`baselines.networks.build_mlp` network (a copy)."""
    obs_dim = policy.observation_space.shape[0]
    network = build_mlp(obs_dim, hidden_sizes, activation)
    targets = [module for module in network if isinstance(module, torch.nn.Linear)]
    sources = _policy_layers(policy)
    with torch.no_grad():
        for target, source in zip(targets, sources):
            target.weight.copy_(source.weight)
            target.bias.copy_(source.bias)
    return network


def normalizer_statistics(normalizer: Any) -> ObservationNormaliser:
    """What a ``VecNormalize``'s ``normalize_obs`` subtracts and divides by."""
    return ObservationNormaliser.from_moments(normalizer.obs_rms.mean, normalizer.obs_rms.var, math.sqrt(normalizer.epsilon))


def export_policy(path: str, model: Any, normalizer: Any, config: PPOConfig, extra: Optional[Dict[str, Any]] = None) -> str:
    """Write the deterministic PPO policy to ``path`` in the ``.pt`` format (atomically)."""
    hidden_sizes, activation = _network_shape(config)
    statistics = normalizer_statistics(normalizer)
    network = export_network(model.policy, hidden_sizes, activation)
    metadata = policy_metadata("ppo", policy_algorithm(config), config.source_name, config, **(extra or {}))
    residual = None
    if config.residual:
        residual = {"gate_scale": config.residual_gate_scale, "expert_gains": dataclasses.asdict(residual_gains(config)),
                    "law": config.law, "dt": config.dt if config.law == "predictive-expert" else None,
                    "lead": config.law_lead}
    return write_policy(path, network, statistics.mean.size, hidden_sizes, activation, metadata, statistics,
                         residual=residual)


def policy_algorithm(config: PPOConfig) -> str:
    """The exported policy's ``algorithm``: ``ppo`` from scratch, ``residual-ppo`` on a law, and for a
    warm start the init's own algorithm joined to ``+ppo`` (``bc+ppo``). A policy whose init was itself
    continued by PPO keeps its init's name (``ppo``, ``bc+ppo``): more PPO adds nothing else that went in."""
    if config.residual:
        return "residual-ppo"
    if config.init is None:
        return "ppo"
    init_algorithm = str(read_mlp_checkpoint(config.init).get("extra", {}).get("algorithm") or "bc")
    return init_algorithm if init_algorithm == "ppo" or init_algorithm.endswith("+ppo") else f"{init_algorithm}+ppo"


def _network_shape(config: PPOConfig) -> Tuple[List[int], str]:
    if config.init is None:
        return list(config.hidden_sizes), config.activation
    payload = read_mlp_checkpoint(config.init)
    return [int(size) for size in payload["config"]["hidden_sizes"]], str(payload["config"].get("activation", "tanh"))


def _warm_start(model: Any, normalizer: Any, config: PPOConfig) -> None:
    """Copy the init's network into the policy's mean network and fix the normaliser to the init's."""
    payload = read_mlp_checkpoint(config.init)
    init_config = payload["config"]
    obs_dim = model.observation_space.shape[0]
    if init_config.get("obs_dim") != obs_dim:
        raise ConfigError(f"init: {config.init} expects observations of size {init_config.get('obs_dim')}, the task has {obs_dim}")
    network = build_mlp(obs_dim, init_config["hidden_sizes"], init_config.get("activation", "tanh"))
    network.load_state_dict(payload["state_dict"])
    sources = [module for module in network if isinstance(module, torch.nn.Linear)]
    with torch.no_grad():
        for target, source in zip(_policy_layers(model.policy), sources):
            target.weight.copy_(source.weight)
            target.bias.copy_(source.bias)
    mean = np.zeros(obs_dim) if init_config.get("obs_mean") is None else np.asarray(init_config["obs_mean"], dtype=np.float64)
    std = np.ones(obs_dim) if init_config.get("obs_std") is None else np.asarray(init_config["obs_std"], dtype=np.float64)
    # VecNormalize divides by sqrt(var + epsilon); choose var so that the divisor is the init's.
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
LOG_COLUMNS = ("iteration", "charts/mean_reward", "charts/episodes", "charts/abs_radial_error_at_episode_ends",
               "charts/action_std", "losses/policy_loss", "losses/value_loss", "charts/approx_kl", "charts/clip_fraction",
               "charts/learning_rate")
# SB3's logger keys behind the log columns.
SB3_KEYS = {"losses/policy_loss": "train/policy_gradient_loss", "losses/value_loss": "train/value_loss",
            "charts/approx_kl": "train/approx_kl", "charts/clip_fraction": "train/clip_fraction",
            "charts/learning_rate": "train/learning_rate"}


def _linear_schedule(initial: float, final_fraction: float) -> Any:
    def schedule(progress_remaining: float) -> float:
        # The last rollout may run past ``timesteps`` (SB3 collects whole rollouts): hold the final rate.
        return initial * (final_fraction + (1.0 - final_fraction) * min(max(progress_remaining, 0.0), 1.0))

    return schedule


def _save_model(folder: RunFolder, relative_path: str, model: PPO) -> str:
    """``model.save`` (atomically), marked as needing its ``VecNormalize`` statistics at test time."""
    setattr(model, NEEDS_VECNORMALIZE_ATTRIBUTE, True)
    return folder.save(relative_path, lambda temporary: model.save(temporary))


def _build_model(config: PPOConfig, normalizer: VecNormalize) -> PPO:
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
               use_sde=config.use_sde, sde_sample_freq=config.sde_sample_freq, policy_kwargs=policy_kwargs,
               seed=config.seed, device="cpu", verbose=0)


def sb3_rollout_state(model: PPO) -> Dict[str, Any]:
    """SB3's rollout position, which it keeps in private attributes with no public accessor:
    the last observations and episode starts (the normaliser's last raw observations too)."""
    return {"last_obs": model._last_obs, "last_episode_starts": model._last_episode_starts,
            "old_obs": model.get_env().old_obs}


def exploration_state(model: PPO) -> Optional[Dict[str, torch.Tensor]]:
    """With gSDE, the exploration matrices of the rollout under way (SB3 draws them before the
    rollout-start callback that checkpoints, so the generator state alone would draw new ones)."""
    if not model.use_sde:
        return None
    distribution = model.policy.action_dist
    return {"matrix": distribution.exploration_mat.clone(), "matrices": distribution.exploration_matrices.clone()}


def set_exploration_state(model: PPO, state: Optional[Mapping[str, torch.Tensor]]) -> None:
    """The inverse of :func:`exploration_state`."""
    if state is not None:
        model.policy.action_dist.exploration_mat = state["matrix"].clone()
        model.policy.action_dist.exploration_matrices = state["matrices"].clone()


def set_sb3_rollout_state(model: PPO, state: Mapping[str, Any]) -> None:
    """The inverse of :func:`sb3_rollout_state`."""
    model._last_obs = state["last_obs"]
    model._last_episode_starts = state["last_episode_starts"]
    model.get_env().old_obs = state["old_obs"]


class _PPORun:
    """The callback state of one training run: logger, snapshots, checkpoints, progress."""

    def __init__(self, config: PPOConfig, folder: RunFolder, logger: RunLogger, seconds: float,
                 stop_at_step: Optional[int], progress: Any):
        self.config = config
        self.folder = folder
        self.logger = logger
        self.seconds_before = seconds
        self.started = time.perf_counter()
        self.stop_at_step = stop_at_step
        self.progress = progress
        self.iteration = 0
        self.episode_errors: List[float] = []
        self.rewards: List[float] = []
        # A resumed run's checkpointed exploration and generator state, put back at its first rollout start.
        self.resumed_exploration: Optional[Mapping[str, Any]] = None

    @property
    def seconds(self) -> float:
        return self.seconds_before + time.perf_counter() - self.started

    def snapshot(self, model: PPO) -> None:
        path = self.folder.file(SNAPSHOT_FOLDER, f"step_{model.num_timesteps:010d}.pt")
        export_policy(path, model, model.get_env(), self.config,
                      {"step": int(model.num_timesteps), "train_seconds": round(self.seconds, 2)})

    def log(self, model: PPO) -> None:
        values = model.logger.name_to_value
        self.logger.log(
            step=model.num_timesteps, agent_steps=model.num_timesteps, wall_seconds=self.seconds, iteration=self.iteration,
            **{"charts/mean_reward": float(np.mean(self.rewards)) if self.rewards else None,
               "charts/episodes": len(self.episode_errors),
               "charts/abs_radial_error_at_episode_ends": float(np.mean(self.episode_errors)) if self.episode_errors else None,
               "charts/action_std": float(np.exp(model.policy.log_std.detach().numpy()).mean())},
            **{column: values.get(key) for column, key in SB3_KEYS.items()})
        self.rewards.clear()
        self.episode_errors.clear()

    def save_checkpoint(self, model: PPO) -> None:
        """The resume state into ``checkpoint/``, replaced whole (:meth:`RunFolder.save_folder`)."""
        normalizer = model.get_env()
        state = {
            "num_timesteps": int(model.num_timesteps),
            "iteration": self.iteration,
            "seconds": self.seconds,
            "rows": raw_env(normalizer).get_state(),
            # VecNormalize.save leaves out the running discounted returns its reward scale follows.
            "returns": normalizer.returns,
            "sb3": sb3_rollout_state(model),
            "exploration": exploration_state(model),
            "random": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()},
        }

        def write(folder: str) -> None:
            setattr(model, NEEDS_VECNORMALIZE_ATTRIBUTE, True)
            model.save(os.path.join(folder, MODEL_FILE))
            normalizer.save(os.path.join(folder, VECNORMALIZE_FILE))
            torch.save(state, os.path.join(folder, STATE_FILE))

        self.folder.save_folder(CHECKPOINT_FOLDER, write)


class _PPOCallback(BaseCallback):
    """Logs each rollout, saves snapshots and checkpoints at rollout boundaries, stops at ``stop_at_step``."""

    def __init__(self, run: _PPORun):
        super().__init__()
        self.run = run

    def _on_training_start(self) -> None:
        run, step = self.run, self.model.num_timesteps
        self.next_checkpoint = _next_multiple(step, run.config.checkpoint_every_agent_steps)
        self.next_snapshot = _next_multiple(step, run.config.snapshot_every_agent_steps)
        self.last_logged = step
        if step == 0 and run.config.snapshot_every_agent_steps > 0:
            run.snapshot(self.model)

    def _on_rollout_start(self) -> None:
        run, model = self.run, self.model
        if run.resumed_exploration is not None:
            # SB3 drew this rollout's gSDE matrices from the restored generator: take the checkpoint's instead.
            set_exploration_state(model, run.resumed_exploration["exploration"])
            torch.set_rng_state(run.resumed_exploration["torch"])
            run.resumed_exploration = None
        step = model.num_timesteps
        if step > self.last_logged:
            run.log(model)
            self.last_logged = step
        _set_policy_trainable(model.policy, step >= run.config.critic_warmup_agent_steps)
        rows = raw_env(model.get_env())
        if isinstance(rows, FamilyVecEnv) and run.iteration % run.config.resample_every == 0 and run.iteration > 0:
            rows.request_resample()
        if step >= self.next_snapshot:
            run.snapshot(model)
            self.next_snapshot = _next_multiple(step, run.config.snapshot_every_agent_steps)
        if step >= self.next_checkpoint:
            run.save_checkpoint(model)
            self.next_checkpoint = _next_multiple(step, run.config.checkpoint_every_agent_steps)
        run.iteration += 1

    def _on_step(self) -> bool:
        run = self.run
        # The environment's own reward, before the scale and the return normalisation.
        run.rewards.append(float(np.mean(self.model.get_env().get_original_reward())) / run.config.reward_scale)
        run.episode_errors.extend(raw_env(self.model.get_env()).take_episode_ends())
        if run.progress is not None:
            run.progress.n = min(self.model.num_timesteps, run.config.timesteps)
            if self.n_calls % 200 == 0:
                run.progress.refresh()
        return run.stop_at_step is None or self.model.num_timesteps < run.stop_at_step


def _next_multiple(step: int, every: int) -> int:
    return (step // every + 1) * every if every > 0 else sys.maxsize


def _drop_snapshots_after(folder: RunFolder, step: int) -> None:
    snapshots = folder.file(SNAPSHOT_FOLDER)
    for name in os.listdir(snapshots) if os.path.isdir(snapshots) else []:
        if name.startswith("step_") and name.endswith(".pt") and int(name[5:-3]) > step:
            os.remove(os.path.join(snapshots, name))


def _resume(config: PPOConfig, folder: RunFolder) -> Tuple[PPO, Dict[str, Any]]:
    """The model and the resume state of the run's last complete checkpoint."""
    checkpoint = folder.latest_folder(CHECKPOINT_FOLDER, STATE_FILE)
    if checkpoint is None:
        raise ConfigError(f"cannot resume: {folder.path} holds no {CHECKPOINT_FOLDER}/{STATE_FILE} of a PPO run")
    state = torch.load(os.path.join(checkpoint, STATE_FILE), map_location="cpu", weights_only=False)
    rows = training_vec_env(config)
    rows.set_state(state["rows"])
    normalizer = VecNormalize.load(os.path.join(checkpoint, VECNORMALIZE_FILE), wrap_rows(rows, config))
    normalizer.returns = state["returns"]
    model = PPO.load(os.path.join(checkpoint, MODEL_FILE), env=normalizer, device="cpu")
    set_sb3_rollout_state(model, state["sb3"])
    residual = residual_wrapper(normalizer)
    if residual is not None:
        # The normaliser's last raw observations are the residual wrapper's (it sits below).
        residual.last_observations = state["sb3"]["old_obs"]
    model.num_timesteps = state["num_timesteps"]
    random.setstate(state["random"]["python"])
    np.random.set_state(state["random"]["numpy"])
    torch.set_rng_state(state["random"]["torch"])
    return model, state


def train_ppo(config: PPOConfig, out: str, resume: bool = False, stop_at_step: Optional[int] = None,
              show_progress: bool = True) -> Optional[str]:
    """Train (or, with ``resume``, continue) the validated ``config`` in ``out``; returns the
    path of ``policy.pt``.

    ``stop_at_step`` ends the run at the first rollout boundary at or after that many
    agent-steps without writing the final outputs (a stand-in for a killed run in tests).
    """
    return _train(config, python_run_folder(out, OUTPUTS, "ppo", config, resume), resume, show_progress, stop_at_step)


def _train(config: PPOConfig, folder: RunFolder, resume: bool, show_progress: bool,
           stop_at_step: Optional[int] = None) -> Optional[str]:
    torch.set_num_threads(config.threads)
    if resume and folder.latest_folder(CHECKPOINT_FOLDER, STATE_FILE) is None:
        print(f"no checkpoint in {folder.path} yet: starting the run again")
        folder.discard(LOG_FILE, TENSORBOARD_FOLDER, SNAPSHOT_FOLDER)
        resume = False
    if resume:
        model, state = _resume(config, folder)
        print(f"resuming {folder.path} from agent-step {model.num_timesteps} of {config.timesteps}")
        _drop_snapshots_after(folder, model.num_timesteps)
    else:
        normalizer = make_normalizer(training_vec_env(config), config)
        model = _build_model(config, normalizer)
        if config.init is not None:
            _warm_start(model, normalizer, config)
        if config.residual:
            # The correction starts at exactly zero: step 0 is the expert.
            with torch.no_grad():
                model.policy.action_net.weight.zero_()
                model.policy.action_net.bias.zero_()
        state = {"iteration": 0, "seconds": 0.0}
    # SB3's default logger makes a folder in the system's temporary folder for every run; the
    # run's own logger writes log.csv, and SB3's keeps its values in memory only.
    model.set_logger(Logger(folder=None, output_formats=[]))
    logger = RunLogger(folder, LOG_COLUMNS, resume_step=model.num_timesteps if resume else None)
    remaining = config.timesteps - model.num_timesteps
    with tqdm(total=config.timesteps, initial=model.num_timesteps, desc="ppo", unit="step", unit_scale=True,
              disable=not show_progress) as bar:
        run = _PPORun(config, folder, logger, float(state["seconds"]), stop_at_step, bar)
        run.iteration = int(state["iteration"])
        if resume and state.get("exploration") is not None:
            run.resumed_exploration = {"exploration": state["exploration"], "torch": state["random"]["torch"]}
        if remaining > 0:
            model.learn(remaining, callback=_PPOCallback(run), reset_num_timesteps=not resume)
    if stop_at_step is not None and model.num_timesteps < config.timesteps:
        return folder.file(TRAINING_CHECKPOINT)
    rows = read_log(logger.path) if os.path.exists(logger.path) else []
    if not rows or int(rows[-1]["step"]) != model.num_timesteps:
        run.log(model)
    logger.close()
    _save_model(folder, MODEL_FILE, model)
    folder.save(VECNORMALIZE_FILE, lambda temporary: model.get_env().save(temporary))
    if config.snapshot_every_agent_steps > 0:
        export_policy(folder.file(SNAPSHOT_FOLDER, f"step_{model.num_timesteps:010d}.pt"), model, model.get_env(),
                      config, {"step": int(model.num_timesteps), "train_seconds": round(run.seconds, 1)})
    if config.select_snapshot:
        return _write_selected_snapshot(config, folder, show_progress)
    # No wall clock in policy.pt (it is in log.csv): a seed gives the same file byte for byte.
    return export_policy(folder.file(TRAINING_CHECKPOINT), model, model.get_env(), config, {"step": int(model.num_timesteps)})


def selection_scenarios(config: PPOConfig) -> List[TrainingScenario]:
    """The formations :attr:`PPOConfig.select_snapshot` scores snapshots on: ``selection_formations``
    of the family and one ring of each ``selection_agent_counts`` size, from a block of formation
    indices that neither PPO's pool nor a gain fit draws from, under the run's control period and
    ``env_fields``."""
    conditions = {"dt": float(config.dt), **parse_env_fields(config.env_fields, OWNED_ENV_FIELDS)}
    return [scenario.under(conditions) for scenario in
            snapshot_selection_scenarios(config.family, config.selection_formations, config.selection_agent_counts)]


def _write_selected_snapshot(config: PPOConfig, folder: RunFolder, show_progress: bool) -> str:
    names = sorted(name for name in os.listdir(folder.file(SNAPSHOT_FOLDER)) if name.endswith(".pt"))
    return write_selected_policy(folder, names, [folder.file(SNAPSHOT_FOLDER, name) for name in names],
                                 selection_scenarios(config), config.horizon, config.selection_episodes, config.seed,
                                 START_ROUNDS["snapshot_selection"], SELECTION_FILE, show_progress)


OUTPUTS = (TRAINING_CHECKPOINT, MODEL_FILE, VECNORMALIZE_FILE, SNAPSHOT_FOLDER, CHECKPOINT_FOLDER + "*", SELECTION_FILE)
PPO_TRAINER = Trainer(
    "ppo", PPOConfig,
    "PPO (Stable-Baselines3) with one policy shared by every agent, on a paper task or a training family.",
    _train, OUTPUTS,
)
