"""``formation-marl train offline``: BC, TD3+BC and IQL from a data set, one policy shared by every agent.

The data are the parameter-sharing transitions of a native data set
(:meth:`train.data.datasets.ExpertDataset.transitions`): each agent at each step is one row of
observation, **executed** action (clipped to the action box, as the environment applied it),
reward, next observation and terminal flag. A truncated episode's last step is not terminal,
so its value is bootstrapped. The expert's labels are not used: every tier is learned from
what its behaviour did (``formation-marl train bc --dataset`` regresses the labels instead).

Scaling, fixed from the data at the start and saved with the run: observations by the
shell's normaliser (:mod:`baselines.normaliser`), actions by their largest magnitude per
component (so the data's actions lie in ``[-1, 1]``), rewards by ``reward_scale`` (default
``1 / std``). The algorithms are in :mod:`train.offline.algorithms`.

A run is a :mod:`train.common.shell` run folder: the shell's ``config.json``, ``run.json``,
``log.csv`` and ``tensorboard/`` (:mod:`train.common.run_logger`: ``step`` is the gradient step,
``agent_steps`` the data set's transitions, then the means since the last row of
``losses/actor_loss``, ``losses/critic_loss``, ``losses/value_loss`` and ``charts/q_mean``
where the algorithm has them), ``policy.pt`` (the actor with the action scale folded into
its last layer, :mod:`baselines.checkpoints` format, the config and the data set's
``dataset_id``, ``quality`` and ``behaviour_score`` in ``extra``; ``formation-marl eval
--policy DIR`` scores it) and ``state.pt`` every ``checkpoint_every_minibatches`` steps (every network,
optimiser, the generator, the step and the scales), from which ``formation-marl train
--resume DIR`` continues to the same final weights as an uninterrupted run (tested).
"""

from __future__ import annotations

import copy
import time
from typing import Any, Dict, List, Optional

import numpy as np
from tqdm import tqdm

from baselines.checkpoints import TRAINING_CHECKPOINT
from baselines.normaliser import ObservationNormaliser
from train.common.export import policy_metadata, write_policy
from train.common.run_logger import RunLogger
from train.common.shell import ConfigError, RunFolder, TorchRun, Trainer, python_run_folder
from train.data.datasets import DatasetError, ExpertDataset, load_dataset
from train.offline.config import ALGORITHMS, OfflineConfig

__all__ = ["OfflineConfig", "ALGORITHMS", "train", "OFFLINE_TRAINER", "STATE_FILE", "OUTPUTS"]

STATE_FILE = "state.pt"
OUTPUTS = (TRAINING_CHECKPOINT, STATE_FILE)
LOG_COLUMNS = ("losses/actor_loss", "losses/critic_loss", "losses/value_loss", "charts/q_mean")
# Actions the data never move in one component still get a finite scale.
MIN_ACTION_SCALE = 1e-6


class _Data:
    """The transitions as torch tensors, scaled, and the scales."""

    def __init__(self, dataset: ExpertDataset, config: OfflineConfig, torch: Any):
        transitions = dataset.transitions(np.float64)
        max_acceleration = float(dataset.metadata.get("env_config", {}).get("max_acceleration", np.inf))
        actions = np.clip(transitions.actions, -max_acceleration, max_acceleration)
        self.normaliser = ObservationNormaliser.fit(transitions.observations, config.obs_std_floor)
        self.action_scale = np.maximum(np.abs(actions).max(axis=0), MIN_ACTION_SCALE)
        spread = float(transitions.rewards.std())
        self.reward_scale = config.reward_scale if config.reward_scale is not None else 1.0 / max(spread, 1e-8)

        def tensor(values: np.ndarray) -> Any:
            return torch.as_tensor(np.asarray(values, dtype=np.float32))

        self.observations = tensor(self.normaliser.apply(transitions.observations))
        self.next_observations = tensor(self.normaliser.apply(transitions.next_observations))
        self.actions = tensor(actions / self.action_scale)
        self.rewards = tensor(transitions.rewards * self.reward_scale)
        self.not_done = tensor(1.0 - transitions.terminals)
        self.size = int(self.observations.shape[0])


