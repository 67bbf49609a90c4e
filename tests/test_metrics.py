"""Metric formulas on hand-made states with known answers."""

import math

import numpy as np
import pytest

from formation_marl import FormationSpec
from formation_marl.metrics import (
    collision_pairs,
    control_effort,
    convergence_time,
    episode_metrics,
    formation_error,
    formation_errors,
    minimum_distance,
    pairwise_distances,
    winding_number,
)


def at_formation(spec, first_angle=0.3, target_position=(0.0, 0.0), target_velocity=(0.0, 0.0)):
    """Agents exactly at the desired formation, circling at Ω: positions, velocities (N, 2)."""
    relative = spec.desired_points(first_angle)
    # v̄ = Ω J p̄ (J the 90° rotation) is the circling velocity of the desired formation.
    relative_velocity = spec.omega * np.stack([-relative[:, 1], relative[:, 0]], axis=-1)
    return relative + np.asarray(target_position), relative_velocity + np.asarray(target_velocity)


@pytest.mark.parametrize(
    "spec",
    [
        FormationSpec.regular_polygon(6, radius=1.0, omega=-0.2),
        FormationSpec.concentric(6, (0.6, 1.5), omega=1.0),
        FormationSpec.from_points([(1.0, 0.0), (0.0, 2.0), (-1.0, -0.5)], omega=0.0),
    ],
)
def test_errors_vanish_at_the_desired_formation(spec):
    target_position, target_velocity = np.array([0.7, -1.2]), np.array([0.3, 0.1])
    positions, velocities = at_formation(spec, 1.1, target_position, target_velocity)
    errors = formation_errors(positions[None], velocities[None], target_position[None], target_velocity[None], spec)
    for component in (errors.radial, errors.gap, errors.rate, errors.speed):
        np.testing.assert_allclose(component, 0.0, atol=1e-12)
    np.testing.assert_allclose(formation_error(errors, spec), 0.0, atol=1e-12)
    assert winding_number(errors.gap_next).tolist() == [1]


def test_radial_error_at_twice_the_radius_gives_error_one():
    spec = FormationSpec.regular_polygon(4, radius=1.5, omega=0.0)
    positions = 2.0 * spec.desired_points(0.0)
    errors = formation_errors(positions, np.zeros_like(positions), np.zeros(2), np.zeros(2), spec)
    np.testing.assert_allclose(errors.radial, 1.5)
    np.testing.assert_allclose(errors.gap, 0.0, atol=1e-12)
    # (ρ - R) / R = 1 for every agent, all other terms zero.
    assert formation_error(errors, spec) == pytest.approx(1.0)


def test_wound_ring_has_gap_error_of_one_mean_gap_and_winding_two():
    spec = FormationSpec.regular_polygon(3, radius=1.0, omega=0.0)
    angles = np.array([0.0, 4.0 * math.pi / 3.0, 8.0 * math.pi / 3.0])  # each agent a double gap ahead
    positions = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    errors = formation_errors(positions, np.zeros_like(positions), np.zeros(2), np.zeros(2), spec)
    np.testing.assert_allclose(errors.gap, 2.0 * math.pi / 3.0, atol=1e-12)
    assert formation_error(errors, spec) == pytest.approx(1.0)
    assert int(winding_number(errors.gap_next)) == 2


def test_rate_and_speed_errors_of_agents_at_rest_on_a_rotating_formation():
    spec = FormationSpec.regular_polygon(5, radius=2.0, omega=0.5)
    positions = spec.desired_points(0.0)
    errors = formation_errors(positions, np.zeros_like(positions), np.zeros(2), np.zeros(2), spec)
    np.testing.assert_allclose(errors.rate, -0.5)
    np.testing.assert_allclose(errors.speed, -1.0)  # |v̄| - |R Ω| = 0 - 1
    # w = max(|Ω|, 1) = 1: rate term 0.5², speed term (1 / (R w))² = 0.5².
    assert formation_error(errors, spec) == pytest.approx(math.sqrt(0.5))


def test_fast_formation_rate_term_is_relative_to_omega():
    spec = FormationSpec.regular_polygon(3, radius=1.0, omega=4.0)
    positions, velocities = at_formation(spec)
    errors = formation_errors(positions, 0.5 * velocities, np.zeros(2), np.zeros(2), spec)
    np.testing.assert_allclose(errors.rate, -2.0)
    np.testing.assert_allclose(errors.speed, -2.0)  # |v̄| = 2 against |R Ω| = 4
    # rate term (2 / 4)² = 0.25, speed term (2 / (1 * 4))² = 0.25.
    assert formation_error(errors, spec) == pytest.approx(math.sqrt(0.5))


