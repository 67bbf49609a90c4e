"""Behaviour cloning and DAgger for one parameter-sharing MLP policy (torch, CPU).

Both train ``obs (obs_dim,) -> Frenet-frame acceleration (2,)`` by mean-squared error
against the teacher's clean labels, shared by every agent of every formation. The teacher
is the expert (the paper's law), or with ``teacher = "predictive-expert"`` the same law at the
state predicted half a control period ahead (:mod:`train.data.collect`); "expert" below is the
teacher.

* **BC**: the data are expert rollouts (a data set file, or collected in memory from a task
  or a training family, optionally with DART noise), trained for ``steps`` minibatches.
* **DAgger**: round 0 is BC on expert rollouts; each later round ``k`` rolls out the
  mixture that executes the expert's action with probability ``β_k = beta · beta_decay^(k-1)``
  per step and episode and the current learner's otherwise, labels every visited state with
  the expert, adds those rows to the data and trains ``steps_per_round`` more minibatches.

With ``residual_gate_scale`` the student of either is a residual on the paper's law: its action
is the law's plus the network's output times :func:`baselines.residual.correction_gate`, the
network's last layer starts at zero, and ``policy.pt`` is a residual checkpoint.

A run is a :mod:`train.common.shell` run folder. Besides the shell's ``config.json``, ``run.json``,
``log.csv`` and ``tensorboard/`` (:mod:`train.common.run_logger`: ``step`` is the minibatch step,
``agent_steps`` the expert-labelled agent-steps so far, ``losses/imitation_loss`` the mean
training loss since the last row, ``losses/validation_loss`` the loss on rows never trained
on, ``charts/learning_rate``), it holds ``policy.pt`` (the final policy,
:mod:`baselines.checkpoints` format, with the config, task or family and package version in
``extra``), ``round_K.pt`` after each DAgger round, ``data/round_K.npz`` (DAgger's
learner-dependent rows) and ``state.pt``.

Resume state (``state.pt``, every ``checkpoint_every_minibatches`` steps): the network's and the
optimiser's state, the minibatch generator's state, the step, the DAgger round, the number of
labels, the wall clock and the normaliser. Round 0's rows are collected again from their
seeds and later rounds' rows are read from ``data/``, so ``formation-marl train --resume``
continues a killed run to the same final weights as an uninterrupted one (tested).

Validation rows: expert episodes from starts (and a family's formations) never trained on;
with a data set alone, its last ``validation_episodes`` episodes, held out of training.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any, Callable, List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from baselines.checkpoints import TRAINING_CHECKPOINT
from baselines.networks import build_network
from baselines.normaliser import ObservationNormaliser
from baselines.residual import correction_gate
from formation_marl.controller import ExpertGains, expert_own_part
from formation_marl.prediction import law_action
from train.common.export import policy_metadata, write_policy
from train.common.run_logger import RunLogger
from train.common.shell import ConfigError, RunFolder, TorchRun, Trainer, python_run_folder
from train.data.collect import FRENET_LAYOUT, collect, flat_rows, teacher_actions
from train.data.datasets import load_dataset
from train.data.family import (
    FORMATION_BLOCKS,
    START_ROUNDS,
    TrainingScenario,
    alternating_radii_scenarios,
    family_scenarios,
    seed_stream,
    sized_scenarios,
    task_scenario,
)
from train.imitation.config import ImitationConfig
from train.imitation.round_selection import write_selected_round

__all__ = ["ImitationConfig", "train", "training_scenarios", "rate_jittered_rows", "sampling_weights",
           "episodes_per_formation", "BC_TRAINER", "DAGGER_TRAINER",
           "STATE_FILE", "OUTPUTS"]

STATE_FILE = "state.pt"
DATA_FOLDER = "data"
REFERENCE_GAP = 2.0 * math.pi / 12.0


# ---------------------------------------------------------------------------- data
def training_scenarios(config: ImitationConfig, count: Optional[int] = None, first: int = 0) -> List[TrainingScenario]:
    """The formations of one collection round: the task, or the family's plus the rings of ``large_agent_counts``
    and the ``alternating_formations``."""
    if config.task is not None:
        return [task_scenario(config.task)]
    scenarios = family_scenarios(config.family, config.formations if count is None else count, first, config.max_agents)
    for num_agents in config.large_agent_counts:
        scenarios.extend(sized_scenarios(num_agents, config.rings_per_agent_count, first))
    return scenarios + alternating_radii_scenarios(config.alternating_formations, first)


def episodes_per_formation(config: ImitationConfig, scenario: TrainingScenario) -> int:
    """Starts collected of ``scenario`` per round: ``near_ring_episodes`` for near-ring starts, else ``episodes``."""
    return config.near_ring_episodes if scenario.start_spread is not None else config.episodes


def collect_rows(
    config: ImitationConfig,
    scenarios: Sequence[TrainingScenario],
    round_index: int,
    learner: Optional[Callable[[np.ndarray], np.ndarray]] = None,
    beta: float = 1.0,
    noise: float = 0.0,
    progress: Any = None,
) -> Tuple[np.ndarray, np.ndarray]:
    """Expert-labelled rows ``(obs (M, obs_dim), label (M, 2))`` of one collection round."""
    observations, labels = [], []
    for scenario in scenarios:
        episodes = collect(scenario, config.horizon, episodes_per_formation(config, scenario), config.seed, noise=noise,
                           round_index=round_index, learner=learner, beta=beta, record_state=False,
                           teacher=config.law, teacher_gains=config.gains)
        rows, targets = flat_rows(episodes)
        observations.append(rows.astype(np.float32))
        labels.append(targets.astype(np.float32))
        if config.rate_jitter > 0:
            rng = seed_stream("rate_jitter", config.seed, *scenario.seed_key, round_index)
            env_config = scenario.env_config(config.horizon)
            moved, moved_labels = rate_jittered_rows(rows, config.rate_jitter, rng, env_config.max_acceleration_bound,
                                                     config.law, env_config.dt, config.gains)
            observations.append(moved.astype(np.float32))
            labels.append(moved_labels.astype(np.float32))
        if progress is not None:
            progress.update(1)
    return np.concatenate(observations), np.concatenate(labels)


def rate_jittered_rows(observations: np.ndarray, jitter: float, rng: np.random.Generator, bound: float,
                       teacher: str = "expert", dt: Optional[float] = None,
                       gains: Optional[ExpertGains] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Frenet-frame ``observations`` with Ω moved by uniform draws in ``[-jitter, jitter]``, and the
    teacher's actions there (:func:`train.data.collect.teacher_actions`; ``dt``, the control period, for the
    predictive expert; ``gains``, default the paper's), clipped to ``[-bound, bound]`` as the collection
    clips its labels."""
    moved = np.array(observations, dtype=np.float64, copy=True)
    moved[:, FRENET_LAYOUT["desired_rate"]] += rng.uniform(-jitter, jitter, size=(moved.shape[0], 1))
    return moved, np.clip(teacher_actions(moved, teacher, dt, gains), -bound, bound)


