"""The behaviour policies of the data-set quality tiers, and the behaviour score of their episodes.

``formation-marl dataset --quality Q`` records the episodes of one behaviour policy (or of
two, or of a training run) on the scenarios' starts; every stored observation still carries
the clean expert label (:func:`train.data.collect.collect`):

| quality | executed action | episodes per scenario (``--episodes K``) |
|---|---|---|
| ``expert`` | the limit-cycle expert (plus DART noise with ``--noise``) | ``K`` |
| ``medium`` | ``MEDIUM_SCALE · expert + N(0, MEDIUM_NOISE²)`` per component: a weakened, noisy expert | ``K`` |
| ``mixed`` | ``K`` medium episodes, then ``K`` expert episodes from the same starts (D4RL's medium-expert) | ``2K`` |
| ``random`` | uniform in ``[-max_acceleration, max_acceleration]`` per component | ``K`` |
| ``replay`` | the rollouts of a DAgger run with ``β = 0`` (:func:`replay_rollouts`), round by round | ``REPLAY_ROUNDS · K`` |

**Behaviour score.** Each stored episode is scored as ``formation-marl eval`` scores a
policy (docs/evaluation.md): ``log(Z / P) / log(Z / X)`` with ``P``, ``X`` and ``Z`` the
time-mean formation errors (steps 1..T) of the episode, of the expert and of the zero policy
from the same start, so the expert tier scores exactly 1 and the zero policy 0. The data
set's ``behaviour_score`` is the mean over its episodes.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from baselines.networks import build_mlp
from baselines.normaliser import ObservationNormaliser
from formation_marl.metrics import formation_error, formation_errors, log_scores
from train.data.collect import Behaviour, Episode, collect, episode_return, flat_rows, zero_behaviour
from train.data.family import TrainingScenario

__all__ = [
    "QUALITIES",
    "MEDIUM_SCALE",
    "MEDIUM_NOISE",
    "REPLAY_ROUNDS",
    "BEHAVIOUR_POLICIES",
    "medium_behaviour",
    "random_behaviour",
    "replay_rollouts",
    "collect_tier",
    "episode_error",
    "TierCollection",
]

QUALITIES = ("expert", "medium", "mixed", "random", "replay")
# Chosen so the medium tier scores about 0.5 on the paper tasks and the small family (0.47-0.62
# measured at 600 steps); scaling as well as noise makes the mean action differ from the
# expert's, so cloning the behaviour does not give the expert back.
MEDIUM_SCALE = 0.6
MEDIUM_NOISE = 1.5
# The replay run: DAgger rounds with the learner alone acting (plus the medium noise as
# exploration), a small network trained briefly after each round, so its rollouts climb from
# the untrained network's (about the zero policy) towards a medium score.
REPLAY_ROUNDS = 5
REPLAY_STEPS_PER_ROUND = 25
REPLAY_HIDDEN_SIZES = (64, 64)
REPLAY_BATCH_SIZE = 256
REPLAY_LEARNING_RATE = 1e-3
BEHAVIOUR_POLICIES = {
    "expert": "limit-cycle expert",
    "medium": f"{MEDIUM_SCALE} * expert + N(0, {MEDIUM_NOISE}^2) per action component",
    "mixed": f"medium ({MEDIUM_SCALE} * expert + N(0, {MEDIUM_NOISE}^2)) and expert episodes in equal numbers",
    "random": "uniform in [-max_acceleration, max_acceleration] per action component",
    "replay": (f"the rollouts of DAgger with beta = 0 from an untrained MLP {list(REPLAY_HIDDEN_SIZES)}: "
               f"{REPLAY_ROUNDS} rounds, the learner's action + N(0, {MEDIUM_NOISE}^2), "
               f"{REPLAY_STEPS_PER_ROUND} BC steps of {REPLAY_BATCH_SIZE} rows after each round"),
}


def medium_behaviour(observations: np.ndarray, expert_actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``MEDIUM_SCALE · expert + N(0, MEDIUM_NOISE²)``."""
    return MEDIUM_SCALE * expert_actions + rng.normal(0.0, MEDIUM_NOISE, size=expert_actions.shape)


