"""Measurements in simulation that the docs compare with the closed-form predictions.

These are the theory tools that run the simulator (:func:`formation_marl.batched_env`);
the other modules of :mod:`formation_marl.theory` are closed forms and linearisations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from formation_marl import PAPER_TASKS, batched_env
from formation_marl.controller import ExpertGains
from formation_marl.geometry import from_frenet
from formation_marl.prediction import predictive_expert_action
from formation_marl.spec import FormationSpec, make_formation
from formation_marl.theory._shared import DEFAULT_GAINS, TWO_PI, checked_number
from formation_marl.theory.equilibria import FormationState, circular_difference, polar_state, state_winding_number

__all__ = ["SteadyErrorResult", "formation_start", "steady_radial_error", "measured_decay_rate"]


@dataclass(frozen=True)
class SteadyErrorResult:
    """Result of :func:`steady_radial_error`.

    Attributes:
        rms: root mean square of ``ρ - R`` over the measurement window, the kept envs and
            all agents.
        max_abs: largest ``|ρ - R|`` there.
        kept: envs that ended on the desired layout (winding number 1, gaps within
            ``converged_tol`` of ``d``, never terminated).
        wound: envs whose ring ended wound (winding number > 1), left out.
        other: envs left out for another reason (terminated, or not converged).
        num_envs: all envs.
    """

    rms: float
    max_abs: float
    kept: int
    wound: int
    other: int
    num_envs: int


def formation_start(simulator: Any, first_angles: np.ndarray) -> dict:
    """Reset options placing every env of a simulator exactly on its desired formation
    (rotated by ``first_angles`` ``(B,)``), moving with the target: ``{"positions", "velocities"}``
    of shape ``(B, N, 2)``."""
    spec = simulator.config.spec
    target_position, target_velocity, _ = simulator.config.target_trajectory.evaluate(np.zeros(1))
    points = np.stack([spec.desired_points(float(angle)) for angle in first_angles])
    velocities = spec.omega * np.stack([-points[..., 1], points[..., 0]], axis=-1)
    return {"positions": points + target_position[0], "velocities": velocities + target_velocity[0]}


def steady_radial_error(
    make_policy: Callable[[Any], Any],
    dt: float,
    task: Any = "paper-2",
    num_envs: int = 8,
    seed: int = 0,
    warmup_time: float = 40.0,
    measure_time: float = 10.0,
    start: str = "random",
    converged_tol: float = 0.3,
) -> SteadyErrorResult:
    """Steady radial error of a policy on a batched env.

    Runs ``make_policy(simulator)`` (anything with ``act(observations (B, N, obs_dim))``)
    for ``warmup_time`` then measures ``ρ - R`` over ``measure_time``. Envs that terminate,
    end wound around the target
    (:func:`~formation_marl.theory.equilibria.state_winding_number` > 1) or with a gap more
    than ``converged_tol`` from ``d`` are left out and counted.

    Args:
        task: a key of :data:`formation_marl.PAPER_TASKS` or a dict of env keywords.
        start: ``"random"`` (seeded random starts) or ``"formation"`` (exactly on the
            desired formation at evenly spread angles, which skips the transient).
    """
    dt = checked_number("dt", dt, positive=True)
    if start not in ("random", "formation"):
        raise ValueError(f"start must be 'random' or 'formation', got {start!r}")
    if isinstance(task, str):
        if task not in PAPER_TASKS:
            raise ValueError(f"task: unknown paper task {task!r}; known: {sorted(PAPER_TASKS)}")
        config = dict(PAPER_TASKS[task])
    else:
        config = dict(task)
    warmup_steps = int(round(warmup_time / dt))
    measure_steps = int(round(measure_time / dt))
    if measure_steps < 1:
        raise ValueError(f"measure_time must cover at least one step of dt={dt}, got {measure_time!r}")
    config.update(dt=dt, max_steps=warmup_steps + measure_steps + 1)
    simulator = batched_env(num_envs, **config)
    options = None
    if start == "formation":
        options = formation_start(simulator, np.linspace(0.0, TWO_PI, num_envs, endpoint=False))
    observations, _ = simulator.reset(seed=seed, options=options)
    policy = make_policy(simulator)
    failed = np.zeros(num_envs, dtype=bool)
    squared = np.zeros(num_envs)
    largest = np.zeros(num_envs)
    for step in range(warmup_steps + measure_steps):
        observations, _, terminated, _, infos = simulator.step(policy.act(observations))
        failed |= terminated
        if step >= warmup_steps:
            error = infos["radial_error"]
            squared += (error**2).sum(axis=-1)
            largest = np.maximum(largest, np.abs(error).max(axis=-1))
    state = FormationState.from_simulator(simulator)
    spec = simulator.config.spec
    winding = state_winding_number(state)
    wound = (winding > 1) & ~failed
    # Converged means the right ring layout; the radius is what is being measured, and a
    # coarse dt may legitimately leave it (and the speed) far off.
    gap_error = circular_difference(polar_state(state).gap_next, spec.d).max(axis=-1)
    on_formation = (gap_error <= converged_tol) & ~failed
    kept = on_formation & ~wound
    count = int(kept.sum())
    samples = count * measure_steps * spec.num_agents
    return SteadyErrorResult(
        rms=float(np.sqrt(squared[kept].sum() / samples)) if count else math.nan,
        max_abs=float(largest[kept].max()) if count else math.nan,
        kept=count,
        wound=int(wound.sum()),
        other=int(num_envs - count - wound.sum()),
        num_envs=int(num_envs),
    )


def measured_decay_rate(
    spec: FormationSpec | str,
    gains: ExpertGains = DEFAULT_GAINS,
    dt: float = 0.01,
    perturbation: float = 1e-2,
    duration: float = 50.0,
    seed: int = 0,
    floor: float = 1e-8,
) -> float:
    """Decay rate of a small perturbation of the desired formation, measured in simulation.

    One env with a static target starts on the formation with positions and velocities
    perturbed by ``perturbation`` (standard normal, seeded) and runs the law of
    :func:`formation_marl.prediction.predictive_expert_action` (the sampled-data version,
    so the ``dt`` used here barely moves the rate). The error vector stacks ``ρ - R``,
    ``ρ̇``, ``dα/dt - Ω`` and ``α̂ - d`` of all agents; its final value (the sampled loop's
    small steady offset) is subtracted, and a line is fitted to the log of the norm over
    the second half of the time it stays above ``floor``.

    Returns:
        the fitted rate ``-slope`` (1/time).
    """
    spec = make_formation(spec)
    dt = checked_number("dt", dt, positive=True)
    rng = np.random.default_rng(seed)
    steps = int(round(duration / dt))
    simulator = batched_env(1, formation=spec, target="static", dt=dt, max_steps=steps + 1)
    options = formation_start(simulator, np.zeros(1))
    options["positions"] = options["positions"] + perturbation * rng.standard_normal(options["positions"].shape)
    options["velocities"] = options["velocities"] + perturbation * rng.standard_normal(options["velocities"].shape)
    observations, _ = simulator.reset(seed=seed, options=options)
    errors = np.zeros((steps, 4 * spec.num_agents))
    for step in range(steps):
        frenet = predictive_expert_action(observations, simulator.layout, gains, dt)
        if simulator.config.action_frame == "world":
            frenet = from_frenet(frenet, simulator.geometry.heading)
        observations, _, terminated, _, _ = simulator.step(frenet)
        if terminated.any():
            raise RuntimeError(f"measured_decay_rate: the perturbed {spec.name} formation left the bound at step {step}")
        polar = polar_state(FormationState.from_simulator(simulator))
        errors[step] = np.concatenate(
            [
                (polar.distance - spec.R).ravel(),
                polar.radial_speed.ravel(),
                (polar.angular_rate - spec.omega).ravel(),
                np.angle(np.exp(1j * (polar.gap_next - spec.d))).ravel(),
            ]
        )
    times = dt * np.arange(1, steps + 1)
    settled = errors[times >= times[-1] - 1.0].mean(axis=0)
    norms = np.linalg.norm(errors - settled, axis=1)
    usable = norms > floor
    if usable.sum() < 10:
        raise RuntimeError(f"measured_decay_rate: the error of {spec.name} fell below floor={floor} at once")
    last_usable = times[usable].max()
    window = usable & (times >= 0.5 * last_usable) & (times <= last_usable)
    slope, _ = np.polyfit(times[window], np.log(norms[window]), 1)
    return float(-slope)
