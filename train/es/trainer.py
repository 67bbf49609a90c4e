"""``formation-marl train es``: a correction to the law searched by evolution strategies.

The gradient-free counterpart of the residual PPO run (``formation-marl train ppo
--residual-gate-scale``): the same policy, ``a = law(o) + tanh(e(o) / residual_gate_scale) · δ(o)``
(:func:`baselines.residual.residual_action`), with the weights ``θ`` of the correction network
``δ`` searched by antithetic evolution strategies instead of a policy gradient. The output layer
starts at zero (the hidden layers at torch's seeded initialisation), so generation 0 is the law
exactly.

Each generation:

* draws ``formations_per_generation`` formations from the pool (the family's first
  ``formations``, one ring of each ``large_agent_counts`` size, ``alternating_formations``
  formations with alternating radii; never an evaluation formation) and ``episodes`` fresh
  starts of each;
* runs ``2 · population`` perturbed networks ``θ ± noise_std · ε``, ``θ`` itself and the law
  (the starting weights) side by side on the same starts
  (:func:`train.data.collect.closed_loop_outcomes` with ``repeats``);
* gives each network the evaluation's score against the paper's law (the mean over formations of
  the mean over kept starts of ``log(Z / P) / log(Z / X)``, :func:`train.data.scoring.formation_scores`)
  as its fitness: the search climbs the score itself, not a reward;
* steps ``θ`` with Adam along ``Σ (u⁺ − u⁻) ε / (2 · population · noise_std)``, ``u`` the
  centred ranks of the perturbed networks' fitnesses.

The run folder gets ``log.csv`` (per generation: the fitness of ``θ`` and its lead over the law's
on the same starts, the population's mean and best, the weights' distance from the start,
agent-steps, wall clock), ``snapshots/step_*.pt`` (named by agent-steps, generation 0 included),
``es_state.npz`` (the resumable state: weights, Adam's moments, the generation) and
``policy.pt``: with ``select_snapshot``, the snapshot that scores best on held-out formations of
the family among those no more than ``selection_max_formation_drop`` below the law on any of them
(``snapshot_selection.json``), otherwise the last generation. A generation's noise and
formations come from its own seeded stream, so a resumed run ends with the uninterrupted run's
weights.
"""

from __future__ import annotations

import io
import os
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
from tqdm.auto import tqdm

from baselines.networks import build_mlp
from baselines.normaliser import ObservationNormaliser
from baselines.residual import residual_action
from formation_marl.io import atomic_write_bytes
from train.common.export import policy_metadata, write_policy
from train.common.run_logger import RunLogger
from train.common.shell import RunFolder, Trainer, python_run_folder
from train.data.collect import FRENET_LAYOUT, closed_loop_outcomes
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
from train.es.config import EvolutionConfig

__all__ = ["EvolutionConfig", "ES_TRAINER", "train", "CorrectionNetworks", "pool_scenarios", "selection_scenarios",
           "centred_ranks", "antithetic_gradient", "generation_fitness", "EvolutionState", "STATE_FILE",
           "SELECTION_FILE"]

STATE_FILE = "es_state.npz"
SELECTION_FILE = "snapshot_selection.json"
SNAPSHOT_FOLDER = "snapshots"
TRAINING_CHECKPOINT = "policy.pt"
ADAM_BETAS = (0.9, 0.999)
ADAM_EPSILON = 1e-8


def pool_scenarios(config: EvolutionConfig) -> List[TrainingScenario]:
    """The formations the generations draw from: the family's first ``formations``, one ring of each
    ``large_agent_counts`` size, then the alternating-radii formations."""
    return correction_pool(config)


def selection_scenarios(config: EvolutionConfig) -> List[TrainingScenario]:
    """The held-out formations snapshot selection scores on (the block PPO's selection uses, which
    no trainer trains on and the evaluation never draws)."""
    return correction_selection_scenarios(config)


def centred_ranks(values: np.ndarray) -> np.ndarray:
    """Ranks of ``values`` scaled to ``[-0.5, 0.5]`` (ties broken by position): the fitness shaping
    that makes the step blind to the fitness's scale and to outliers."""
    ranks = np.empty(values.size)
    ranks[np.argsort(values, kind="stable")] = np.arange(values.size)
    return ranks / max(values.size - 1, 1) - 0.5


