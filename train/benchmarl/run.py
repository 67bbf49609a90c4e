"""One BenchMARL experiment of :mod:`train.benchmarl.trainer`: configs, logging, snapshots and the ``.pt`` export.

This module imports BenchMARL; :mod:`train.benchmarl.trainer` imports it only when a run starts.
"""

from __future__ import annotations

import dataclasses
import glob
import os
import shutil
import time
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import yaml
from benchmarl import algorithms
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.experiment.callback import Callback
from benchmarl.models.mlp import Mlp, MlpConfig
from torchrl.envs.utils import ExplorationType, set_exploration_type

from baselines.checkpoints import TRAINING_CHECKPOINT
from baselines.learned import TorchMLPPolicy
from baselines.networks import build_mlp
from baselines.normaliser import ObservationNormaliser
from formation_marl.torchrl import GROUP
from train.benchmarl.config import ALGORITHMS, BenchMARLConfig
from train.benchmarl.task import FormationTaskClass, make_family_task, make_task
from train.common.export import policy_metadata, write_policy
from train.common.run_logger import RunLogger
from train.common.shell import LOG_FILE, TENSORBOARD_FOLDER, ConfigError, RunFolder
from train.data.family import START_ROUNDS
from train.data.normaliser_fit import fit_expert_normaliser

__all__ = ["train_benchmarl", "build_experiment", "export_policy", "fit_normaliser", "scale_actor_output", "EXPORT_TOLERANCE"]

# The checkpoint normalises in float64 and the actor in float32: their actions differ by the
# float32 rounding of the input times the network's gain (and TorchRL's tanh clamp, 1e-6).
EXPORT_TOLERANCE = 1e-3
LOSS_COLUMNS = ("loss_objective", "loss_critic", "loss_entropy", "loss_actor", "loss_qvalue", "loss_value", "loss_alpha")
# The key of the run's own state in BenchMARL's checkpoints.
RESUME_STATE = "formation_marl"
LOG_COLUMNS = ("iteration", "charts/mean_reward", "charts/episode_reward_mean", "charts/eval_reward_mean",
               *(f"losses/{name}" for name in LOSS_COLUMNS))
ACTIVATIONS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}


# ---------------------------------------------------------------------------- configs
def _apply(target: Any, section: str, values: Dict[str, Any]) -> None:
    known = {item.name for item in dataclasses.fields(target)}
    for name, value in values.items():
        if name not in known:
            raise ConfigError(f"overrides: {section} has no field {name!r}; known: {sorted(known)}")
        setattr(target, name, value)


def _overrides(config: BenchMARLConfig) -> Dict[str, Dict[str, Any]]:
    sections: Dict[str, Dict[str, Any]] = {}
    for entry in config.overrides:
        key, _, text = entry.partition("=")
        section, _, name = key.partition(".")
        try:
            sections.setdefault(section, {})[name] = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise ConfigError(f"overrides: cannot read the value of {entry!r} as YAML: {error}") from None
    return sections


def _model_config(config: BenchMARLConfig, path: Optional[str]) -> MlpConfig:
    model = MlpConfig.get_from_yaml(path)
    model.num_cells = list(config.hidden_sizes)
    model.activation_class = ACTIVATIONS[config.activation]
    return model


def fit_normaliser(config: BenchMARLConfig, env_config: Dict[str, Any]) -> Optional[ObservationNormaliser]:
    """The normaliser of the observations along ``normaliser_episodes`` expert episodes of
    ``horizon`` steps of each training formation, from the trainer's own starts; ``None`` for
    no episodes."""
    if config.normaliser_episodes == 0:
        return None
    scenarios = config.scenarios()
    return fit_expert_normaliser(scenarios, [scenario.env_config(config.horizon, **env_config) for scenario in scenarios],
                                 config.normaliser_episodes, config.seed, START_ROUNDS["benchmarl_normaliser"],
                                 config.obs_std_floor)


