"""Deterministic rollouts of a policy on a task's fixed starts."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import numpy as np

from eval.suite import EvalTask
from formation_marl.geometry import from_frenet

__all__ = ["Trajectory", "rollout"]


class Trajectory(NamedTuple):
    """A recorded batch of episodes (world frame); ``T`` steps, ``K`` episodes, ``N`` agents.

    Attributes:
        positions, velocities: ``(T + 1, K, N, 2)``, the start included.
        target_positions, target_velocities: ``(T + 1, K, 2)``.
        actions: ``(T, K, N, 2)`` applied (clipped) world-frame accelerations.
        alive: ``(T + 1, K)``; false after an episode terminated (an agent left the bound).
            A terminated episode's state is frozen at its last step, so it keeps its last
            error for the rest of the horizon.
        dt: the control period.
        rewards: ``(T, K, N)`` the env's reward of each agent at each step (0 after the
            episode terminated).
    """

    positions: np.ndarray
    velocities: np.ndarray
    target_positions: np.ndarray
    target_velocities: np.ndarray
    actions: np.ndarray
    alive: np.ndarray
    dt: float
    rewards: Optional[np.ndarray] = None

    @property
    def times(self) -> np.ndarray:
        """``(T + 1,)`` time of each recorded step."""
        return np.arange(self.positions.shape[0]) * self.dt


def rollout(
    task: EvalTask,
    policy_factory: Callable[[Any], Any],
    episodes: Optional[int] = None,
    horizon: Optional[int] = None,
    progress: Optional[Callable[[int], None]] = None,
) -> Trajectory:
    """Run ``policy_factory(simulator)`` from the task's first ``episodes`` starts for ``horizon`` steps.

    The policy sees observations ``(K, N, obs_dim)`` and returns actions ``(K, N, 2)`` in
    the task's action frame. ``progress(steps_done)`` is called every step when given.
    """
    episodes = int(task.episodes if episodes is None else episodes)
    horizon = int(task.horizon if horizon is None else horizon)
    simulator = task.make_simulator(episodes, horizon)
    policy = policy_factory(simulator)
    start_positions, start_velocities = task.initial_states(episodes)
    # The task's seed fixes the perturbations' draws (sensing and actuator noise, gusts), so every
    # policy meets the same noise on the same starts and a score is reproducible.
    observations, _ = simulator.reset(seed=task.seed, options={"positions": start_positions,
                                                               "velocities": start_velocities})
    num_agents = simulator.num_agents
    positions = np.empty((horizon + 1, episodes, num_agents, 2))
    velocities = np.empty_like(positions)
    target_positions = np.empty((horizon + 1, episodes, 2))
    target_velocities = np.empty_like(target_positions)
    actions_record = np.zeros((horizon, episodes, num_agents, 2))
    rewards_record = np.zeros((horizon, episodes, num_agents))
    alive = np.ones((horizon + 1, episodes), dtype=bool)

    def record(step: int) -> None:
        target_position, target_velocity, _ = simulator.target_state
        positions[step] = simulator.positions
        velocities[step] = simulator.velocities
        target_positions[step] = target_position
        target_velocities[step] = target_velocity

    record(0)
    world_frame = simulator.config.action_frame == "world"
    running = np.ones(episodes, dtype=bool)
    for step in range(horizon):
        actions = np.array(policy.act(observations), dtype=np.float64)
        # Finished episodes keep stepping in the batch with zero action; their record is frozen.
        actions[~running] = 0.0
        applied = simulator.clip_actions(simulator.validate_actions(actions))
        world = applied if world_frame else from_frenet(applied, simulator.geometry.heading)
        observations, rewards, terminated, _, _ = simulator.step(actions)
        record(step + 1)
        actions_record[step][running] = world[running]
        rewards_record[step][running] = rewards[running]
        frozen = ~running
        if frozen.any():
            positions[step + 1][frozen] = positions[step][frozen]
            velocities[step + 1][frozen] = velocities[step][frozen]
            target_positions[step + 1][frozen] = target_positions[step][frozen]
            target_velocities[step + 1][frozen] = target_velocities[step][frozen]
        running &= ~terminated
        alive[step + 1] = running
        if progress is not None:
            progress(step + 1)
    return Trajectory(positions, velocities, target_positions, target_velocities, actions_record, alive,
                      simulator.config.dt, rewards_record)