def sampling_weights(observations: np.ndarray, power: float, balance_power: float = 0.0) -> np.ndarray:
    """``max((REFERENCE_GAP / s)^power, 1) · (s / REFERENCE_GAP)^balance_power`` per row, ``s`` the mean of its
    two desired gaps (see :attr:`ImitationConfig.gap_weight_power` and :attr:`ImitationConfig.formation_balance_power`)."""
    if power == 0 and balance_power == 0:
        return np.ones(observations.shape[0])
    mean_gap = 0.5 * (observations[:, FRENET_LAYOUT["desired_gap_next"]][:, 0]
                      + observations[:, FRENET_LAYOUT["desired_gap_prev"]][:, 0]).astype(np.float64)
    # The gap weight as (REFERENCE_GAP / s)^p, rounded as ever, so that runs without a balance draw the same rows.
    return np.maximum((REFERENCE_GAP / mean_gap) ** power, 1.0) * (mean_gap / REFERENCE_GAP) ** balance_power


# ---------------------------------------------------------------------------- training
LOG_COLUMNS = ("round", "losses/imitation_loss", "losses/validation_loss", "charts/learning_rate")


class _ImitationRun(TorchRun):
    """The mutable state of one run: network, optimiser, data, generators, progress."""

    def __init__(self, config: ImitationConfig, folder: RunFolder):
        super().__init__(config, folder)
        self.network = None
        self.optimizer = None
        self.splits_parts = config.architecture == "gap-scaled" and config.own_weight > 0
        self.round = 0
        self.labels = 0
        self.normaliser: Optional[ObservationNormaliser] = None
        self.observations: Optional[Any] = None
        self.targets: Optional[Any] = None
        # A residual student's law actions and correction gates, per row (None otherwise).
        self.law_actions: Optional[Any] = None
        self.gates: Optional[Any] = None
        self.validation: Optional[Tuple[Any, Any, Any, Any]] = None
        self.weights = np.ones(0)
        self.cumulative_weights: Optional[Any] = None
        self.logger: Optional[RunLogger] = None

    # -- data
    def tensor_rows(self, observations: np.ndarray) -> Any:
        return self.torch.as_tensor(self.normaliser.apply(observations).astype(np.float32))

    def residual_parts(self, observations: np.ndarray) -> Tuple[Any, Any]:
        """A residual student's law actions ``(..., 2)`` and correction gates ``(..., 1)`` of ``observations``
        ``(..., obs_dim)`` (``None, None`` for a plain student)."""
        scale = self.config.residual_gate_scale
        if scale is None:
            return None, None
        observations = np.asarray(observations, dtype=np.float64)
        actions = law_action(observations, FRENET_LAYOUT, ExpertGains(), "expert")
        gates = correction_gate(observations, FRENET_LAYOUT, scale)[..., None]
        return (self.torch.as_tensor(actions.astype(np.float32)), self.torch.as_tensor(gates.astype(np.float32)))

    def actions(self, rows: Any, law_actions: Any, gates: Any) -> Any:
        """The student's actions on normalised ``rows``: the network's, or for a residual student the law's
        plus the gated correction."""
        output = self.network(rows)
        return output if law_actions is None else law_actions + gates * output

    def add_data(self, observations: np.ndarray, labels: np.ndarray) -> None:
        torch = self.torch
        law_actions, gates = self.residual_parts(observations)
        if law_actions is not None:
            first = self.law_actions is None
            self.law_actions = law_actions if first else torch.cat([self.law_actions, law_actions])
            self.gates = gates if first else torch.cat([self.gates, gates])
        if self.splits_parts:
            # Columns 2-3: the own part's target (see baselines.gap_scaled).
            labels = np.concatenate([labels, expert_own_part(observations, FRENET_LAYOUT, ExpertGains())], axis=-1)
        new, targets = self.tensor_rows(observations), torch.as_tensor(labels.astype(np.float32))
        first = self.observations is None
        self.observations = new if first else torch.cat([self.observations, new])
        self.targets = targets if first else torch.cat([self.targets, targets])
        config = self.config
        self.weights = np.concatenate([self.weights, sampling_weights(observations, config.gap_weight_power,
                                                                      config.formation_balance_power)])
        cumulative = np.cumsum(self.weights)
        uniform = config.gap_weight_power == 0 and config.formation_balance_power == 0
        self.cumulative_weights = None if uniform else torch.as_tensor(cumulative / cumulative[-1])

    def sample(self, batch_size: int) -> Any:
        """Row indices of one minibatch: uniform, or in proportion to the rows' sampling weights."""
        torch = self.torch
        if self.cumulative_weights is None:
            return torch.randint(0, self.observations.shape[0], (batch_size,), generator=self.generator)
        uniform = torch.rand(batch_size, generator=self.generator, dtype=torch.float64)
        return torch.searchsorted(self.cumulative_weights, uniform).clamp_(max=self.observations.shape[0] - 1)

    def build(self, obs_dim: int) -> None:
        torch = self.torch
        torch.manual_seed(self.config.seed)
        config = self.config
        self.network = build_network(obs_dim, config.hidden_sizes, config.activation, config.architecture,
                                     self.normaliser.mean, self.normaliser.divisor)
        if config.residual_gate_scale is not None:
            # The correction starts at exactly zero: before training the student is the expert.
            with torch.no_grad():
                self.network[-1].weight.zero_()
                self.network[-1].bias.zero_()
        self.optimizer = torch.optim.Adam(self.network.parameters(), lr=self.config.learning_rate)

    def learning_rate(self, step: int) -> float:
        config = self.config
        progress = min(step / max(config.total_steps, 1), 1.0)
        floor = config.final_lr_fraction
        return config.learning_rate * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress)))

    def policy(self, observations: np.ndarray) -> np.ndarray:
        """The learner as a policy ``(..., obs_dim) -> (..., 2)`` (what ``policy.pt`` will compute)."""
        with self.torch.no_grad():
            return self.actions(self.tensor_rows(observations), *self.residual_parts(observations)).numpy().astype(np.float64)

    def validation_loss(self) -> Optional[float]:
        if self.validation is None:
            return None
        torch = self.torch
        with torch.no_grad():
            rows, targets, law_actions, gates = self.validation
            return float(torch.mean((self.actions(rows, law_actions, gates) - targets[:, :2]) ** 2))

    def loss(self, actions: Any, labels: Any) -> Any:
        """The mean squared error, each row divided by ``1 + |label|² / label_scale²`` when set."""
        squared = (actions - labels) ** 2
        if self.config.label_scale is None:
            return self.torch.mean(squared)
        weights = 1.0 / (1.0 + (labels ** 2).sum(dim=-1, keepdim=True) / self.config.label_scale ** 2)
        return self.torch.mean(weights * squared)

    def train_until(self, last_step: int, stop_at_step: Optional[int], progress: Any) -> bool:
        """Minibatch steps up to ``last_step``; ``False`` when stopped at ``stop_at_step`` first."""
        config = self.config
        started = time.perf_counter() - self.seconds
        running_loss = 0.0
        while self.step < last_step:
            if stop_at_step is not None and self.step >= stop_at_step:
                return False
            for group in self.optimizer.param_groups:
                group["lr"] = self.learning_rate(self.step)
            index = self.sample(config.batch_size)
            rows, targets = self.observations[index], self.targets[index]
            if self.law_actions is None:
                loss = self.loss(self.network(rows), targets[:, :2])
            else:
                loss = self.loss(self.actions(rows, self.law_actions[index], self.gates[index]), targets[:, :2])
            if self.splits_parts:
                own = self.network.own(rows[:, self.network.own_columns])
                loss = loss + config.own_weight * self.loss(own, targets[:, 2:])
            self.optimizer.zero_grad()
            loss.backward()
            self.optimizer.step()
            self.step += 1
            running_loss += float(loss.detach())
            if progress is not None:
                progress.update(1)
            self.seconds = time.perf_counter() - started
            if self.step % config.log_every_minibatches == 0 or self.step == last_step:
                rows = self.step % config.log_every_minibatches or config.log_every_minibatches
                self.logger.log(step=self.step, agent_steps=self.labels, wall_seconds=self.seconds, round=self.round,
                                **{"losses/imitation_loss": running_loss / rows,
                                   "losses/validation_loss": self.validation_loss(),
                                   "charts/learning_rate": self.learning_rate(self.step - 1)})
                running_loss = 0.0
                if progress is not None:
                    progress.set_postfix(loss=f"{float(loss.detach()):.3g}")
            if self.step % config.checkpoint_every_minibatches == 0 or self.step == last_step:
                self.save_state()
        return True

    # -- files
    def save_state(self) -> None:
        torch = self.torch
        self.folder.save_torch(STATE_FILE, {
            "network": self.network.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "step": self.step,
            "round": self.round,
            "labels": self.labels,
            "seconds": self.seconds,
            "obs_mean": torch.as_tensor(self.normaliser.mean),
            "obs_std": torch.as_tensor(self.normaliser.divisor),
        })

    def load_state(self, obs_dim: int) -> None:
        path = self.folder.file(STATE_FILE)
        try:
            payload = self.torch.load(path, map_location="cpu", weights_only=True)
            self.normaliser = ObservationNormaliser(payload["obs_mean"].numpy(), payload["obs_std"].numpy())
            self.build(obs_dim)
            self.network.load_state_dict(payload["network"])
            self.optimizer.load_state_dict(payload["optimizer"])
            self.generator.set_state(payload["generator"])
        except FileNotFoundError:
            raise ConfigError(f"cannot resume: {self.folder.path} holds no {STATE_FILE}") from None
        except Exception as error:  # a damaged state.pt: torch raises many types
            raise ConfigError(f"cannot resume from {path}: {type(error).__name__}: {error}") from None
        self.step = int(payload["step"])
        self.round = int(payload["round"])
        self.labels = int(payload["labels"])
        self.seconds = float(payload["seconds"])

    def save_policy(self, name: str) -> str:
        config = self.config
        source = config.dataset if config.task is None and config.family is None else config.source_name
        metadata = policy_metadata(config.algorithm, config.algorithm, source, config, step=self.step,
                                   round=self.round, expert_labels=self.labels, train_seconds=round(self.seconds, 1))
        path = self.folder.file(name)
        residual = None
        if config.residual_gate_scale is not None:
            residual = {"gate_scale": config.residual_gate_scale, "expert_gains": dataclasses.asdict(ExpertGains()),
                        "law": "expert", "dt": None}
        return write_policy(path, self.network, self.observations.shape[1], config.hidden_sizes, config.activation,
                             metadata, self.normaliser, residual=residual, architecture=config.architecture)