def random_behaviour(max_acceleration: float) -> Behaviour:
    """Uniform actions in ``[-max_acceleration, max_acceleration]`` per component."""

    def act(observations: np.ndarray, expert_actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-max_acceleration, max_acceleration, size=expert_actions.shape)

    return act


def episode_error(episode: Episode, scenario: TrainingScenario) -> float:
    """The time-mean formation error ``E`` of steps 1..T, from the stored centralised state."""
    num_agents = scenario.formation.num_agents
    state = episode.state
    if state.shape[-1] == 0:
        raise ValueError("episode_error needs the centralised state (collect with record_state=True)")
    # The state holds positions and velocities relative to the target: a target at rest at the origin.
    positions = state[:, : 2 * num_agents].reshape(-1, num_agents, 2)
    velocities = state[:, 2 * num_agents: 4 * num_agents].reshape(-1, num_agents, 2)
    errors = formation_errors(positions, velocities, np.zeros(2), np.zeros(2), scenario.formation)
    return float(formation_error(errors, scenario.formation)[1:].mean())


class TierCollection:
    """The episodes of one tier in the order collected, with what the metadata reports of them.

    Attributes:
        episodes: the stored episodes; each one's ``behaviour`` says which policy (and, for
            ``replay``, which round) executed it and holds its ``score``.
        zero_returns, expert_returns: the reference returns from each episode's start.
    """

    def __init__(self) -> None:
        self.episodes: List[Episode] = []
        self.zero_returns: List[float] = []
        self.expert_returns: List[float] = []

    def add(self, scenario: TrainingScenario, episodes: Sequence[Episode], seed: int, horizon: int,
            round_index: int, behaviour: Dict[str, Any],
            expert: Optional[Sequence[Episode]] = None) -> None:
        """Score ``episodes`` (collected from ``scenario``'s starts of ``round_index``) against
        the expert and the zero policy from the same starts, and keep them."""
        count = len(episodes)
        zero = collect(scenario, horizon, count, seed, round_index=round_index, behaviour=zero_behaviour)
        if expert is None:
            expert = collect(scenario, horizon, count, seed, round_index=round_index)
        for episode, zero_episode, expert_episode in zip(episodes, zero, expert):
            score = float(log_scores(episode_error(episode, scenario), episode_error(expert_episode, scenario),
                                     episode_error(zero_episode, scenario)))
            episode.behaviour = {**behaviour, "score": score}
            self.episodes.append(episode)
            self.zero_returns.append(episode_return(zero_episode))
            self.expert_returns.append(episode_return(expert_episode))

    def metadata(self, quality: str) -> Dict[str, Any]:
        """``quality``, ``behaviour_policy``, ``behaviour_score`` (mean over episodes; NaN scores
        left out), ``behaviour_score_by_part`` (per behaviour, or per replay round) and the
        reference returns ``ref_min_score`` / ``ref_max_score``."""
        parts: Dict[str, List[float]] = {}
        for episode in self.episodes:
            part = episode.behaviour["policy"] if quality != "replay" else f"round {episode.behaviour['round']}"
            parts.setdefault(part, []).append(episode.behaviour["score"])
        scores = [episode.behaviour["score"] for episode in self.episodes]
        return {
            "quality": quality,
            "behaviour_policy": BEHAVIOUR_POLICIES[quality],
            "behaviour_score": _finite_mean(scores),
            "behaviour_score_by_part": {part: _finite_mean(values) for part, values in parts.items()},
            "ref_min_score": float(np.mean(self.zero_returns)),
            "ref_max_score": float(np.mean(self.expert_returns)),
        }


def _finite_mean(values: Sequence[float]) -> Optional[float]:
    finite = [value for value in values if math.isfinite(value)]
    return float(np.mean(finite)) if finite else None