def build_experiment(config: BenchMARLConfig, save_folder: str, callbacks: List[Callback],
                     restore_file: Optional[str] = None) -> Experiment:
    """The BenchMARL experiment of ``config``, logging into ``save_folder``; with ``restore_file``
    (one of its checkpoints), BenchMARL's own restore continues it from there."""
    shared = {"backend": config.backend, "reward_transform": config.reward_transform,
              "termination_reward": config.termination_reward}
    env_configs = [{"formation": scenario.formation, "target": scenario.target, "max_steps": config.horizon,
                    "initial_speed": scenario.initial_speed, **shared}
                   for scenario in config.scenarios()]
    normaliser = fit_normaliser(config, shared)
    if config.family is None:
        task = make_task(config.name, env_configs[0], normaliser)
    else:
        task = make_family_task(config.name, env_configs, normaliser)
    experiment = ExperimentConfig.get_from_yaml(config.experiment_file)
    for prefix in ("on_policy", "off_policy"):
        setattr(experiment, f"{prefix}_collected_frames_per_batch", config.frames_per_batch)
        setattr(experiment, f"{prefix}_n_envs_per_worker", config.num_envs)
    experiment.max_n_frames = config.frames
    experiment.evaluation_interval = config.evaluation_every_frames
    experiment.evaluation_episodes = config.evaluation_episodes
    if config.learning_rate is not None:
        experiment.lr = config.learning_rate
    algorithm = getattr(algorithms, ALGORITHMS[config.algorithm]).get_from_yaml(config.algorithm_file)
    model = _model_config(config, config.model_file)
    critic_model = _model_config(config, config.critic_model_file)
    overrides = _overrides(config)
    for section, target in (("experiment", experiment), ("algorithm", algorithm), ("model", model),
                            ("critic_model", critic_model)):
        _apply(target, section, overrides.get(section, {}))
    # The run folder's own files: no wandb, no video, the marl-eval JSON, BenchMARL's checkpoints
    # for the resume (the last two: the newest may be cut short by a kill).
    experiment.loggers = ["csv"]
    experiment.render = False
    experiment.evaluation = True
    experiment.create_json = True
    experiment.save_folder = save_folder
    experiment.checkpoint_interval = config.checkpoint_every_frames
    experiment.checkpoint_at_end = False
    experiment.keep_checkpoints_num = 2
    experiment.restore_file = restore_file
    if not experiment.share_policy_params:
        raise ConfigError("overrides: experiment.share_policy_params must stay true (the checkpoint is one network "
                          "shared by every agent)")
    built = Experiment(task=task, algorithm_config=algorithm, model_config=model, critic_model_config=critic_model,
                       seed=config.seed, config=experiment, callbacks=callbacks)
    if config.actor_output_gain is not None:
        scale_actor_output(built, config.actor_output_gain)
    if config.normalize_advantage:
        for loss in built.losses.values():
            loss.normalize_advantage = True
    return built


# ---------------------------------------------------------------------------- export
def _actor_network(experiment: Experiment) -> Tuple[Any, bool]:
    """The actor's ``MultiAgentMLP`` and whether its action is ``high · tanh(loc)``."""
    actor = next(module for module in experiment.policy.modules() if isinstance(module, Mlp) and not module.is_critic)
    algorithm = experiment.algorithm_config
    squashed = bool(getattr(algorithm, "use_tanh_normal", getattr(algorithm, "use_tanh_mapping", False)))
    return actor.mlp, squashed


def scale_actor_output(experiment: Experiment, gain: float) -> None:
    """Multiply the actor's output layer, weights and bias, by ``gain`` in place (its optimiser
    keeps the same tensors)."""
    network, _ = _actor_network(experiment)
    output = str(2 * len(experiment.model_config.num_cells))
    with torch.no_grad():
        for (layer, _), value in network.params.items(include_nested=True, leaves_only=True):
            if layer == output:
                value.mul_(gain)


