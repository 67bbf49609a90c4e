"""Training tasks: a fixed paper task, or a family of random admissible formations.

A :class:`TrainingScenario` is one formation with its target and start distribution; a
data set or a DAgger round draws ``episodes`` starts of each. Every random draw comes from
``numpy.random.default_rng([tag, ...])`` with a tag below 1,000,000 that is neither the
evaluation suite's formation seed (20,240,401) nor a task seed (1,000,000 + crc32 of the task
id), so no training formation or start is drawn from a stream the held-out suite uses
(``tests/test_datasets.py`` checks it against ``eval/suite.py``).

Families (``--family``):

| family | formations | targets | starts |
|---|---|---|---|
| ``general`` | 75%: N uniform in 3–12; 25%: N log-uniform in 13–320 (``max_agents``). Radii uniform in [0.5, 2.2] (for large N, half of the formations share one radius); gaps proportional to uniform draws in [0.5, 1.5] (half of the large-N ones regular); Ω uniform in [−1.1, 1.1] rounded to 0.05, a tenth of them 0 | static, constant velocity, circle, figure eight, in turn | N ≤ 12: the paper's random starts; N > 12: near the ring (slot angle and radius moved by a spread uniform in [0.2, 0.6], velocities ±0.05 plus the formation's motion) |
| ``small`` | as ``general`` with N ≤ 12 only | as ``general`` | random starts |

Beside a family, :func:`alternating_radii_scenarios` draws formations whose radii alternate
between a low level (uniform in [0.5, 0.9]) and a high one (uniform in [1.3, 2.2]) around the
ring: N uniform in 4–12, gaps and Ω by the family's rule, random starts. Gains that stop the
paper's law from settling wound on a family's formations can still let it wind these, and a
family with independent radii rarely draws them; a gain fit and imitation add them with
``alternating_formations``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from formation_marl import PAPER_TASKS, TASK_SUFFIX, EnvConfig, FormationSpec
from formation_marl.spec import gaps_from_weights
from formation_marl.starts import near_ring_relative_start
from formation_marl.validation import is_integer

__all__ = [
    "FAMILIES",
    "SEED_TAGS",
    "START_ROUNDS",
    "FORMATION_BLOCKS",
    "seed_stream",
    "TRAINING_TARGETS",
    "TrainingScenario",
    "family_scenarios",
    "sized_scenarios",
    "alternating_radii_scenarios",
    "formations_and_rings",
    "scored_training_formations",
    "snapshot_selection_scenarios",
    "task_scenario",
    "training_task_scenario",
    "resolve_task_name",
    "scenario_starts",
    "reset_seed",
]

# The named seed streams of training: the first entropy word of every training generator.
# Each is below 1,000,000 and so apart from the evaluation suite's streams (see module doc).
SEED_TAGS = {
    "formations": 7_301,  # the formations of a family
    "starts": 7_302,  # the starts of every scenario (near-ring starts and reset seeds)
    "noise": 7_303,  # DART's action noise
    "family_order": 7_304,  # the order in which PPO's family slots draw their formations
    "rate_jitter": 7_305,  # the moved formation rates of imitation's relabelled rows
    "evolution": 7_306,  # the perturbations and formations of an evolution-strategies generation
    "gradient": 7_307,  # the formations of an analytic-policy-gradient iteration
}
# Blocks of the round index of the start and noise streams (``round_index`` below): DAgger's
# rounds count up from 0; every other consumer has a block of its own.
START_ROUNDS = {
    "dagger": 0,  # round k of DAgger (round 0: BC's data)
    "validation": 999,  # the validation rows of BC and DAgger
    "gains": 3_000,  # the starts a gain fit scores candidates on (train.gains.trainer)
    "rllib_normaliser": 900_000,  # the expert episodes that fit RLlib's normaliser
    "rllib_training": 1_000_000,  # RLlib's env runners: this times (1 + runner slot), plus the episode
    "benchmarl_normaliser": 900_001,  # the expert episodes that fit BenchMARL's normaliser
    "snapshot_selection": 3_001,  # the starts PPO's snapshot selection scores on (train.ppo.trainer)
    "es_normaliser": 900_002,  # the expert episodes that fit the evolution-strategies normaliser
    "es": 100_000_000,  # evolution strategies: this plus the generation (train.es.trainer)
    "apg_normaliser": 900_003,  # the expert episodes that fit the analytic policy gradient's normaliser
    "apg": 200_000_000,  # the analytic policy gradient: this plus the iteration (train.apg.trainer)
}
# Blocks of formation indices of a family: training formations count up from 0; PPO's pool
# and the imitation validation formations (after ``formations``) start higher up, and the
# formations PPO's snapshot selection scores on higher still (beyond the pool's 2,000).
FORMATION_BLOCKS = {"training": 0, "ppo_pool": 10_000, "validation_offset": 10_000, "snapshot_selection": 20_000}
TRAINING_TARGETS = ("static", "constant-velocity", "circle", "figure-eight")
FAMILIES = ("general", "small")
LARGE_N_FRACTION = 0.25
LARGE_N_RANGE = (13, 320)
SMALL_N_RANGE = (3, 12)
RADIUS_RANGE = (0.5, 2.2)
# Gaps are proportional to weights drawn uniformly from this range.
GAP_WEIGHT_RANGE = (0.5, 1.5)
OMEGA_LIMIT = 1.1
NEAR_RING_SPREAD = (0.2, 0.6)
NEAR_RING_SPEED = 0.05
# The first entropy word after the formations tag of sized_scenarios and of
# alternating_radii_scenarios (families use 0, 1).
SIZED_STREAM = 2
ALTERNATING_STREAM = 3
ALTERNATING_N_RANGE = (4, 12)
ALTERNATING_LOW_RADIUS = (0.5, 0.9)
ALTERNATING_HIGH_RADIUS = (1.3, 2.2)


def seed_stream(name: str, *words: int) -> np.random.Generator:
    """The generator of the named stream of :data:`SEED_TAGS` keyed by ``words``."""
    return np.random.default_rng([SEED_TAGS[name], *(int(word) for word in words)])


@dataclass(frozen=True)
class TrainingScenario:
    """One training formation and how its episodes start.

    Attributes:
        name: ``paper-1`` for a task, ``general/17`` for formation 17 of a family.
        formation: the formation.
        target: the target preset name.
        start_spread: ``None`` for the paper's random starts; a number in (0, 1) for starts
            near the ring (agent ``i`` at its slot angle, moved by up to ``spread ·
            min(d_i, d_{i-}) / 2`` in angle and ``spread · R_i`` in radius).
        initial_speed: the velocity components relative to the target (plus the formation's
            own motion for near-ring starts) are uniform in ``[-initial_speed, initial_speed]``.
        seed_key: the entropy words after the tag that identify this scenario's streams.
        conditions: ``EnvConfig`` fields every episode runs under, as ``(name, value)`` pairs
            (a challenge's perturbation, e.g. ``(("observation_delay", 5),)``; none by default).
    """

    name: str
    formation: FormationSpec
    target: str
    start_spread: Optional[float] = None
    initial_speed: float = 0.5
    seed_key: Tuple[int, ...] = ()
    conditions: Tuple[Tuple[str, Any], ...] = ()

    def env_config(self, horizon: int, **overrides: Any) -> EnvConfig:
        """The environment configuration with episodes of ``horizon`` steps, under the scenario's
        conditions; ``overrides`` come last."""
        config = {"formation": self.formation, "target": self.target, "max_steps": int(horizon),
                  "initial_speed": self.initial_speed, **dict(self.conditions)}
        config.update(overrides)
        return EnvConfig.from_kwargs(config)

    def under(self, conditions: Mapping[str, Any]) -> TrainingScenario:
        """The same formation and starts under ``conditions`` (``EnvConfig`` fields), which replace
        any the scenario had; the starts stay the same because their streams do not depend on them."""
        return dataclasses.replace(self, conditions=tuple(sorted(dict(conditions).items())))

    def describe(self) -> Dict[str, Any]:
        """Plain values for metadata: name, formation (R, d, Ω), target, start distribution."""
        return {
            "name": self.name,
            "num_agents": self.formation.num_agents,
            "formation": {"R": self.formation.R.tolist(), "d": self.formation.d.tolist(),
                          "omega": float(self.formation.omega)},
            "target": self.target,
            "start_spread": self.start_spread,
            "initial_speed": self.initial_speed,
            "seed_key": list(self.seed_key),
            **({"conditions": dict(self.conditions)} if self.conditions else {}),
        }


def resolve_task_name(name: str) -> str:
    """``paper-1`` or ``paper-1-v1`` → ``paper-1``; ``ValueError`` listing the known tasks otherwise."""
    base = name.removesuffix(TASK_SUFFIX)
    if base not in PAPER_TASKS:
        raise ValueError(
            f"unknown training task {name!r}; known tasks: {', '.join(PAPER_TASKS)} (or their {TASK_SUFFIX} ids)"
        )
    return base


def task_scenario(name: str) -> TrainingScenario:
    """The paper task ``name`` (``paper-1``, ``paper-2``, ``paper-3``) with the paper's random starts."""
    base = resolve_task_name(name)
    config = EnvConfig.from_kwargs(dict(PAPER_TASKS[base]))
    return TrainingScenario(base, config.spec, str(PAPER_TASKS[base]["target"]), seed_key=(0,))


def _random_formation(rng: np.random.Generator, num_agents: int, large: bool, name: str) -> FormationSpec:
    if large and rng.random() < 0.5:
        radii = np.full(num_agents, round(float(rng.uniform(*RADIUS_RANGE)), 3))
    else:
        radii = np.round(rng.uniform(*RADIUS_RANGE, size=num_agents), 3)
    if large and rng.random() < 0.5:
        weights = np.ones(num_agents)
    else:
        weights = rng.uniform(*GAP_WEIGHT_RANGE, size=num_agents)
    return FormationSpec(R=radii, d=gaps_from_weights(weights), omega=_random_omega(rng), name=name)


def _random_omega(rng: np.random.Generator) -> float:
    """A family's Ω: 0 a tenth of the time, else uniform in ``±OMEGA_LIMIT`` rounded to 0.05."""
    return 0.0 if rng.random() < 0.1 else round(float(np.round(rng.uniform(-OMEGA_LIMIT, OMEGA_LIMIT) / 0.05) * 0.05), 2)


def family_scenarios(family: str, count: int, first: int = 0, max_agents: int = LARGE_N_RANGE[1]) -> List[TrainingScenario]:
    """Scenarios ``first .. first + count - 1`` of ``family`` (deterministic: scenario ``k`` is
    the same whatever ``count``); large formations have N log-uniform in ``13 .. max_agents``."""
    if family not in FAMILIES:
        raise ValueError(f"unknown training family {family!r}; known families: {', '.join(FAMILIES)}")
    scenarios = []
    for index in range(first, first + count):
        rng = seed_stream("formations", FAMILIES.index(family), index)
        large = family == "general" and rng.random() < LARGE_N_FRACTION
        if large:
            low, high = LARGE_N_RANGE[0], max_agents
            num_agents = int(round(math.exp(rng.uniform(math.log(low), math.log(high)))))
        else:
            num_agents = int(rng.integers(SMALL_N_RANGE[0], SMALL_N_RANGE[1] + 1))
        name = f"{family}/{index}"
        formation = _random_formation(rng, num_agents, large, name)
        target = TRAINING_TARGETS[index % len(TRAINING_TARGETS)]
        if large:
            spread = round(float(rng.uniform(*NEAR_RING_SPREAD)), 3)
            scenarios.append(TrainingScenario(name, formation, target, spread, NEAR_RING_SPEED, (FAMILIES.index(family), index)))
        else:
            scenarios.append(TrainingScenario(name, formation, target, None, 0.5, (FAMILIES.index(family), index)))
    return scenarios


def sized_scenarios(num_agents: int, count: int, first: int = 0) -> List[TrainingScenario]:
    """Scenarios ``first .. first + count - 1`` of ``num_agents`` agents each, drawn by the
    ``general`` family's rule for large formations (near-ring starts), from a stream of their
    own (``seed_stream("formations", 2, num_agents, index)``): training rings of a chosen size."""
    if not is_integer(num_agents) or num_agents < LARGE_N_RANGE[0]:
        raise ValueError(f"num_agents must be an integer >= {LARGE_N_RANGE[0]}, got {num_agents!r}")
    scenarios = []
    for index in range(first, first + count):
        rng = seed_stream("formations", SIZED_STREAM, num_agents, index)
        name = f"ring-{num_agents}/{index}"
        formation = _random_formation(rng, int(num_agents), True, name)
        spread = round(float(rng.uniform(*NEAR_RING_SPREAD)), 3)
        target = TRAINING_TARGETS[index % len(TRAINING_TARGETS)]
        scenarios.append(TrainingScenario(name, formation, target, spread, NEAR_RING_SPEED,
                                          (SIZED_STREAM, int(num_agents), index)))
    return scenarios


def alternating_radii_scenarios(count: int, first: int = 0) -> List[TrainingScenario]:
    """Scenarios ``first .. first + count - 1`` whose radii alternate between two levels (agent ``i``
    at the low one for even ``i``), from a stream of their own (``seed_stream("formations", 3,
    index)``); see the module doc for the draws. Random starts, targets in turn."""
    if not is_integer(count) or count < 0:
        raise ValueError(f"count must be an integer >= 0, got {count!r}")
    scenarios = []
    for index in range(first, first + count):
        rng = seed_stream("formations", ALTERNATING_STREAM, index)
        num_agents = int(rng.integers(ALTERNATING_N_RANGE[0], ALTERNATING_N_RANGE[1] + 1))
        low = round(float(rng.uniform(*ALTERNATING_LOW_RADIUS)), 3)
        high = round(float(rng.uniform(*ALTERNATING_HIGH_RADIUS)), 3)
        radii = np.where(np.arange(num_agents) % 2 == 0, low, high)
        gaps = gaps_from_weights(rng.uniform(*GAP_WEIGHT_RANGE, size=num_agents))
        name = f"alternating/{index}"
        formation = FormationSpec(R=radii, d=gaps, omega=_random_omega(rng), name=name)
        target = TRAINING_TARGETS[index % len(TRAINING_TARGETS)]
        scenarios.append(TrainingScenario(name, formation, target, None, 0.5, (ALTERNATING_STREAM, index)))
    return scenarios


def formations_and_rings(family: str, count: int, ring_sizes: Sequence[int], first: int = 0) -> List[TrainingScenario]:
    """The family's ``count`` formations from index ``first``, then one ring of each of ``ring_sizes``
    agents from the same index (:func:`sized_scenarios`): the scored formations of a gain fit and
    of PPO's snapshot selection."""
    scenarios = family_scenarios(family, count, first=first)
    return scenarios + [sized_scenarios(size, 1, first=first)[0] for size in ring_sizes]


def scored_training_formations(family: str, count: int, ring_sizes: Sequence[int],
                               alternating: int) -> List[TrainingScenario]:
    """The family's first ``count`` formations, one ring of each of ``ring_sizes`` agents, then
    ``alternating`` formations with alternating radii: the formations a gain fit scores and an
    evolution-strategies run draws from."""
    return formations_and_rings(family, count, ring_sizes) + alternating_radii_scenarios(alternating)


def snapshot_selection_scenarios(family: str, count: int, ring_sizes: Sequence[int]) -> List[TrainingScenario]:
    """The held-out formations a snapshot selection scores on: ``count`` of the family's and one ring of
    each of ``ring_sizes`` agents, from a block of formation indices that no trainer trains on."""
    return formations_and_rings(family, count, ring_sizes, first=FORMATION_BLOCKS["snapshot_selection"])


def _near_ring_relative_start(
    rng: np.random.Generator, spec: FormationSpec, spread: float, speed: float
) -> Tuple[np.ndarray, np.ndarray]:
    """One start near the ring, relative to the target, ``(N, 2)`` each, in label order."""
    relative, velocity = near_ring_relative_start(rng, spec, spread, speed)
    # Label counter-clockwise from angle 0, as the paper's rule does: the slots stay in ring order.
    order = np.argsort(np.mod(np.arctan2(relative[:, 1], relative[:, 0]), 2.0 * math.pi), kind="stable")
    return relative[order], velocity[order]


def scenario_starts(
    scenario: TrainingScenario, config: EnvConfig, seed: int, episodes: int, round_index: int = 0
) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """World-frame starts ``(episodes, N, 2)`` (positions, velocities) for near-ring scenarios;
    ``None`` for random-start scenarios, which the simulator draws itself from
    :func:`reset_seed`."""
    if scenario.start_spread is None:
        return None
    target_position, target_velocity, _ = config.target_trajectory.evaluate(np.zeros(1))
    positions = np.empty((episodes, scenario.formation.num_agents, 2))
    velocities = np.empty_like(positions)
    for episode in range(episodes):
        rng = seed_stream("starts", int(seed), *scenario.seed_key, int(round_index), episode)
        relative, relative_velocity = _near_ring_relative_start(
            rng, scenario.formation, scenario.start_spread, scenario.initial_speed
        )
        positions[episode] = relative + target_position[0]
        velocities[episode] = relative_velocity + target_velocity[0]
    return positions, velocities


def reset_seed(scenario: TrainingScenario, seed: int, round_index: int = 0) -> int:
    """The simulator's reset seed for the random starts of ``scenario`` (from the start tag's stream)."""
    sequence = np.random.SeedSequence([SEED_TAGS["starts"], int(seed), *scenario.seed_key, 1_000 + int(round_index)])
    return int(sequence.generate_state(1, dtype=np.uint32)[0])


def training_task_scenario(task: str) -> TrainingScenario:
    """The formation, target and control period of a suite task id, with the trainer's own starts.

    ``paper-K-v1`` (or ``paper-K``) is paper example K; ``paper-K-TARGET-v1`` (the suite's
    moving-target tasks, e.g. ``paper-1-figure-eight-v1``) is paper formation K with that
    target. The suite's random and scale tasks are refused: their formations belong to the
    evaluation, so a family is the training counterpart.
    """
    try:
        return task_scenario(task)
    except ValueError as error:
        base = task.removesuffix(TASK_SUFFIX)
        for target in TRAINING_TARGETS:
            formation_name = base[: -len(target) - 1]
            if base.endswith("-" + target) and formation_name:
                try:
                    paper = task_scenario(formation_name)
                except ValueError:
                    break
                return TrainingScenario(base, paper.formation, target, seed_key=(1, TRAINING_TARGETS.index(target)))
        raise ValueError(f"{error}; also paper-K-TARGET-v1 with TARGET one of {', '.join(TRAINING_TARGETS)} "
                         "(the suite's random-* and scale-* formations are held out: train on --family)") from None