def test_leading_dimensions_are_independent():
    spec = FormationSpec.concentric(4, (0.6, 1.5), omega=1.0)
    rng = np.random.default_rng(3)
    positions = rng.normal(size=(5, 3, 4, 2))
    velocities = rng.normal(size=(5, 3, 4, 2))
    targets = rng.normal(size=(5, 3, 2))
    target_velocities = rng.normal(size=(5, 3, 2))
    batched = formation_error(formation_errors(positions, velocities, targets, target_velocities, spec), spec)
    assert batched.shape == (5, 3)
    one = formation_error(formation_errors(positions[2], velocities[2], targets[2], target_velocities[2], spec), spec)
    np.testing.assert_allclose(batched[2], one)


def test_shape_mismatch_is_a_clear_error():
    spec = FormationSpec.regular_polygon(4)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4, 2\)"):
        formation_errors(np.zeros((2, 3, 2)), np.zeros((2, 3, 2)), np.zeros((2, 2)), np.zeros((2, 2)), spec)


def test_convergence_time_is_the_first_time_after_which_error_stays_below():
    times = np.arange(6) * 0.5
    errors = np.array([[1.0, 0.01, 1.0], [0.5, 0.01, 1.0], [0.01, 0.01, 1.0], [0.2, 0.01, 1.0], [0.01, 0.01, 0.01],
                       [0.01, 0.01, 1.0]])
    result = convergence_time(errors, times, tolerance=0.05)
    assert result[0] == pytest.approx(2.0)  # dipped at t=1 but came back above: counts from t=2
    assert result[1] == 0.0
    assert math.isnan(result[2])  # above at the end: never converged
    with pytest.raises(ValueError, match="tolerance"):
        convergence_time(errors, times, tolerance=0.0)


def test_distances_and_collisions_of_a_three_four_five_triangle():
    positions = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    distances = pairwise_distances(positions)
    np.testing.assert_allclose(distances, [[0, 3, 4], [3, 0, 5], [4, 5, 0]])
    assert minimum_distance(positions) == pytest.approx(3.0)
    assert int(collision_pairs(positions, 3.5)) == 1
    assert int(collision_pairs(positions, 4.5)) == 2
    assert int(collision_pairs(positions, 3.0)) == 0  # strictly closer than the radius


def test_minimum_distance_chunks_agree_with_brute_force():
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(7, 3, 9, 2))
    brute = pairwise_distances(positions) + np.eye(9) * 1e9
    np.testing.assert_allclose(minimum_distance(positions, chunk_size=2), brute.min(axis=(-1, -2)))


def test_control_effort_is_the_mean_squared_acceleration():
    actions = np.array([[[3.0, 4.0], [0.0, 0.0]], [[1.0, 0.0], [0.0, 1.0]]])
    np.testing.assert_allclose(control_effort(actions), [12.5, 1.0])


def test_episode_metrics_of_a_held_formation():
    spec = FormationSpec.from_points([(1.0, 0.0), (0.0, 2.0), (-1.0, -0.5)], omega=0.0)
    positions, velocities = at_formation(spec)
    steps = 10
    trajectory_positions = np.broadcast_to(positions, (steps + 1, 2, 3, 2))
    trajectory_velocities = np.broadcast_to(velocities, (steps + 1, 2, 3, 2))
    targets = np.zeros((steps + 1, 2, 2))
    actions = np.zeros((steps, 2, 3, 2))
    metrics = episode_metrics(trajectory_positions, trajectory_velocities, targets, targets, actions, spec, dt=0.1)
    np.testing.assert_allclose(metrics["formation_error"], 0.0, atol=1e-12)
    np.testing.assert_allclose(metrics["convergence_time"], 0.0)
    assert not metrics["collided"].any()
    expected_minimum = pairwise_distances(spec.desired_points(0.3))[np.triu_indices(3, 1)].min()
    np.testing.assert_allclose(metrics["min_distance"], expected_minimum)
    assert metrics["winding_number"].tolist() == [1, 1]
    np.testing.assert_allclose(metrics["control_effort"], 0.0)