def export_network(experiment: Experiment) -> Tuple[torch.nn.Sequential, List[int], str]:
    """The actor's deterministic action as a :func:`build_mlp` network, its widths and activation."""
    network, squashed = _actor_network(experiment)
    model = experiment.model_config
    activation = next((name for name, cls in ACTIVATIONS.items() if model.activation_class is cls), None)
    if activation is None or model.norm_class is not None or model.layer_class is not torch.nn.Linear:
        raise ConfigError("the .pt export needs an MLP of Linear layers with tanh or relu and no norm layers, got "
                          f"{model.layer_class}, {model.activation_class}, norm {model.norm_class}")
    hidden = [int(size) for size in model.num_cells]
    limit = float(experiment.action_spec[GROUP, "action"].space.high.max())
    sizes = hidden + [2] if squashed else hidden
    exported = build_mlp(network.n_agent_inputs, sizes, activation)
    state = exported.state_dict()
    output = str(2 * len(hidden))
    for (layer, name), value in network.params.items(include_nested=True, leaves_only=True):
        # The output layer holds (loc, scale) for stochastic actors: the loc rows come first.
        state[f"{layer}.{name}"] = (value[:2] if layer == output else value).detach().clone()
    if squashed:
        state[f"{2 * len(hidden) + 2}.weight"] = torch.eye(2) * limit
        state[f"{2 * len(hidden) + 2}.bias"] = torch.zeros(2)
    exported.load_state_dict(state)
    return exported, sizes, activation


def export_policy(path: str, experiment: Experiment, config: BenchMARLConfig, extra: Dict[str, Any]) -> str:
    """Write the actor's deterministic action to ``path`` as a ``.pt`` checkpoint (with the task's normaliser)."""
    network, sizes, activation = export_network(experiment)
    normaliser = experiment.task.normaliser() if isinstance(experiment.task, FormationTaskClass) else None
    metadata = policy_metadata("benchmarl", f"benchmarl-{config.algorithm}", config.name, config, **extra)
    return write_policy(path, network, network[0].in_features, sizes, activation, metadata, normaliser)


def export_difference(path: str, experiment: Experiment) -> float:
    """The largest difference between the checkpoint at ``path`` and the actor's deterministic
    action, over a short rollout of the actor on the training task's env."""
    task = experiment.task
    env = task.get_env_fun(4, True, 0, "cpu")()
    with torch.no_grad():
        rollout = env.rollout(30, policy=_normalised_policy(experiment, task), break_when_any_done=False)
        raw = rollout[GROUP, "observation"]
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            actor = _normalised_policy(experiment, task)(rollout.select((GROUP, "observation")).clone())
    checkpoint = TorchMLPPolicy(path, raw.shape[-1]).act(raw.double().numpy())
    return float(np.abs(actor[GROUP, "action"].double().numpy() - checkpoint).max())


def _normalised_policy(experiment: Experiment, task: FormationTaskClass) -> Any:
    normaliser = task.normaliser()

    def policy(tensordict: Any) -> Any:
        observation = tensordict[GROUP, "observation"]
        if normaliser is not None:
            mean = torch.as_tensor(normaliser.mean, dtype=torch.float32)
            observation = (observation - mean) / torch.as_tensor(normaliser.divisor, dtype=torch.float32)
        action = experiment.policy(tensordict.clone().set((GROUP, "observation"), observation))[GROUP, "action"]
        return tensordict.set((GROUP, "action"), action)

    return policy


# ---------------------------------------------------------------------------- the run
def _map_leaves(value: Any, kind: type, convert: Any) -> Any:
    """``value`` with every leaf of type ``kind`` in its dicts, lists and tuples replaced by ``convert(leaf)``."""
    if isinstance(value, kind):
        return convert(value)
    if isinstance(value, dict):
        return {key: _map_leaves(item, kind, convert) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_map_leaves(item, kind, convert) for item in value)
    return value


def _as_tensors(state: Any) -> Any:
    """A simulator state with its numpy arrays as tensors: BenchMARL's restore reads checkpoints
    with ``torch.load``'s default ``weights_only``, which takes tensors, not numpy arrays."""
    return _map_leaves(state, np.ndarray, lambda array: torch.from_numpy(array.copy()))


def _as_arrays(state: Any) -> Any:
    """The inverse of :func:`_as_tensors`."""
    return _map_leaves(state, torch.Tensor, lambda tensor: tensor.numpy())


