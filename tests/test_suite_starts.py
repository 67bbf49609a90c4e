import numpy as np

from baselines import LimitCycleExpert
from eval.rollout import rollout
from eval.suite import get_task
from formation_marl.geometry import compute_geometry
from formation_marl.metrics import episode_metrics


def test_scale_task_starts_keep_the_desired_ring_order():
    for task_id in ("scale-n50-v1", "scale-n200-v1"):
        task = get_task(task_id)
        positions, velocities = task.initial_states()
        count = positions.shape[0]
        geometry = compute_geometry(positions, velocities, np.zeros((count, 2)), np.zeros((count, 2)))
        np.testing.assert_allclose(geometry.gap_next.sum(axis=1), 2 * np.pi, atol=1e-9)
        assert np.all(np.abs(geometry.gap_next - task.spec.d) <= 0.5 * task.spec.d + 1e-12)
        assert np.all(np.abs(geometry.distance - task.spec.R) <= 0.5 * task.spec.R + 1e-12)


def test_expert_converges_on_the_50_agent_scale_task_without_collision():
    task = get_task("scale-n50-v1")
    trajectory = rollout(task, LimitCycleExpert, episodes=2, horizon=200)
    metrics = episode_metrics(
        trajectory.positions, trajectory.velocities, trajectory.target_positions, trajectory.target_velocities,
        trajectory.actions, task.spec, trajectory.dt, tolerance=task.tolerance, safety_radius=task.safety_radius,
    )
    assert np.all(metrics["winding_number"] == 1)
    assert np.all(metrics["final_error"] < 0.02)
    assert not metrics["collided"].any()
