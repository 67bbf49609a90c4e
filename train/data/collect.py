"""Expert-labelled rollouts on the batched simulator: the data of BC data sets and DAgger rounds.

One call runs the ``B`` episodes of one :class:`~train.data.family.TrainingScenario` together.
At every step the teacher labels the observation the agents actually saw; what the
environment executes is the teacher's action (optionally plus Gaussian noise, DART), or
for DAgger a β-mixture of the teacher and the learner, or another behaviour policy (the
quality tiers of :mod:`train.data.tiers`). Labels are always the teacher's clean action, so
noise, the learner and the behaviour change which states are visited, never the targets.

The teacher (:data:`TEACHERS`) is the paper's law (``expert``, the default and what data
sets hold) or the same law evaluated at the state predicted half a control period ahead
(``predictive-expert``, :func:`formation_marl.prediction.predictive_expert_action`), the
sampled-data version that makes up for the zero-order hold.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from baselines import LimitCycleExpert
from formation_marl import FormationSimulator
from formation_marl.controller import ExpertGains
from formation_marl.metrics import formation_error, formation_errors, winding_number
from formation_marl.observation import ObservationLayout
from formation_marl.prediction import EXPERT_LAWS, law_action
from formation_marl.validation import is_integer
from train.data.family import TrainingScenario, reset_seed, scenario_starts, seed_stream

__all__ = ["Episode", "Behaviour", "TEACHERS", "FRENET_LAYOUT", "teacher_actions", "flat_rows", "collect", "zero_behaviour",
           "episode_return", "closed_loop_errors", "closed_loop_outcomes", "ClosedLoopOutcome",
           "scenario_simulator", "reset_to_starts"]

TEACHERS = EXPERT_LAWS
FRENET_LAYOUT = ObservationLayout.for_action_frame("frenet")

Learner = Callable[[np.ndarray], np.ndarray]
# behaviour(observations (B, N, obs_dim), expert actions (B, N, 2), rng) -> executed actions (B, N, 2)
Behaviour = Callable[[np.ndarray, np.ndarray, np.random.Generator], np.ndarray]


def zero_behaviour(observations: np.ndarray, expert_actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The zero policy as a :data:`Behaviour`: no acceleration."""
    return np.zeros_like(expert_actions)


@dataclass
class Episode:
    """One recorded episode of ``T`` steps and ``N`` agents: what data sets store and DAgger trains on.

    Attributes:
        observations: ``(T + 1, N, obs_dim)``, the start included.
        actions: ``(T, N, 2)``, the clean (clipped) expert action at each observation: the label.
        executed_actions: ``(T, N, 2)``, what was sent to the environment.
        rewards: ``(T, N)``.
        terminations, truncations: ``(T, N)``, the environment's flags after each step.
        state: ``(T + 1, 6N + 3)``, the centralised state (see ``FormationSimulator.global_state``),
            or ``(T + 1, 0)`` when not recorded.
        scenario: the scenario's plain description (:meth:`TrainingScenario.describe`).
        behaviour: which behaviour policy executed the actions, as plain values (``{}`` for
            the expert; see :mod:`train.data.tiers`).
    """

    observations: np.ndarray
    actions: np.ndarray
    executed_actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    state: np.ndarray
    scenario: Dict[str, Any] = field(default_factory=dict)
    behaviour: Dict[str, Any] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.actions.shape[1])


def _check_teacher(teacher: str) -> None:
    if teacher not in TEACHERS:
        raise ValueError(f"teacher must be one of {list(TEACHERS)}, got {teacher!r}")


def teacher_actions(observations: np.ndarray, teacher: str, dt: Optional[float],
                    gains: Optional[ExpertGains] = None) -> np.ndarray:
    """The teacher's Frenet-frame actions ``(..., 2)`` at Frenet-frame ``observations``, unclipped:
    the law the collection's :class:`~baselines.LimitCycleExpert` computes for a control period ``dt``
    (needed by the predictive expert only) with ``gains`` (default: the paper's)."""
    _check_teacher(teacher)
    return law_action(observations, FRENET_LAYOUT, ExpertGains() if gains is None else gains, teacher, dt)


def flat_rows(episodes: Sequence[Episode], dtype: Any = np.float64) -> Tuple[np.ndarray, np.ndarray]:
    """The parameter-sharing view: ``(obs (M, obs_dim), label (M, 2))``, one row per agent and
    step (the observation each label was computed from)."""
    if not episodes:
        return np.empty((0, 0), dtype=dtype), np.empty((0, 2), dtype=dtype)
    observations = np.concatenate([e.observations[:-1].reshape(-1, e.observations.shape[-1]) for e in episodes])
    actions = np.concatenate([e.actions.reshape(-1, 2) for e in episodes])
    return observations.astype(dtype, copy=False), actions.astype(dtype, copy=False)