def _simulator(env: Any) -> Any:
    """The simulator under a TorchRL env and its transforms."""
    while not hasattr(env, "simulator"):
        env = env.base_env
    return env.simulator


class _RunCallback(Callback):
    """Logs every iteration, snapshots the policy at every BenchMARL evaluation, and adds to
    BenchMARL's checkpoints what they leave out: the optimisers' state, the envs' simulators,
    the collector's current step, torch's generator and the training clock."""

    def __init__(self, config: BenchMARLConfig, folder: RunFolder, logger: RunLogger, num_agents: int):
        super().__init__()
        self.config, self.folder, self.logger, self.num_agents = config, folder, logger, num_agents
        self.started = time.perf_counter()
        self.seconds_before = 0.0
        self.batch_values: Dict[str, Optional[float]] = {}
        self.eval_reward: Optional[float] = None

    def __getstate__(self) -> Dict[str, Any]:
        # BenchMARL pickles its callbacks into config.pkl; the logger and the clock belong to this process.
        return {"config": self.config, "num_agents": self.num_agents}

    @property
    def seconds(self) -> float:
        return self.seconds_before + time.perf_counter() - self.started

    def on_state_dict(self, state_dict: Dict[str, Any]) -> None:
        experiment = self.experiment
        state_dict[RESUME_STATE] = {
            "seconds": self.seconds,
            "torch_generator": torch.get_rng_state(),
            "training_env": _as_tensors(_simulator(experiment.collector.env).get_state()),
            "evaluation_env": _as_tensors(_simulator(experiment.test_env).get_state()),
            # TorchRL's collector steps on from this tensordict, which its state_dict leaves out.
            "collector_step": experiment.collector._carrier.to_dict(),
            # BenchMARL's checkpoint holds the losses' parameters but not their optimisers' moments.
            "optimisers": {group: {name: optimiser.state_dict() for name, optimiser in optimisers.items()}
                           for group, optimisers in experiment.optimizers.items()},
        }

    def on_load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        saved = state_dict[RESUME_STATE]
        experiment = self.experiment
        self.seconds_before = float(saved["seconds"])
        self.started = time.perf_counter()
        torch.set_rng_state(saved["torch_generator"])
        _simulator(experiment.collector.env).set_state(_as_arrays(saved["training_env"]))
        _simulator(experiment.test_env).set_state(_as_arrays(saved["evaluation_env"]))
        experiment.collector._carrier.update(saved["collector_step"])
        for group, optimisers in experiment.optimizers.items():
            for name, optimiser in optimisers.items():
                optimiser.load_state_dict(saved["optimisers"][group][name])

    def on_batch_collected(self, batch: Any) -> None:
        reward = batch["next", GROUP, "reward"]
        done = batch["next", "done"].squeeze(-1)
        returns = batch["next", GROUP, "episode_reward"].mean(-2).squeeze(-1)[done]
        self.batch_values = {"charts/mean_reward": float(reward.mean()),
                             "charts/episode_reward_mean": float(returns.mean()) if returns.numel() else None}
        # BenchMARL calls this before the algorithm computes advantages from the batch, so
        # only the learner sees the scaled reward (BenchMARL logged the batch just before).
        if self.config.reward_scale != 1.0:
            batch.set_(("next", GROUP, "reward"), reward * self.config.reward_scale)

    def on_train_end(self, training_td: Any, group: str) -> None:
        losses = {f"losses/{name}": float(training_td[name].mean()) for name in LOSS_COLUMNS if name in training_td.keys()}
        frames = int(self.experiment.total_frames)
        self.logger.log(step=frames, agent_steps=frames * self.num_agents, wall_seconds=self.seconds,
                        iteration=int(self.experiment.n_iters_performed), **self.batch_values, **losses,
                        **{"charts/eval_reward_mean": self.eval_reward})
        self.eval_reward = None

    def on_evaluation_end(self, rollouts: List[Any]) -> None:
        rewards = [float(rollout["next", GROUP, "reward"].sum(0).mean()) for rollout in rollouts]
        self.eval_reward = float(np.mean(rewards))
        self.snapshot()

    def snapshot(self) -> str:
        frames = int(self.experiment.total_frames)
        path = self.folder.file("snapshots", f"step_{frames:010d}.pt")
        return export_policy(path, self.experiment, self.config, {"step": frames, "train_seconds": round(self.seconds, 2)})


