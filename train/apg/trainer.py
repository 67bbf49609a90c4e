"""``formation-marl train apg``: a correction to the law trained by the analytic policy gradient.

The policy is the residual of ``formation-marl train es`` and ``train ppo --residual-gate-scale``,
``a = law(o) + tanh(e(o) / residual_gate_scale) · δ(o)`` (:func:`baselines.residual.residual_action`),
with the output layer of ``δ`` at zero so that iteration 0 is the law exactly. Where evolution
strategies estimate the gradient of the score from perturbed copies and PPO from sampled actions,
this learner differentiates the score through a model of the episode: the simulator's own
dynamics, observations and formation error run in torch (:mod:`train.apg.rollout`), as the
analytic policy gradient of differentiable-simulation RL does. No action is sampled, so the
gradient has no exploration noise; its bias is that the law's gradient is the paper's law's.

Each iteration:

* draws ``formations_per_iteration`` formations from the pool (the family's first ``formations``,
  one ring of each ``large_agent_counts`` size, ``alternating_formations`` formations with
  alternating radii; never an evaluation formation), with ``large_rings_per_iteration`` that many
  of the large rings besides, and ``episodes`` fresh starts of each;
* rolls the policy out in torch for the whole horizon and takes the gradient of the evaluation's
  score against the paper's law: per start ``log(Z / P) / log(Z / X)``, whose gradient is
  ``−∇ log P / log(Z / X)``, ``P`` the policy's time-mean formation error and ``X``, ``Z`` the
  paper's law's and the zero policy's on the same start (numpy rollouts), averaged as
  :func:`train.data.scoring.formation_scores` averages, a formation below the law on these starts
  weighing ``1 + formation_drop_weight`` times;
* clips the gradient to ``max_gradient_norm`` and takes one Adam step (none when the gradient is
  not finite, which the log's ``charts/gradient_norm`` shows).

The run folder gets ``log.csv`` (per iteration: the score of the rolled-out policy and its lead
over the law's on the same starts, the gradient's norm, the weights' distance from the start,
agent-steps, wall clock), ``snapshots/step_*.pt`` (named by agent-steps, iteration 0 included),
``apg_state.pt`` (the resumable state: the network, Adam's state, the iteration) and ``policy.pt``:
with ``select_snapshot``, the snapshot that scores best on held-out formations of the family among
those no more than ``selection_max_formation_drop`` below the law on any of them
(``snapshot_selection.json``), otherwise the last iteration. An iteration's formations and starts
come from its own seeded streams, so a resumed run ends with the uninterrupted run's weights.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import time
from typing import Any, Dict, List, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from baselines.networks import build_mlp
from baselines.normaliser import ObservationNormaliser
from formation_marl.io import atomic_write_bytes
from formation_marl.metrics import log_scores
from formation_marl.prediction import DEFAULT_LEAD
from train.apg.config import GradientConfig
from train.apg.rollout import DifferentiableEpisodes
from train.common.export import policy_metadata, write_policy
from train.common.run_logger import RunLogger
from train.common.shell import RunFolder, Trainer, python_run_folder
from train.data.collect import FRENET_LAYOUT
from train.data.correction import (
    correction_normaliser,
    correction_pool,
    correction_selection_scenarios,
    residual_block,
    select_correction_snapshot,
)
from train.data.family import (
    START_ROUNDS,
    TrainingScenario,
    seed_stream,
)
from train.data.scoring import PAPER_GAINS, formation_scores, law_outcome

__all__ = ["GradientConfig", "APG_TRAINER", "train", "pool_scenarios", "iteration_picks",
           "selection_scenarios", "initial_network",
           "TorchCorrection", "iteration_gradient", "IterationFigures", "STATE_FILE", "SELECTION_FILE"]

STATE_FILE = "apg_state.pt"
SELECTION_FILE = "snapshot_selection.json"
SNAPSHOT_FOLDER = "snapshots"
TRAINING_CHECKPOINT = "policy.pt"


def pool_scenarios(config: GradientConfig) -> List[TrainingScenario]:
    """The formations the iterations draw from: the family's first ``formations``, one ring of each
    ``large_agent_counts`` size, then the alternating-radii formations."""
    return correction_pool(config)


def iteration_picks(config: GradientConfig, rng: np.random.Generator) -> List[int]:
    """The pool indices an iteration rolls out, in pool order: ``formations_per_iteration`` of the pool
    (of the pool less its large rings when ``large_rings_per_iteration`` is set) and that many large rings."""
    if not config.large_rings_per_iteration:
        return sorted(int(index) for index in rng.choice(config.pool_size(), size=config.formations_per_iteration,
                                                         replace=False))
    first_ring, rings = config.formations, len(config.large_agent_counts)
    others = [index for index in range(config.pool_size()) if not first_ring <= index < first_ring + rings]
    picks = [others[index] for index in rng.choice(len(others), size=config.formations_per_iteration, replace=False)]
    picks += [first_ring + index for index in rng.choice(rings, size=config.large_rings_per_iteration, replace=False)]
    return sorted(int(index) for index in picks)


def selection_scenarios(config: GradientConfig) -> List[TrainingScenario]:
    """The held-out formations snapshot selection scores on (the block every trainer's selection uses),
    under the run's conditions."""
    return correction_selection_scenarios(config)


def initial_network(config: GradientConfig) -> torch.nn.Module:
    """The correction network at iteration 0, in float64: torch's seeded initialisation of the hidden
    layers and a zero output layer, so that the policy is the law exactly."""
    torch.manual_seed(config.seed)
    network = build_mlp(FRENET_LAYOUT.size, config.hidden_sizes, config.activation).double()
    output = [module for module in network.modules() if isinstance(module, torch.nn.Linear)][-1]
    with torch.no_grad():
        output.weight.zero_()
        output.bias.zero_()
    return network


class TorchCorrection:
    """The correction ``δ`` on observation tensors: the normaliser, then the network."""

    def __init__(self, network: torch.nn.Module, normaliser: ObservationNormaliser):
        self.network = network
        self.mean = torch.as_tensor(np.asarray(normaliser.mean, dtype=np.float64))
        self.divisor = torch.as_tensor(np.asarray(normaliser.divisor, dtype=np.float64))

    def __call__(self, observations: torch.Tensor) -> torch.Tensor:
        return self.network((observations - self.mean) / self.divisor)


@dataclasses.dataclass
class IterationFigures:
    """One iteration's figures on its starts: the rolled-out policy's score against the paper's law,
    the law's, and the agent-steps rolled out (NaN scores when no start counts)."""

    score: float
    law_score: float
    agent_steps: int


def iteration_gradient(config: GradientConfig, scenarios: Sequence[TrainingScenario], correction: TorchCorrection,
                       iteration: int) -> IterationFigures:
    """Roll the policy out on ``scenarios`` from iteration ``iteration``'s starts and add the gradient of
    minus its score (the mean over formations of the mean over counted starts) to the network's ``.grad``."""
    round_index = START_ROUNDS["apg"] + iteration
    gains, arguments = config.gains(), (config.horizon, config.episodes, config.seed, round_index)
    policy_scores, law_scores, losses, agent_steps = [], [], [], 0
    for scenario in scenarios:
        zero_errors = law_outcome((scenario, None, "expert", *arguments)).errors
        paper_errors = law_outcome((scenario, PAPER_GAINS, "expert", *arguments)).errors
        episodes = DifferentiableEpisodes(scenario, *arguments)
        policy_errors = episodes.rollout(correction, gains, config.law, config.residual_gate_scale,
                                         config.law_lead).errors
        counted = (zero_errors >= config.min_zero_ratio * paper_errors) & np.isfinite(
            log_scores(policy_errors.detach().numpy(), paper_errors, zero_errors))
        law_errors = law_outcome((scenario, gains, config.law, *arguments), config.law_lead).errors
        policy_score, law_score = (
            formation_scores(values[None], paper_errors[None], zero_errors[None], config.min_zero_ratio)[0]
            for values in (policy_errors.detach().numpy(), law_errors))
        if counted.any():
            # d/dθ of log(Z/P) / log(Z/X) is -d/dθ log P / log(Z/X): minus the score's gradient.
            weights = torch.as_tensor(np.where(counted, 1.0 / np.log(zero_errors / paper_errors), 0.0) / counted.sum())
            loss = (weights * torch.log(torch.where(torch.as_tensor(counted), policy_errors, 1.0))).sum()
            if config.formation_drop_weight and policy_score < law_score:
                # The shortfall law_score - score has the gradient of the loss, the score being a constant
                # minus it: the hinge adds formation_drop_weight times the formation's own gradient.
                loss = loss * (1.0 + config.formation_drop_weight)
            losses.append(loss)
        policy_scores.append(policy_score)
        law_scores.append(law_score)
        agent_steps += config.episodes * scenario.formation.num_agents * config.horizon
    if losses:
        (torch.stack(losses).sum() / len(losses)).backward()
    score, law_mean = (float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
                       for values in (np.array(policy_scores), np.array(law_scores)))
    return IterationFigures(score=score, law_score=law_mean, agent_steps=agent_steps)


class GradientState:
    """What a resumed run continues from: the network, Adam's state, the iterations done."""

    def __init__(self, network: torch.nn.Module, optimiser: torch.optim.Optimizer, initial: torch.Tensor,
                 iteration: int = 0, agent_steps: int = 0, seconds: float = 0.0):
        self.network, self.optimiser, self.initial = network, optimiser, initial
        self.iteration, self.agent_steps, self.seconds = int(iteration), int(agent_steps), float(seconds)

    def save(self, folder: RunFolder) -> None:
        buffer = io.BytesIO()
        torch.save({"network": self.network.state_dict(), "optimiser": self.optimiser.state_dict(),
                    "initial": self.initial, "iteration": self.iteration, "agent_steps": self.agent_steps,
                    "seconds": self.seconds}, buffer)
        atomic_write_bytes(folder.file(STATE_FILE), buffer.getvalue())

    def load(self, folder: RunFolder) -> None:
        saved = torch.load(folder.file(STATE_FILE), weights_only=True)
        self.network.load_state_dict(saved["network"])
        self.optimiser.load_state_dict(saved["optimiser"])
        self.initial = saved["initial"]
        self.iteration, self.agent_steps, self.seconds = int(saved["iteration"]), int(saved["agent_steps"]), float(saved["seconds"])

    def distance_from_start(self) -> float:
        weights = torch.nn.utils.parameters_to_vector(self.network.parameters()).detach()
        return float(torch.linalg.vector_norm(weights - self.initial))


def _write_policy(path: str, network: torch.nn.Module, normaliser: ObservationNormaliser, config: GradientConfig,
                  dt: float, extra: Dict[str, Any]) -> str:
    metadata = policy_metadata("apg", "residual-apg", f"family-{config.family}", config, **extra)
    residual = residual_block(config, dt)
    if config.law_lead != DEFAULT_LEAD:
        residual["lead"] = config.law_lead
    shipped = build_mlp(FRENET_LAYOUT.size, config.hidden_sizes, config.activation)
    shipped.load_state_dict({name: value.float() for name, value in network.state_dict().items()})
    return write_policy(path, shipped, FRENET_LAYOUT.size, config.hidden_sizes, config.activation, metadata,
                        normaliser=normaliser, residual=residual)


def _write_snapshot(folder: RunFolder, normaliser: ObservationNormaliser, config: GradientConfig, dt: float,
                    state: GradientState) -> str:
    """``snapshots/step_AGENTSTEPS.pt`` (the name and ``step`` of every trainer's snapshots, which
    ``formation-marl curves`` reads), with the iteration and the wall clock."""
    return _write_policy(folder.file(SNAPSHOT_FOLDER, f"step_{state.agent_steps:012d}.pt"), state.network, normaliser,
                         config, dt, {"step": state.agent_steps, "iteration": state.iteration,
                                      "train_seconds": round(state.seconds, 1)})


def train(config: GradientConfig, out: str, resume: bool = False, show_progress: bool = True) -> str:
    """Run the validated ``config`` into the folder ``out`` (``resume``: continue from its
    ``apg_state.pt``); returns the path of ``policy.pt``."""
    return _run(config, python_run_folder(out, OUTPUTS, "apg", config, resume), resume, show_progress)


def _run(config: GradientConfig, folder: RunFolder, resume: bool, show_progress: bool) -> str:
    torch.set_num_threads(config.threads)
    pool = pool_scenarios(config)
    dt = float(pool[0].env_config(config.horizon).dt)
    normaliser = correction_normaliser(config, pool, "apg_normaliser")
    network = initial_network(config)
    optimiser = torch.optim.Adam(network.parameters(), lr=config.learning_rate)
    state = GradientState(network, optimiser, torch.nn.utils.parameters_to_vector(network.parameters()).detach().clone())
    if resume and os.path.isfile(folder.file(STATE_FILE)):
        state.load(folder)
        print(f"resuming {folder.path} at iteration {state.iteration} of {config.iterations}")
    correction = TorchCorrection(network, normaliser)
    os.makedirs(folder.file(SNAPSHOT_FOLDER), exist_ok=True)
    if state.iteration == 0:
        _write_snapshot(folder, normaliser, config, dt, state)
    logger = RunLogger(folder, ("charts/score", "charts/score_over_law", "charts/gradient_norm",
                                "charts/distance_from_start"), resume_step=state.iteration if resume else None)
    started = time.time() - state.seconds
    with tqdm(total=config.iterations, initial=state.iteration, desc="apg", unit="iteration",
              disable=not show_progress) as bar:
        while state.iteration < config.iterations:
            rng = seed_stream("gradient", config.seed, state.iteration)
            optimiser.zero_grad()
            figures = iteration_gradient(config, [pool[index] for index in iteration_picks(config, rng)], correction,
                                         state.iteration)
            gradient_norm = float(torch.nn.utils.clip_grad_norm_(network.parameters(), config.max_gradient_norm))
            if math.isfinite(gradient_norm):
                optimiser.step()
            else:
                # An episode that blew up can leave a NaN in the gradient even where its error is
                # not counted; the step is skipped rather than poison Adam's moments.
                print(f"apg: iteration {state.iteration + 1}: the gradient is not finite; no step taken")
            state.iteration += 1
            state.agent_steps += figures.agent_steps
            state.seconds = time.time() - started
            logger.log(step=state.iteration, agent_steps=state.agent_steps, wall_seconds=round(state.seconds, 1),
                       **{"charts/score": figures.score, "charts/score_over_law": figures.score - figures.law_score,
                          "charts/gradient_norm": gradient_norm, "charts/distance_from_start": state.distance_from_start()})
            if state.iteration % config.snapshot_every_iterations == 0 or state.iteration == config.iterations:
                _write_snapshot(folder, normaliser, config, dt, state)
            if state.iteration % config.checkpoint_every_iterations == 0 or state.iteration == config.iterations:
                state.save(folder)
            bar.update(1)
            bar.set_postfix(score=f"{figures.score:.3f}", over_law=f"{figures.score - figures.law_score:+.4f}")
    logger.close()
    if config.select_snapshot:
        return select_correction_snapshot(folder, config, SNAPSHOT_FOLDER, SELECTION_FILE, show_progress)
    return _write_policy(folder.file(TRAINING_CHECKPOINT), network, normaliser, config, dt,
                         {"step": state.agent_steps, "iteration": state.iteration})


OUTPUTS = (TRAINING_CHECKPOINT, STATE_FILE, SNAPSHOT_FOLDER, SELECTION_FILE)
APG_TRAINER = Trainer(
    "apg", GradientConfig,
    "A correction to the law (the residual policy of train es) trained by the analytic policy gradient: the "
    "evaluation's score differentiated through the simulator's dynamics in torch.",
    _run, OUTPUTS,
)