def scenario_simulator(scenario: TrainingScenario, horizon: int, episodes: int, **overrides: Any) -> FormationSimulator:
    """``episodes`` copies of ``scenario`` in one simulator without autoreset (``overrides``: other ``EnvConfig`` fields)."""
    return FormationSimulator(int(episodes), scenario.env_config(horizon, **overrides), autoreset=False)


def reset_to_starts(simulator: FormationSimulator, scenario: TrainingScenario, seed: int, round_index: int,
                    repeats: int = 1) -> np.ndarray:
    """Reset ``simulator`` to the starts of ``scenario`` for ``seed`` and ``round_index`` (``repeats``
    copies of them, see :func:`closed_loop_outcomes`); returns the first observations."""
    episodes = simulator.num_envs // repeats
    starts = scenario_starts(scenario, simulator.config, seed, episodes, round_index)
    if starts is None and repeats == 1:
        observations, _ = simulator.reset(seed=reset_seed(scenario, seed, round_index))
        return observations
    if starts is None:
        # The random starts of ``episodes`` rows, drawn as a simulator of that many rows draws them.
        probe = FormationSimulator(episodes, simulator.config, autoreset=False)
        probe.reset(seed=reset_seed(scenario, seed, round_index))
        starts = probe.positions, probe.velocities
    positions, velocities = (np.tile(values, (repeats, 1, 1)) for values in starts)
    observations, _ = simulator.reset(options={"positions": positions, "velocities": velocities})
    return observations


def collect(
    scenario: TrainingScenario,
    horizon: int,
    episodes: int,
    seed: int,
    noise: float = 0.0,
    round_index: int = 0,
    learner: Optional[Learner] = None,
    beta: float = 1.0,
    record_state: bool = True,
    behaviour: Optional[Behaviour] = None,
    teacher: str = "expert",
    teacher_gains: Optional[ExpertGains] = None,
) -> List[Episode]:
    """Run ``episodes`` episodes of ``horizon`` steps and label every visited observation;
    an episode that terminates early is cut at its last step.

    Args:
        scenario: formation, target and start distribution.
        seed: with ``round_index``, picks the starts (and the noise and mixing draws).
        noise: DART: the environment executes the expert's action plus ``N(0, noise²)`` per component.
        learner: for DAgger, ``learner(obs (B, N, obs_dim)) -> (B, N, 2)``; with probability
            ``1 - beta`` per step and episode the learner's action is executed instead of the expert's.
        beta: the expert's share of the mixture (1: the expert alone).
        record_state: keep the centralised state (data sets do; DAgger rounds do not need it).
        behaviour: executes ``behaviour(observations, expert actions, rng)`` instead of the
            expert's action (before the learner mixture and the noise).
        teacher: who labels and acts (:data:`TEACHERS`); "the expert" above is this teacher.
        teacher_gains: the teacher's gains (default: the paper's).
    """
    _check_teacher(teacher)
    simulator = scenario_simulator(scenario, horizon, episodes)
    gains = ExpertGains() if teacher_gains is None else teacher_gains
    expert = LimitCycleExpert(simulator, lam1=gains.lam1, lam2=gains.lam2, mu=gains.mu, sigma=gains.sigma,
                              predictive=teacher == "predictive-expert")
    rng = seed_stream("noise", int(seed), *scenario.seed_key, int(round_index))
    observations = reset_to_starts(simulator, scenario, seed, round_index)
    count, num_agents, obs_dim = observations.shape
    record_observations = np.empty((horizon + 1, count, num_agents, obs_dim))
    labels = np.empty((horizon, count, num_agents, 2))
    executed = np.empty_like(labels)
    rewards = np.zeros((horizon, count, num_agents))
    terminations = np.zeros((horizon, count), dtype=bool)
    truncations = np.zeros((horizon, count), dtype=bool)
    state = np.empty((horizon + 1, count, simulator.state_size)) if record_state else np.empty((0, count, 0))
    lengths = np.full(count, horizon, dtype=np.int64)
    running = np.ones(count, dtype=bool)
    record_observations[0] = observations
    if record_state:
        state[0] = simulator.global_state()
    for step in range(horizon):
        clean = expert.act(observations)
        labels[step] = clean
        action = clean if behaviour is None else np.asarray(behaviour(observations, clean, rng), dtype=np.float64)
        if learner is not None and beta < 1.0:
            use_learner = rng.random(count) >= beta
            if use_learner.any():
                action = np.where(use_learner[:, None, None], np.asarray(learner(observations), dtype=np.float64), clean)
        if noise > 0.0:
            action = action + rng.normal(0.0, noise, size=action.shape)
        action = np.where(running[:, None, None], action, 0.0)
        executed[step] = action
        observations, reward, terminated, truncated, _ = simulator.step(action)
        record_observations[step + 1] = observations
        if record_state:
            state[step + 1] = simulator.global_state()
        rewards[step] = np.where(running[:, None], reward, 0.0)
        terminations[step] = terminated & running
        truncations[step] = truncated & running
        ended = running & terminated
        lengths[ended] = step + 1
        running &= ~terminated
    description = scenario.describe()
    return [
        Episode(
            observations=record_observations[: length + 1, index],
            actions=labels[:length, index],
            executed_actions=executed[:length, index],
            rewards=rewards[:length, index],
            terminations=np.repeat(terminations[:length, index, None], num_agents, axis=1),
            truncations=np.repeat(truncations[:length, index, None], num_agents, axis=1),
            state=state[: length + 1, index],
            scenario=description,
        )
        for index, length in enumerate(lengths.tolist())
    ]