def antithetic_gradient(fitness_plus: np.ndarray, fitness_minus: np.ndarray, noise: np.ndarray,
                        noise_std: float) -> np.ndarray:
    """The search direction ``Σ (u⁺ − u⁻) ε / (2 · P · noise_std)`` from the fitnesses of ``θ + noise_std · ε``
    and ``θ − noise_std · ε`` (``(P,)`` each, NaN for an unscored network) and the noise ``ε`` ``(P, size)``;
    ``u`` are the centred ranks of all ``2 · P`` fitnesses. Zero when none is scored."""
    fitness = np.concatenate([fitness_plus, fitness_minus])
    if not np.isfinite(fitness).any():
        return np.zeros(noise.shape[1])
    ranks = centred_ranks(np.nan_to_num(fitness, nan=-np.inf))
    pairs = noise.shape[0]
    return (ranks[:pairs] - ranks[pairs:]) @ noise / (2 * pairs * noise_std)


class CorrectionNetworks:
    """The correction MLP (:func:`baselines.networks.build_mlp`'s layers) as one flat weight vector,
    and many such vectors run side by side in numpy.

    Args:
        obs_dim: the observation size.
        hidden_sizes, activation: the network's.
    """

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int], activation: str):
        widths = [int(obs_dim), *(int(size) for size in hidden_sizes), 2]
        # torch.nn.Linear's order: each layer's weight (out, in), then its bias.
        self.shapes: List[Tuple[int, ...]] = []
        for fan_in, fan_out in zip(widths[:-1], widths[1:]):
            self.shapes += [(fan_out, fan_in), (fan_out,)]
        self.size = int(sum(np.prod(shape) for shape in self.shapes))
        self.obs_dim, self.hidden_sizes, self.activation = int(obs_dim), list(hidden_sizes), activation

    def _layers(self, weights: np.ndarray) -> List[np.ndarray]:
        """``weights`` ``(M, size)`` as per-layer arrays ``(M, *shape)``."""
        arrays, start = [], 0
        for shape in self.shapes:
            count = int(np.prod(shape))
            arrays.append(weights[:, start:start + count].reshape(weights.shape[0], *shape))
            start += count
        return arrays

    def forward(self, weights: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Network ``m`` of ``weights`` ``(M, size)`` applied to ``inputs[m]`` ``(M, rows, obs_dim)``:
        ``(M, rows, 2)``."""
        layers = self._layers(weights)
        hidden = inputs
        for index in range(0, len(layers), 2):
            hidden = hidden @ layers[index].transpose(0, 2, 1) + layers[index + 1][:, None, :]
            if index + 2 < len(layers):
                hidden = np.tanh(hidden) if self.activation == "tanh" else np.maximum(hidden, 0.0)
        return hidden

    def initial_weights(self, seed: int) -> np.ndarray:
        """torch's initialisation of the hidden layers (seeded) and a zero output layer: the law exactly."""
        import torch

        torch.manual_seed(seed)
        network = build_mlp(self.obs_dim, self.hidden_sizes, self.activation)
        arrays = [parameter.detach().numpy().astype(np.float64).ravel() for parameter in network.parameters()]
        arrays[-2][:] = 0.0
        arrays[-1][:] = 0.0
        return np.concatenate(arrays)

    def torch_module(self, weights: np.ndarray) -> Any:
        """One weight vector ``(size,)`` as the torch network a ``.pt`` checkpoint holds."""
        import torch

        network = build_mlp(self.obs_dim, self.hidden_sizes, self.activation)
        with torch.no_grad():
            for parameter, array in zip(network.parameters(), self._layers(weights[None])):
                parameter.copy_(torch.as_tensor(array[0], dtype=parameter.dtype))
        return network


def population_learner(networks: CorrectionNetworks, weights: np.ndarray, normaliser: ObservationNormaliser,
                       config: EvolutionConfig, dt: float) -> Callable[[np.ndarray], np.ndarray]:
    """The residual policy of each of ``weights`` ``(M, size)``, network ``m`` acting on the ``m``-th
    block of rows of the observations ``(M · K, N, obs_dim)`` (the copies of
    :func:`~train.data.collect.closed_loop_outcomes` with ``repeats = M``)."""
    gains, members = config.gains(), weights.shape[0]

    def act(observations: np.ndarray) -> np.ndarray:
        inputs = normaliser.apply(observations).reshape(members, -1, observations.shape[-1])
        correction = networks.forward(weights, inputs).reshape(*observations.shape[:-1], 2)
        return residual_action(observations, FRENET_LAYOUT, gains, config.law, dt, config.residual_gate_scale,
                               correction)

    return act


class EvolutionState:
    """What a resumed run continues from: the starting and current weights, Adam's moments and the
    generations done."""

    def __init__(self, initial: np.ndarray, weights: np.ndarray, first_moment: np.ndarray, second_moment: np.ndarray,
                 generation: int, agent_steps: int, seconds: float):
        self.initial, self.weights = initial, weights
        self.first_moment, self.second_moment = first_moment, second_moment
        self.generation, self.agent_steps, self.seconds = int(generation), int(agent_steps), float(seconds)

    @classmethod
    def fresh(cls, initial: np.ndarray) -> EvolutionState:
        zeros = np.zeros_like(initial)
        return cls(initial.copy(), initial.copy(), zeros, zeros.copy(), 0, 0, 0.0)

    def save(self, folder: RunFolder) -> None:
        buffer = io.BytesIO()
        np.savez(buffer, initial=self.initial, weights=self.weights, first_moment=self.first_moment,
                 second_moment=self.second_moment, generation=self.generation, agent_steps=self.agent_steps,
                 seconds=self.seconds)
        atomic_write_bytes(folder.file(STATE_FILE), buffer.getvalue())

    @classmethod
    def load(cls, folder: RunFolder) -> EvolutionState:
        with np.load(folder.file(STATE_FILE)) as saved:
            return cls(saved["initial"], saved["weights"], saved["first_moment"], saved["second_moment"], int(saved["generation"]),
                       int(saved["agent_steps"]), float(saved["seconds"]))

    def adam_step(self, gradient: np.ndarray, learning_rate: float, weight_decay: float) -> None:
        """One Adam ascent step along ``gradient`` (the generation count is Adam's step count)."""
        beta1, beta2 = ADAM_BETAS
        self.first_moment = beta1 * self.first_moment + (1 - beta1) * gradient
        self.second_moment = beta2 * self.second_moment + (1 - beta2) * gradient ** 2
        step = self.generation + 1
        corrected = self.first_moment / (1 - beta1 ** step)
        scale = np.sqrt(self.second_moment / (1 - beta2 ** step)) + ADAM_EPSILON
        self.weights = (self.weights - weight_decay * (self.weights - self.initial)
                        + learning_rate * corrected / scale)


def generation_fitness(config: EvolutionConfig, scenarios: Sequence[TrainingScenario], weights: np.ndarray,
                       networks: CorrectionNetworks, normaliser: ObservationNormaliser,
                       generation: int) -> Tuple[np.ndarray, int]:
    """The fitness of each of ``weights`` ``(M, size)`` on ``scenarios`` from generation ``generation``'s
    starts (NaN when no start of any formation counts), and the agent-steps it took."""
    round_index = START_ROUNDS["es"] + generation
    members, episodes = weights.shape[0], config.episodes
    errors, reference, zero, agent_steps = [], [], [], 0
    for scenario in scenarios:
        arguments = (config.horizon, episodes, config.seed, round_index)
        zero.append(law_outcome((scenario, None, "expert", *arguments)).errors)
        reference.append(law_outcome((scenario, PAPER_GAINS, "expert", *arguments)).errors)
        dt = float(scenario.env_config(config.horizon).dt)
        learner = population_learner(networks, weights, normaliser, config, dt)
        outcome = closed_loop_outcomes(scenario, *arguments, learner, repeats=members)
        errors.append(outcome.errors.reshape(members, episodes))
        agent_steps += members * episodes * scenario.formation.num_agents * config.horizon
    errors_by_member = np.stack(errors, axis=1)  # (M, F, K)
    fitness = np.full(members, np.nan)
    for member in range(members):
        per_formation = formation_scores(errors_by_member[member], np.stack(reference), np.stack(zero),
                                         config.min_zero_ratio)
        if np.isfinite(per_formation).any():
            fitness[member] = float(np.nanmean(per_formation))
    return fitness, agent_steps


def _write_snapshot(folder: RunFolder, networks: CorrectionNetworks, normaliser: ObservationNormaliser,
                    config: EvolutionConfig, dt: float, state: EvolutionState) -> str:
    """``snapshots/step_AGENTSTEPS.pt`` (the name and ``step`` of every trainer's snapshots, which
    ``formation-marl curves`` reads), with the generation and the wall clock."""
    return _write_policy(folder.file(SNAPSHOT_FOLDER, f"step_{state.agent_steps:012d}.pt"), networks, state.weights,
                         normaliser, config, dt, {"step": state.agent_steps, "generation": state.generation,
                                                  "train_seconds": round(state.seconds, 1)})


def _write_policy(path: str, networks: CorrectionNetworks, weights: np.ndarray, normaliser: ObservationNormaliser,
                  config: EvolutionConfig, dt: float, extra: Dict[str, Any]) -> str:
    metadata = policy_metadata("es", "residual-es", f"family-{config.family}", config, **extra)
    residual = residual_block(config, dt)
    return write_policy(path, networks.torch_module(weights), networks.obs_dim, networks.hidden_sizes,
                        networks.activation, metadata, normaliser=normaliser, residual=residual)


def train(config: EvolutionConfig, out: str, resume: bool = False, show_progress: bool = True) -> str:
    """Run the validated ``config`` into the folder ``out`` (``resume``: continue from its
    ``es_state.npz``); returns the path of ``policy.pt``."""
    return _run(config, python_run_folder(out, OUTPUTS, "es", config, resume), resume, show_progress)


def _run(config: EvolutionConfig, folder: RunFolder, resume: bool, show_progress: bool) -> str:
    pool = pool_scenarios(config)
    dt = float(pool[0].env_config(config.horizon).dt)
    networks = CorrectionNetworks(FRENET_LAYOUT.size, config.hidden_sizes, config.activation)
    normaliser = correction_normaliser(config, pool, "es_normaliser")
    state: Optional[EvolutionState] = None
    if resume and os.path.isfile(folder.file(STATE_FILE)):
        state = EvolutionState.load(folder)
        print(f"resuming {folder.path} at generation {state.generation} of {config.generations}")
    if state is None:
        state = EvolutionState.fresh(networks.initial_weights(config.seed))
    os.makedirs(folder.file(SNAPSHOT_FOLDER), exist_ok=True)
    if state.generation == 0:
        _write_snapshot(folder, networks, normaliser, config, dt, state)
    logger = RunLogger(folder, ("charts/fitness", "charts/fitness_over_law", "charts/population_fitness_mean", "charts/population_fitness_best",
                                "charts/distance_from_start"), resume_step=state.generation if resume else None)
    started = time.time() - state.seconds
    with tqdm(total=config.generations, initial=state.generation, desc="es", unit="generation",
              disable=not show_progress) as bar:
        while state.generation < config.generations:
            rng = seed_stream("evolution", config.seed, state.generation)
            picks = rng.choice(len(pool), size=config.formations_per_generation, replace=False)
            noise = rng.standard_normal((config.population, networks.size))
            # Rows: θ, the law (the starting weights), then the perturbed pairs, all on the same starts.
            weights = np.concatenate([state.weights[None], state.initial[None],
                                      state.weights + config.noise_std * noise,
                                      state.weights - config.noise_std * noise])
            fitness, agent_steps = generation_fitness(config, [pool[index] for index in sorted(picks)], weights,
                                                      networks, normaliser, state.generation)
            current, law, perturbed = fitness[0], fitness[1], fitness[2:]
            gradient = antithetic_gradient(perturbed[:config.population], perturbed[config.population:], noise,
                                           config.noise_std)
            state.adam_step(gradient, config.learning_rate, config.weight_decay)
            state.generation += 1
            state.agent_steps += agent_steps
            state.seconds = time.time() - started
            finite = perturbed[np.isfinite(perturbed)]
            logger.log(step=state.generation, agent_steps=state.agent_steps, wall_seconds=round(state.seconds, 1),
                       **{"charts/fitness": current, "charts/fitness_over_law": current - law,
                          "charts/population_fitness_mean": float(finite.mean()) if finite.size else None,
                          "charts/population_fitness_best": float(finite.max()) if finite.size else None,
                          "charts/distance_from_start": float(np.linalg.norm(state.weights - state.initial))})
            if state.generation % config.snapshot_every_generations == 0 or state.generation == config.generations:
                _write_snapshot(folder, networks, normaliser, config, dt, state)
            if state.generation % config.checkpoint_every_generations == 0 or state.generation == config.generations:
                state.save(folder)
            bar.update(1)
            bar.set_postfix(fitness=f"{current:.3f}", over_law=f"{current - law:+.4f}")
    logger.close()
    if config.select_snapshot:
        return select_correction_snapshot(folder, config, SNAPSHOT_FOLDER, SELECTION_FILE, show_progress)
    return _write_policy(folder.file(TRAINING_CHECKPOINT), networks, state.weights, normaliser, config, dt,
                         {"step": state.agent_steps, "generation": state.generation})


OUTPUTS = (TRAINING_CHECKPOINT, STATE_FILE, SNAPSHOT_FOLDER, SELECTION_FILE)
ES_TRAINER = Trainer(
    "es", EvolutionConfig,
    "A correction to the law (the residual policy of train ppo --residual-gate-scale) searched by evolution "
    "strategies on the evaluation's score.",
    _run, OUTPUTS,
)