def _round_data_path(round_index: int) -> str:
    return os.path.join(DATA_FOLDER, f"round_{round_index}.npz")


def _save_round_data(folder: RunFolder, round_index: int, observations: np.ndarray, labels: np.ndarray) -> None:
    folder.save(_round_data_path(round_index), lambda temporary: np.savez(temporary, observations=observations, labels=labels))


def _load_round_data(folder: RunFolder, round_index: int) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    path = folder.file(_round_data_path(round_index))
    if not os.path.exists(path):
        return None
    with np.load(path) as data:
        return data["observations"], data["labels"]


def _initial_rows(config: ImitationConfig, show_progress: bool) -> Tuple[Tuple[np.ndarray, np.ndarray], Optional[Tuple[np.ndarray, np.ndarray]]]:
    """Round 0's training rows, and the validation rows (``None`` when there are none)."""
    if config.dataset is not None:
        episodes = load_dataset(config.dataset).episodes
        held_out = config.validation_episodes if config.task is None and config.family is None else 0
        held_out = min(held_out, len(episodes) - 1)
        training = flat_rows(episodes[: len(episodes) - held_out], np.float32)
        validation = flat_rows(episodes[len(episodes) - held_out:], np.float32) if held_out > 0 else None
    else:
        scenarios = training_scenarios(config)
        with tqdm(total=len(scenarios), desc="collect", unit="formation", disable=not show_progress) as bar:
            training = collect_rows(config, scenarios, START_ROUNDS["dagger"], noise=config.noise, progress=bar)
        validation = None
    if config.task is not None:
        validation_scenarios = [task_scenario(config.task)]
    elif config.family is not None:
        # Formations after the training ones: the same family, never trained on in round 0.
        first = config.formations + FORMATION_BLOCKS["validation_offset"]
        validation_scenarios = family_scenarios(config.family, 8, first=first, max_agents=config.max_agents)
    else:
        return training, validation
    small = dataclasses.replace(config, episodes=2, near_ring_episodes=1)
    return training, collect_rows(small, validation_scenarios, START_ROUNDS["validation"])