def latest_checkpoint(folder: RunFolder) -> Optional[Tuple[str, int]]:
    """The newest BenchMARL checkpoint of the run that loads, and its frame count, or ``None``."""
    found = []
    for path in glob.glob(folder.file("benchmarl", "*", "checkpoints", "checkpoint_*.pt")):
        stem = os.path.basename(path)[len("checkpoint_"):-len(".pt")]
        if stem.isdigit():
            found.append((int(stem), path))
    for frames, path in sorted(found, reverse=True):
        try:
            # The run's own file (BenchMARL's restore unpickles it too): a kill may have cut it short.
            torch.load(path, map_location="cpu", weights_only=False)
        except Exception:  # a partial file fails in zipfile, pickle or torch
            continue
        return path, frames
    return None


def _drop_snapshots_after(folder: RunFolder, frames: int) -> None:
    for path in glob.glob(folder.file("snapshots", "step_*.pt")):
        if int(os.path.basename(path)[len("step_"):-len(".pt")]) > frames:
            os.remove(path)


def train_benchmarl(config: BenchMARLConfig, folder: RunFolder, show_progress: bool = True,
                    resume: bool = False) -> str:
    """Train ``config`` into ``folder`` (or, with ``resume``, continue it from its newest
    checkpoint); returns the path of ``policy.pt``."""
    torch.set_num_threads(config.threads)
    save_folder = folder.file("benchmarl")
    checkpoint = latest_checkpoint(folder) if resume else None
    if resume and checkpoint is None:
        print(f"no checkpoint in {folder.path} yet: starting the run again")
        folder.discard("benchmarl", "snapshots", LOG_FILE, TENSORBOARD_FOLDER)
    os.makedirs(save_folder, exist_ok=True)
    num_agents = config.scenarios()[0].formation.num_agents
    logger = RunLogger(folder, LOG_COLUMNS, resume_step=None if checkpoint is None else checkpoint[1])
    callback = _RunCallback(config, folder, logger, num_agents)
    if checkpoint is None:
        experiment = build_experiment(config, save_folder, [callback])
        callback.snapshot()
    else:
        _drop_snapshots_after(folder, checkpoint[1])
        experiment = build_experiment(config, save_folder, [callback], restore_file=checkpoint[0])
        print(f"resuming {folder.path} from frame {checkpoint[1]} of {config.frames}")
    try:
        experiment.run()
    except ValueError as error:
        if all(bool(torch.isfinite(parameter).all()) for parameter in experiment.policy.parameters()):
            raise
        snapshots = sorted(glob.glob(folder.file("snapshots", "step_*.pt")))
        raise RuntimeError(f"training diverged: the policy's parameters are not finite after "
                           f"{int(experiment.total_frames)} frames ({error}); the last finite policy is "
                           f"{snapshots[-1] if snapshots else 'none'}") from None
    finally:
        logger.close()
    frames = int(experiment.total_frames)
    extra = {"step": frames, "frames": frames, "train_seconds": round(callback.seconds, 1)}
    path = export_policy(folder.file(TRAINING_CHECKPOINT), experiment, config, extra)
    difference = export_difference(path, experiment)
    if difference > EXPORT_TOLERANCE:
        raise RuntimeError(f"the exported checkpoint does not reproduce the actor (largest difference {difference:.2e})")
    for json_path in glob.glob(str(experiment.folder_name / "*.json")):
        shutil.copyfile(json_path, folder.file("benchmarl.marl-eval.json"))
    print(f"{config.algorithm} on {config.name}: {frames} frames in {callback.seconds:.0f} s; "
          f"checkpoint vs actor: max |difference| {difference:.2e}")
    return path