class _OfflineRun(TorchRun):
    """The mutable state of one run: algorithm, generator, step, clock."""

    def __init__(self, config: OfflineConfig, folder: RunFolder):
        from train.offline.algorithms import make_algorithm

        super().__init__(config, folder)
        try:
            self.dataset = load_dataset(config.dataset)
        except DatasetError as error:
            raise ConfigError(str(error)) from None
        self.data = _Data(self.dataset, config, self.torch)
        self.algorithm = make_algorithm(config, int(self.data.observations.shape[1]), self.generator)

    def batch(self) -> Any:
        from train.offline.algorithms import Batch

        data = self.data
        index = self.torch.randint(0, data.size, (self.config.batch_size,), generator=self.generator)
        return Batch(data.observations[index], data.actions[index], data.rewards[index],
                     data.next_observations[index], data.not_done[index])

    def train_until(self, logger: RunLogger, stop_at_step: Optional[int], progress: Any) -> bool:
        """Gradient steps up to ``config.steps``; ``False`` when stopped at ``stop_at_step`` first."""
        config = self.config
        started = time.perf_counter() - self.seconds
        sums: Dict[str, List[float]] = {}
        while self.step < config.steps:
            if stop_at_step is not None and self.step >= stop_at_step:
                return False
            for name, value in self.algorithm.update(self.batch(), self.step).items():
                sums.setdefault(name, []).append(value)
            self.step += 1
            self.seconds = time.perf_counter() - started
            if progress is not None:
                progress.update(1)
            if self.step % config.log_every_minibatches == 0 or self.step == config.steps:
                logger.log(step=self.step, agent_steps=self.data.size, wall_seconds=self.seconds,
                           **{name: float(np.mean(values)) for name, values in sums.items()})
                sums = {}
            if self.step % config.checkpoint_every_minibatches == 0 or self.step == config.steps:
                self.save_state()
        return True

    def save_state(self) -> None:
        algorithm = self.algorithm
        self.folder.save_torch(STATE_FILE, {
            "modules": {name: module.state_dict() for name, module in algorithm.modules.items()},
            "optimizers": {name: optimizer.state_dict() for name, optimizer in algorithm.optimizers.items()},
            "generator": self.generator.get_state(),
            "step": self.step,
            "seconds": self.seconds,
        })

    def load_state(self) -> None:
        path = self.folder.file(STATE_FILE)
        try:
            payload = self.torch.load(path, map_location="cpu", weights_only=True)
            for name, module in self.algorithm.modules.items():
                module.load_state_dict(payload["modules"][name])
            for name, optimizer in self.algorithm.optimizers.items():
                optimizer.load_state_dict(payload["optimizers"][name])
            self.generator.set_state(payload["generator"])
            self.step = int(payload["step"])
            self.seconds = float(payload["seconds"])
        except FileNotFoundError:
            raise ConfigError(f"cannot resume: {self.folder.path} holds no {STATE_FILE}") from None
        except Exception as error:  # a damaged state.pt: torch raises many types
            raise ConfigError(f"cannot resume from {path}: {type(error).__name__}: {error}") from None

    def save_policy(self) -> str:

        torch = self.torch
        # The actor predicts actions / action_scale: fold the scale into its last layer so the
        # checkpoint maps observations to actions as every .pt does.
        actor = copy.deepcopy(self.algorithm.actor)
        last = actor[-1]
        scale = torch.as_tensor(self.data.action_scale, dtype=last.weight.dtype)
        with torch.no_grad():
            last.weight.mul_(scale[:, None])
            last.bias.mul_(scale)
        metadata = self.dataset.metadata
        extra = policy_metadata(
            "offline", self.config.algorithm, str(self.config.dataset), self.config,
            dataset_id=metadata.get("dataset_id"),
            quality=self.dataset.quality,
            behaviour_score=metadata.get("behaviour_score"),
            step=self.step,
            transitions=self.data.size,
            action_scale=self.data.action_scale.tolist(),
            reward_scale=float(self.data.reward_scale),
            train_seconds=round(self.seconds, 1),
        )
        path = self.folder.file(TRAINING_CHECKPOINT)
        return write_policy(path, actor, int(self.data.observations.shape[1]), self.config.hidden_sizes,
                             self.config.activation, extra, self.data.normaliser)


def train(config: OfflineConfig, out: str, resume: bool = False, stop_at_step: Optional[int] = None,
          show_progress: bool = False) -> Optional[str]:
    """Run the validated ``config`` into the folder ``out``; returns the path of ``policy.pt``
    (``None`` when stopped at ``stop_at_step`` first, as a killed run would be)."""
    return _train(config, python_run_folder(out, OUTPUTS, "offline", config, resume), resume, show_progress, stop_at_step)


def _train(config: OfflineConfig, folder: RunFolder, resume: bool, show_progress: bool,
           stop_at_step: Optional[int] = None) -> Optional[str]:
    run = _OfflineRun(config, folder)
    if resume:
        run.load_state()
        print(f"resuming {folder.path} from step {run.step} of {config.steps}")
    columns = tuple(name for name in LOG_COLUMNS if config.algorithm != "bc" or name == "losses/actor_loss")
    columns = tuple(name for name in columns if config.algorithm == "iql" or name != "losses/value_loss")
    logger = RunLogger(folder, columns, resume_step=run.step if resume else None)
    try:
        with tqdm(total=config.steps, initial=run.step, desc=config.algorithm, unit="step",
                  disable=not show_progress) as bar:
            if not run.train_until(logger, stop_at_step, bar):
                return None
    finally:
        logger.close()
    return run.save_policy()


OFFLINE_TRAINER = Trainer(
    "offline", OfflineConfig,
    "Offline RL (td3+bc, iql) or BC on a data set's executed actions, one MLP shared by every agent.",
    _train, OUTPUTS,
)