def train(config: ImitationConfig, out: str, resume: bool = False, stop_at_step: Optional[int] = None,
          show_progress: bool = True) -> Optional[str]:
    """Run the validated ``config`` into the folder ``out``; returns the path of ``policy.pt``.

    Args:
        resume: continue from ``out/state.pt`` (the config is the saved one).
        stop_at_step: stop after this many minibatch steps without writing the final policy,
            as a killed run would (its last ``state.pt`` is what ``resume`` continues from).
        show_progress: tqdm progress bars.
    """
    return _train(config, python_run_folder(out, OUTPUTS, config.algorithm, config, resume), resume, show_progress, stop_at_step)


def _train(config: ImitationConfig, folder: RunFolder, resume: bool, show_progress: bool,
           stop_at_step: Optional[int] = None) -> Optional[str]:
    run = _ImitationRun(config, folder)
    # Round 0 is collected again on resume (seeded, so the same rows); only the learner-dependent
    # DAgger rounds are kept in data/.
    (observations, labels), validation = _initial_rows(config, show_progress)
    obs_dim = observations.shape[1]
    if resume:
        run.load_state(obs_dim)
        print(f"resuming {folder.path} from step {run.step} of {config.total_steps} (round {run.round})")
    else:
        run.normaliser = ObservationNormaliser.fit(observations, config.obs_std_floor)
        run.build(obs_dim)
        run.labels = int(observations.shape[0])
    run.add_data(observations, labels)
    if validation is not None:
        run.validation = (run.tensor_rows(validation[0]), run.torch.as_tensor(validation[1]), *run.residual_parts(validation[0]))
    columns = LOG_COLUMNS if validation is not None else tuple(c for c in LOG_COLUMNS if c != "losses/validation_loss")
    run.logger = RunLogger(folder, columns, resume_step=run.step if resume else None)
    if config.algorithm == "dagger":
        for round_index in range(1, run.round + 1):
            data = _load_round_data(folder, round_index)
            if data is not None:
                run.add_data(*data)
    with tqdm(total=config.total_steps, initial=run.step, desc=config.algorithm, unit="step",
              disable=not show_progress) as bar:
        if not run.train_until(config.steps, stop_at_step, bar):
            return None
        if config.algorithm == "dagger":
            run.save_policy("round_0.pt")
            count = config.round_formations or config.formations
            for round_index in range(1, config.rounds + 1):
                if run.round < round_index:
                    beta = config.beta * config.beta_decay ** (round_index - 1)
                    scenarios = training_scenarios(config, count, first=FORMATION_BLOCKS["training"])
                    new_observations, new_labels = collect_rows(config, scenarios, START_ROUNDS["dagger"] + round_index,
                                                                learner=run.policy, beta=beta)
                    _save_round_data(folder, round_index, new_observations, new_labels)
                    run.add_data(new_observations, new_labels)
                    run.round = round_index
                    run.labels += int(new_observations.shape[0])
                    run.save_state()
                if not run.train_until(config.steps + round_index * config.steps_per_round, stop_at_step, bar):
                    return None
                run.save_policy(f"round_{round_index}.pt")
    run.logger.close()
    if config.algorithm == "dagger" and config.select_round:
        return write_selected_round(config, folder)
    return run.save_policy(TRAINING_CHECKPOINT)


OUTPUTS = (TRAINING_CHECKPOINT, STATE_FILE, DATA_FOLDER, "round_*.pt", "round_selection.json")
_DESCRIPTION = "Imitation learning of the limit-cycle expert (one MLP shared by every agent): "
BC_TRAINER = Trainer("bc", ImitationConfig, _DESCRIPTION + "behaviour cloning.", _train, OUTPUTS, {"algorithm": "bc"})
DAGGER_TRAINER = Trainer("dagger", ImitationConfig, _DESCRIPTION + "DAgger.", _train, OUTPUTS, {"algorithm": "dagger"})
