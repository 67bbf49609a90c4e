"""The evaluation task suite: versioned tasks with fixed held-out starts.

Every task id ends in ``-vK``; a task's formation, target, horizon, tolerance, safety radius
and its evaluation starts never change within a version, so two policies evaluated on the
same task id are always compared on the same initial states.

Evaluation starts are drawn here, not by the simulator, so that a change of the simulator's
random draws cannot move them: episode ``k`` of a task uses its own generator
``numpy.random.default_rng([task.seed, k])`` to draw distances uniform in area in the spawn
annulus, angles uniform, and relative velocities uniform in ``[-initial_speed, initial_speed]²``;
agents are then labelled counter-clockwise by the paper's rule. Task seeds start at
1,000,000 (crc32 of the task's first id, ``NAME-v0``, plus that offset, so every version of a
task has the same starts), away from the small seeds used in training.

| family | ids | what |
|---|---|---|
| paper | ``paper-{1,2,3}-v1`` | the paper's three examples (``formation_marl.PAPER_TASKS``) |
| moving | ``paper-1-figure-eight-v1``, ``paper-2-circle-v1``, ``paper-3-constant-velocity-v1`` | paper formations around other moving targets |
| random | ``random-n{3..12}-v1`` | random admissible general formations (fixed generator seed) |
| scale | ``scale-n50-v1``, ``scale-n200-v1`` | regular polygons of 50 and 200 agents |
| challenge | ``challenge-*-v1`` | one perturbation at one level each (saturation, noise, delay, wind, gusts, failures, a 64-agent ring from random starts, a combination): in ``all``, not in ``default`` (docs/challenges.md) |

Beyond the named tasks, ``fresh:K[:S]`` (in :func:`resolve_tasks`, so on every ``--task``)
draws ``K`` formations that no suite or training family holds (:func:`fresh_tasks`): how a
policy does on formations nobody has seen, reproducible from the seed ``S``.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from formation_marl import PAPER_TASKS, TASK_SUFFIX, EnvConfig, FormationSimulator, FormationSpec
from formation_marl.spec import gaps_from_weights
from formation_marl.starts import label_by_paper_rule, near_ring_relative_start, random_relative_start
from formation_marl.validation import is_integer

__all__ = [
    "EvalTask",
    "TASKS",
    "SUITES",
    "DEFAULT_SUITE",
    "UnknownTaskError",
    "get_task",
    "resolve_tasks",
    "random_formation",
    "fresh_formation",
    "fresh_tasks",
    "PERTURBATION_KEYS",
]

SEED_OFFSET = 1_000_000
RANDOM_FORMATION_SEED = 20_240_401
# Fresh formations: their own generator key, away from the suite's and the training families'.
FRESH_FORMATION_KEY = 7_350_001
FRESH_AGENT_RANGE = (5, 64)
FRESH_TARGETS = ("static", "circle", "figure-eight", "constant-velocity")
FRESH_PATTERN = "fresh:K[:S]"
# The EnvConfig fields a challenge task perturbs (EvalTask.without_perturbations drops them).
PERTURBATION_KEYS = (
    "max_acceleration",
    "observation_noise",
    "action_noise",
    "observation_delay",
    "disturbance",
    "agent_failures",
    "failed_agents",
)


class UnknownTaskError(KeyError):
    """An unknown task or suite name; ``str(error)`` is the user-facing message."""

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True)
class EvalTask:
    """One evaluation task.

    Attributes:
        task_id: versioned id, e.g. ``paper-1-v1``.
        family: ``paper``, ``moving``, ``random``, ``scale``, ``challenge`` or ``fresh``.
        config: :class:`~formation_marl.EnvConfig` keywords (``formation``, ``target``, ...);
            ``max_steps`` is set from ``horizon``.
        horizon: steps per evaluation episode.
        episodes: default number of evaluation episodes (starts).
        tolerance: convergence threshold on the formation error.
        safety_radius: pairs of agents closer than this count as a collision.
        description: one line for tables.
        start_spread: ``None`` draws starts anywhere in the spawn annulus (the paper's random
            initial states); a number ``s`` in (0, 1) draws them near the formation instead:
            agent ``i`` at its desired slot angle (the whole ring turned by a random angle)
            moved by up to ``s · min(d_i, d_{i-}) / 2`` in angle and ``s · R_i`` in radius, so the
            ring order is the desired one (used by the scale tasks, where a random ring of
            hundreds of agents would only measure how often the expert's ring winds).
    """

    task_id: str
    family: str
    config: Mapping[str, Any]
    horizon: int = 600
    episodes: int = 8
    tolerance: float = 0.1
    safety_radius: float = 0.05
    description: str = ""
    start_spread: float | None = None
    seed: int = field(init=False)

    def __post_init__(self) -> None:
        # Seeded by the task's first id, so that a new version (a new reward) keeps its starts.
        first_id = self.task_id.removesuffix(TASK_SUFFIX) + "-v0"
        object.__setattr__(self, "seed", SEED_OFFSET + zlib.crc32(first_id.encode()))
        if self.start_spread is not None and not 0.0 < self.start_spread < 1.0:
            raise ValueError(f"EvalTask.start_spread must be None or in (0, 1), got {self.start_spread!r}")

    def env_config(self, horizon: int | None = None) -> EnvConfig:
        """The environment configuration, truncating episodes at ``horizon`` (default: the task's)."""
        return EnvConfig.from_kwargs(dict(self.config, max_steps=int(horizon or self.horizon)))

    @property
    def spec(self) -> FormationSpec:
        return self.env_config().spec

    @property
    def num_agents(self) -> int:
        return self.spec.num_agents

    def initial_states(self, episodes: int | None = None) -> Tuple[np.ndarray, np.ndarray]:
        """World-frame starts of the first ``episodes`` evaluation episodes.

        Returns:
            positions, velocities, each ``(K, N, 2)``; episode ``k`` is the same for every ``K > k``.
        """
        count = int(self.episodes if episodes is None else episodes)
        if count < 1:
            raise ValueError(f"episodes must be >= 1, got {count}")
        config = self.env_config()
        speed = config.initial_speed
        num_agents = config.num_agents
        target_position, target_velocity, _ = config.target_trajectory.evaluate(np.zeros(1))
        positions = np.empty((count, num_agents, 2))
        velocities = np.empty((count, num_agents, 2))
        spec = config.spec
        for episode in range(count):
            rng = np.random.default_rng([self.seed, episode])
            if self.start_spread is None:
                relative, relative_velocity = random_relative_start(rng, 1, num_agents, config.spawn_radius, speed)
            else:
                relative, relative_velocity = self._near_ring_start(rng, spec, speed)
            positions[episode] = relative[0] + target_position[0]
            velocities[episode] = relative_velocity[0] + target_velocity[0]
        return positions, velocities

    def _near_ring_start(
        self, rng: np.random.Generator, spec: FormationSpec, speed: float
    ) -> Tuple[np.ndarray, np.ndarray]:
        """One start near the formation (see ``start_spread``), relative to the target, ``(1, N, 2)`` each."""
        relative, relative_velocity = near_ring_relative_start(rng, spec, self.start_spread, speed)
        order = label_by_paper_rule(relative[None], rng)[0]
        return relative[order][None], relative_velocity[order][None]

    def without_perturbations(self) -> EvalTask:
        """The same task (id, starts, formation, target, horizon) with every perturbation
        field of :data:`PERTURBATION_KEYS` at its default: how far a perturbation degrades a
        policy is its error here against its error on the task itself."""
        config = {key: value for key, value in self.config.items() if key not in PERTURBATION_KEYS}
        return dataclasses.replace(self, config=config)

    def make_simulator(self, episodes: int | None = None, horizon: int | None = None) -> FormationSimulator:
        """A simulator of ``episodes`` environments, without auto-reset (one episode each)."""
        count = int(self.episodes if episodes is None else episodes)
        return FormationSimulator(count, self.env_config(horizon), autoreset=False)


def random_formation(num_agents: int, seed: int = RANDOM_FORMATION_SEED) -> FormationSpec:
    """A random admissible general formation of ``num_agents`` agents (deterministic in ``seed``).

    Radii uniform in [0.6, 2.0]; gaps proportional to uniform draws in [0.5, 1.5] (so no gap
    is less than a third of another), scaled to sum to 2π; Ω uniform in [-1, 1], rounded to
    0.05, so some formations are static.
    """
    rng = np.random.default_rng([seed, num_agents])
    radii = np.round(rng.uniform(0.6, 2.0, size=num_agents), 3)
    weights = rng.uniform(0.5, 1.5, size=num_agents)
    gaps = gaps_from_weights(weights)
    omega = round(float(np.round(rng.uniform(-1.0, 1.0) / 0.05) * 0.05), 2)
    return FormationSpec(R=radii, d=gaps, omega=omega, name=f"random-n{num_agents}")


def fresh_formation(index: int, seed: int = 0) -> FormationSpec:
    """Fresh formation ``index`` of seed ``seed``: N log-uniform in 5..64, radii uniform in
    [0.5, 2.5], gaps proportional to uniform draws in [0.3, 1.7] (a gap up to 5.7 times
    another), Ω uniform in [-1, 1] rounded to 0.05 (so some are static): more irregular than
    the suite's random formations, and drawn from a generator key of their own."""
    rng = np.random.default_rng([FRESH_FORMATION_KEY, seed, index])
    low, high = FRESH_AGENT_RANGE
    num_agents = int(np.clip(round(math.exp(rng.uniform(math.log(low), math.log(high)))), low, high))
    radii = np.round(rng.uniform(0.5, 2.5, size=num_agents), 3)
    gaps = gaps_from_weights(rng.uniform(0.3, 1.7, size=num_agents))
    omega = round(float(np.round(rng.uniform(-1.0, 1.0) / 0.05) * 0.05), 2)
    return FormationSpec(R=radii, d=gaps, omega=omega, name=f"fresh-s{seed}-{index}-n{num_agents}")


def fresh_tasks(count: int, seed: int = 0) -> List[EvalTask]:
    """``count`` tasks on :func:`fresh_formation` ``0 .. count - 1`` of ``seed``, the targets
    in turn (static, circle, figure-eight, constant velocity), random starts (8, or 4 above
    32 agents); a pair closer than half the closest desired neighbours (at most 0.05) is a
    collision."""
    if not is_integer(count) or count < 1:
        raise ValueError(f"fresh tasks: the count K of {FRESH_PATTERN} must be an integer >= 1, got {count!r}")
    if not is_integer(seed) or seed < 0:
        raise ValueError(f"fresh tasks: the seed S of {FRESH_PATTERN} must be an integer >= 0, got {seed!r}")
    tasks = []
    for index in range(count):
        spec = fresh_formation(index, seed)
        target = FRESH_TARGETS[index % len(FRESH_TARGETS)]
        radii, gaps = np.asarray(spec.R), np.asarray(spec.d)
        # Chord between desired neighbours i and i+1, on radii R_i and R_{i+1}, gap d_i.
        neighbour = np.sqrt(radii**2 + np.roll(radii, -1) ** 2 - 2 * radii * np.roll(radii, -1) * np.cos(gaps))
        tasks.append(
            EvalTask(
                f"{spec.name}{TASK_SUFFIX}",
                "fresh",
                {"formation": spec, "target": target},
                episodes=4 if spec.num_agents > 32 else 8,
                safety_radius=float(min(0.05, 0.5 * neighbour.min())),
                description=f"fresh general formation, N={spec.num_agents}, Ω={spec.omega:g}, {target} target",
            )
        )
    return tasks


def _fresh_entry(name: str) -> List[EvalTask]:
    parts = name.split(":")
    if len(parts) not in (2, 3) or not all(part.strip().isdigit() for part in parts[1:]):
        raise UnknownTaskError(f"fresh tasks are written {FRESH_PATTERN} (K formations of seed S, default 0), got {name!r}")
    try:
        return fresh_tasks(*(int(part) for part in parts[1:]))
    except ValueError as error:
        raise UnknownTaskError(str(error)) from None


def _build_tasks() -> Dict[str, EvalTask]:
    tasks: List[EvalTask] = []
    descriptions = {
        "paper-1": "paper example 1: circle R=1, Ω=-0.2, static target",
        "paper-2": "paper example 2: concentric R=0.6/1.5, Ω=1, figure-eight target",
        "paper-3": "paper example 3: right triangle, Ω=0, figure-eight target",
    }
    for name, kwargs in PAPER_TASKS.items():
        tasks.append(EvalTask(f"{name}{TASK_SUFFIX}", "paper", dict(kwargs), description=descriptions.get(name, name)))
    for formation, target in (("paper-1", "figure-eight"), ("paper-2", "circle"), ("paper-3", "constant-velocity")):
        tasks.append(
            EvalTask(
                f"{formation}-{target}{TASK_SUFFIX}",
                "moving",
                {"formation": formation, "target": target},
                description=f"{formation} formation, {target} target",
            )
        )
    random_targets = ("static", "circle", "figure-eight")
    for num_agents in range(3, 13):
        spec = random_formation(num_agents)
        target = random_targets[num_agents % 3]
        tasks.append(
            EvalTask(
                f"random-n{num_agents}{TASK_SUFFIX}",
                "random",
                {"formation": spec, "target": target},
                description=f"random general formation, N={num_agents}, Ω={spec.omega:g}, {target} target",
            )
        )
    for num_agents, episodes in ((50, 4), (200, 2)):
        spec = FormationSpec.regular_polygon(num_agents, radius=2.0, omega=0.5)
        # Neighbours of the desired 200-gon are 2R sin(π/N) ≈ 0.063 apart: a 0.05 radius would flag the goal.
        tasks.append(
            EvalTask(
                f"scale-n{num_agents}{TASK_SUFFIX}",
                "scale",
                {"formation": spec, "target": "static", "initial_speed": 0.05},
                episodes=episodes,
                safety_radius=0.01,
                start_spread=0.5,
                description=f"regular {num_agents}-gon R=2, Ω=0.5, static target, starts near the ring",
            )
        )
    tasks.extend(_challenge_tasks())
    return {task.task_id: task for task in tasks}


def _challenge_tasks() -> List[EvalTask]:
    """One perturbation at one level each, on the formation and target of ``random-n8-v1``
    (N = 8, Ω = 0.2, figure-eight target), plus a 64-agent ring from random starts."""
    base = {"formation": random_formation(8), "target": "figure-eight"}
    gusts = {"kind": "gusts", "scale": 0.3, "correlation_time": 2.0}
    conditions = (
        ("saturation", {"max_acceleration": 1.0}, "saturation at 1 per component"),
        (
            "saturation-mixed",
            {"max_acceleration": tuple(np.round(np.linspace(0.3, 1.0, 8), 3).tolist())},
            "heterogeneous saturation 0.3 to 1.0 across agents",
        ),
        ("actuator-noise", {"action_noise": 0.2}, "actuator noise σ = 0.2"),
        ("sensing-noise-low", {"observation_noise": 0.01}, "sensing noise σ = 0.01"),
        ("sensing-noise-high", {"observation_noise": 0.05}, "sensing noise σ = 0.05"),
        ("delay-2", {"observation_delay": 2}, "observations 2 steps old"),
        ("delay-5", {"observation_delay": 5}, "observations 5 steps old"),
        ("wind", {"disturbance": {"kind": "constant", "acceleration": [0.2, 0.0]}}, "constant wind a = (0.2, 0)"),
        ("gusts", {"disturbance": gusts}, "gusts: OU wind, scale 0.3, τ = 2, shared"),
        (
            "failures",
            {"agent_failures": ((10.0, 2), (10.0, 5)), "failed_agents": "drift"},
            "agents 2 and 5 fail at t = 10 and drift on",
        ),
        (
            "combined",
            {"max_acceleration": 1.0, "observation_noise": 0.01, "observation_delay": 2, "disturbance": gusts},
            "saturation 1, sensing noise 0.01, delay 2, gusts 0.3",
        ),
    )
    tasks = [
        EvalTask(
            f"challenge-{name}{TASK_SUFFIX}",
            "challenge",
            dict(base, **perturbation),
            description=f"random-n8 formation, figure-eight target; {description}",
        )
        for name, perturbation, description in conditions
    ]
    ring = FormationSpec.regular_polygon(64, radius=2.0, omega=0.5)
    tasks.append(
        EvalTask(
            f"challenge-ring-n64{TASK_SUFFIX}",
            "challenge",
            {"formation": ring, "target": "static"},
            episodes=4,
            safety_radius=0.01,
            description="regular 64-gon R=2, Ω=0.5, static target, random starts (the ring winds)",
        )
    )
    return tasks


TASKS: Dict[str, EvalTask] = _build_tasks()

SUITES: Dict[str, Tuple[str, ...]] = {
    "paper": tuple(t for t in TASKS if TASKS[t].family == "paper"),
    "moving": tuple(t for t in TASKS if TASKS[t].family == "moving"),
    "random": tuple(t for t in TASKS if TASKS[t].family == "random"),
    "scale": tuple(t for t in TASKS if TASKS[t].family == "scale"),
    "challenge": tuple(t for t in TASKS if TASKS[t].family == "challenge"),
    "all": tuple(TASKS),
}
# The challenge family stays out of the default scoreboard, so it stays comparable over time.
SUITES["default"] = tuple(t for t in TASKS if TASKS[t].family != "challenge")
DEFAULT_SUITE: Tuple[str, ...] = SUITES["default"]


def get_task(task_id: str) -> EvalTask:
    """The task with this id; :class:`UnknownTaskError` listing the known ids otherwise."""
    try:
        return TASKS[task_id]
    except KeyError:
        renamed = f"{task_id[:-3]}{TASK_SUFFIX}" if task_id.endswith("-v0") else None
        if renamed in TASKS:
            raise UnknownTaskError(
                f"task {task_id!r} is now {renamed!r}: the default reward became the log reward, and an early end "
                "pays its last reward for every step left (same formation, starts and scores)"
            ) from None
        raise UnknownTaskError(
            f"unknown task {task_id!r}; known tasks: {', '.join(TASKS)}; suites: {', '.join(SUITES)}"
        ) from None


def resolve_tasks(names: Sequence[str]) -> List[EvalTask]:
    """Tasks for a list of task ids, suite names and ``fresh:K[:S]`` entries (comma-separated
    entries allowed), in order."""
    resolved: List[EvalTask] = []
    for entry in names:
        for name in (part.strip() for part in entry.split(",")):
            if not name:
                continue
            if name.startswith("fresh:"):
                resolved.extend(task for task in _fresh_entry(name) if task not in resolved)
                continue
            ids = SUITES[name] if name in SUITES else (get_task(name).task_id,)
            resolved.extend(TASKS[task_id] for task_id in ids if TASKS[task_id] not in resolved)
    if not resolved:
        raise UnknownTaskError("no task given")
    return resolved