def episode_return(episode: Episode) -> float:
    """The sum over the episode's steps of the agents' mean reward."""
    return float(episode.rewards.mean(axis=1).sum())


@dataclass
class ClosedLoopOutcome:
    """What :func:`closed_loop_outcomes` measures per episode: ``errors`` ``(B,)``, the time-mean
    formation error ``E``; ``winding`` ``(B,)``, the final winding number of the ring (1: ordered,
    2: wound, :func:`formation_marl.metrics.winding_number`)."""

    errors: np.ndarray
    winding: np.ndarray

    @property
    def wound(self) -> np.ndarray:
        """``(B,)`` bool: the ring did not end ordered (winding number other than 1, as the evaluation counts)."""
        return self.winding != 1


def closed_loop_outcomes(scenario: TrainingScenario, horizon: int, episodes: int, seed: int, round_index: int,
                         learner: Optional[Learner] = None, repeats: int = 1) -> ClosedLoopOutcome:
    """The time-mean formation error and final winding number of ``learner`` acting alone (the
    expert when ``None``) from the starts :func:`collect` draws for ``seed`` and ``round_index``; an
    episode that terminates keeps its last values, as the evaluation freezes a finished episode.

    With ``repeats`` > 1 the simulator holds ``repeats`` copies of those starts, copy ``c`` in rows
    ``c · episodes`` to ``(c + 1) · episodes - 1``, so that policies acting on different copies meet the
    same starts; the outcomes have ``repeats · episodes`` rows in that order."""
    if not is_integer(repeats) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    simulator = scenario_simulator(scenario, horizon, episodes * repeats)
    expert = LimitCycleExpert(simulator)
    observations = reset_to_starts(simulator, scenario, seed, round_index, repeats)
    spec = scenario.formation

    def current() -> Tuple[np.ndarray, np.ndarray]:
        target_position, target_velocity, _ = simulator.target_state
        errors = formation_errors(simulator.positions, simulator.velocities, target_position, target_velocity, spec)
        return formation_error(errors, spec), winding_number(errors.gap_next)

    error, winding = current()
    total = error.copy()
    running = np.ones(simulator.num_envs, dtype=bool)
    act = expert.act if learner is None else learner
    for _ in range(horizon):
        action = np.where(running[:, None, None], np.asarray(act(observations), dtype=np.float64), 0.0)
        observations, _, terminated, _, _ = simulator.step(action)
        now_error, now_winding = current()
        error = np.where(running, now_error, error)
        winding = np.where(running, now_winding, winding)
        total += error
        running &= ~terminated
    return ClosedLoopOutcome(errors=total / (horizon + 1), winding=winding)


def closed_loop_errors(scenario: TrainingScenario, horizon: int, episodes: int, seed: int, round_index: int,
                       learner: Optional[Learner] = None) -> np.ndarray:
    """The time-mean formation error ``E`` ``(episodes,)`` of :func:`closed_loop_outcomes`."""
    return closed_loop_outcomes(scenario, horizon, episodes, seed, round_index, learner).errors