def collect_tier(
    quality: str,
    scenarios: Sequence[TrainingScenario],
    counts: Sequence[int],
    seed: int,
    horizon: int,
    noise: float = 0.0,
    progress: Any = None,
) -> TierCollection:
    """The episodes of tier ``quality``: ``counts[k]`` starts of ``scenarios[k]`` (per round for
    ``replay``), scored; ``noise`` (DART) only for ``expert``. ``progress`` advances by one per
    scenario (per scenario and round for ``replay``)."""
    if quality not in QUALITIES:
        raise ValueError(f"unknown quality {quality!r}; known: {', '.join(QUALITIES)}")
    if noise > 0.0 and quality != "expert":
        raise ValueError(f"DART noise is for the expert tier; the {quality} tier's behaviour sets its own")
    tier = TierCollection()
    if quality == "replay":
        replay_rollouts(tier, scenarios, counts, seed, horizon, progress)
        return tier
    for scenario, count in zip(scenarios, counts):
        expert = collect(scenario, horizon, count, seed, noise=noise)
        if quality in ("medium", "mixed"):
            medium = collect(scenario, horizon, count, seed, behaviour=medium_behaviour)
            tier.add(scenario, medium, seed, horizon, 0, {"policy": "medium"}, expert=expert)
        if quality == "random":
            max_acceleration = scenario.env_config(horizon).max_acceleration
            chosen = collect(scenario, horizon, count, seed, behaviour=random_behaviour(max_acceleration))
            tier.add(scenario, chosen, seed, horizon, 0, {"policy": "random"}, expert=expert)
        if quality in ("expert", "mixed"):
            # With DART noise the reference is the clean expert, collected again without it.
            tier.add(scenario, expert, seed, horizon, 0, {"policy": "expert"}, expert=None if noise else expert)
        if progress is not None:
            progress.update(1)
    return tier


def replay_rollouts(tier: TierCollection, scenarios: Sequence[TrainingScenario], counts: Sequence[int], seed: int,
                    horizon: int, progress: Any = None) -> None:
    """Run the replay tier's training run into ``tier``: round ``r`` rolls out the current
    learner (plus ``N(0, MEDIUM_NOISE²)``) from every scenario's starts of round ``r``, adds the
    expert-labelled rows and trains ``REPLAY_STEPS_PER_ROUND`` BC minibatches on all rows so
    far. Seeded by ``seed`` alone (torch on one thread), so the same seed gives the same data."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        generator = torch.Generator().manual_seed(int(seed))
        torch.manual_seed(int(seed))
        network: Any = None
        optimizer: Any = None
        normaliser: Optional[ObservationNormaliser] = None
        rows: List[np.ndarray] = []
        labels: List[np.ndarray] = []

        def learner(observations: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                inputs = torch.as_tensor(normaliser.apply(observations), dtype=torch.float32)
                return network(inputs).numpy().astype(np.float64)

        for round_index in range(REPLAY_ROUNDS):
            for scenario, count in zip(scenarios, counts):
                if network is None:
                    # The untrained network's first rollouts need a normaliser: fit it on the expert's
                    # start observations, which do not depend on the learner.
                    starts = collect(scenario, 1, count, seed, round_index=round_index, record_state=False)
                    normaliser = ObservationNormaliser.fit(flat_rows(starts)[0])
                    network = build_mlp(starts[0].observations.shape[-1], REPLAY_HIDDEN_SIZES, "tanh")
                    optimizer = torch.optim.Adam(network.parameters(), lr=REPLAY_LEARNING_RATE)
                episodes = collect(scenario, horizon, count, seed, noise=MEDIUM_NOISE, round_index=round_index,
                                   learner=learner, beta=0.0)
                tier.add(scenario, episodes, seed, horizon, round_index, {"policy": "replay", "round": round_index})
                observations, targets = flat_rows(episodes, np.float32)
                rows.append(normaliser.apply(observations).astype(np.float32))
                labels.append(targets)
                if progress is not None:
                    progress.update(1)
            _train_replay_learner(network, optimizer, generator, np.concatenate(rows), np.concatenate(labels))
    finally:
        torch.set_num_threads(threads)


def _train_replay_learner(network: Any, optimizer: Any, generator: Any, rows: np.ndarray, labels: np.ndarray) -> None:
    import torch

    inputs, targets = torch.as_tensor(rows), torch.as_tensor(labels)
    for _ in range(REPLAY_STEPS_PER_ROUND):
        index = torch.randint(0, inputs.shape[0], (REPLAY_BATCH_SIZE,), generator=generator)
        loss = torch.mean((network(inputs[index]) - targets[index]) ** 2)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
