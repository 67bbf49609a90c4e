"""Metric values away from the formation, on a small random rollout with several leading
dimensions, against loops written here from the definitions of formation_marl.metrics'
module docstring (the per-episode summaries of ``episode_metrics`` included)."""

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

TWO_PI = 2.0 * math.pi
SPEC = FormationSpec(R=[1.0, 1.5, 0.8], d=[2.0, 2.5, TWO_PI - 4.5], omega=0.5)
STEPS, EPISODES, AGENTS = 6, 2, 3
DT = 0.25


def make_rollout(seed=0):
    """(T + 1, B, N, 2) positions and velocities, targets (T + 1, B, 2), actions (T, B, N, 2).

    Agents stay in counter-clockwise order (winding 1) until the last recorded step of
    episode 0, where agents 1 and 2 swap places (winding 2)."""
    rng = np.random.default_rng(seed)
    targets = rng.normal(scale=0.3, size=(STEPS + 1, EPISODES, 2))
    target_velocities = rng.normal(scale=0.2, size=(STEPS + 1, EPISODES, 2))
    base = np.array([0.2, 2.3, 4.4])
    angles = base + rng.uniform(-0.3, 0.3, size=(STEPS + 1, EPISODES, AGENTS))
    angles[-1, 0] = [0.1, 4.2, 2.1]  # ring 0 -> 1 -> 2 turns twice around the target
    radii = rng.uniform(0.6, 1.8, size=(STEPS + 1, EPISODES, AGENTS))
    relative = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=-1)
    positions = relative + targets[:, :, None, :]
    velocities = rng.normal(scale=0.6, size=(STEPS + 1, EPISODES, AGENTS, 2))
    actions = rng.normal(scale=2.0, size=(STEPS, EPISODES, AGENTS, 2))
    return positions, velocities, targets, target_velocities, actions


def hand_errors(positions, velocities, targets, target_velocities):
    """(radial, gap, rate, speed, gap_next) of each step, episode and agent, by loops."""
    shape = positions.shape[:-1]
    radial, gap, rate, speed, gap_next = (np.empty(shape) for _ in range(5))
    for index in np.ndindex(*shape[:-1]):
        relative = positions[index] - targets[index]
        relative_velocity = velocities[index] - target_velocities[index]
        angles = [math.atan2(y, x) for x, y in relative]
        for i in range(AGENTS):
            x, y = relative[i]
            u, w = relative_velocity[i]
            rho = math.hypot(x, y)
            gap_next[index + (i,)] = (angles[(i + 1) % AGENTS] - angles[i]) % TWO_PI
            radial[index + (i,)] = rho - SPEC.R[i]
            gap[index + (i,)] = gap_next[index + (i,)] - SPEC.d[i]
            rate[index + (i,)] = (x * w - y * u) / rho**2 - SPEC.omega
            speed[index + (i,)] = math.hypot(u, w) - abs(SPEC.R[i] * SPEC.omega)
    return radial, gap, rate, speed, gap_next


def hand_formation_error(radial, gap, rate, speed):
    scale = max(abs(SPEC.omega), 1.0)
    mean_gap = TWO_PI / AGENTS
    terms = (radial / SPEC.R) ** 2 + (gap / mean_gap) ** 2 + (rate / scale) ** 2 + (speed / (SPEC.R * scale)) ** 2
    return np.sqrt(terms.mean(axis=-1))


def hand_min_distance(positions):
    """(T + 1, B): the smallest distance between two agents."""
    result = np.empty(positions.shape[:2])
    for t, b in np.ndindex(*positions.shape[:2]):
        result[t, b] = min(
            float(np.hypot(*(positions[t, b, i] - positions[t, b, j]))) for i in range(AGENTS) for j in range(i + 1, AGENTS)
        )
    return result


def hand_convergence_time(errors, tolerance):
    """First time after which the error stays <= tolerance, per column; NaN when the last is above."""
    result = np.full(errors.shape[1], np.nan)
    for b in range(errors.shape[1]):
        for k in range(errors.shape[0]):
            if all(errors[j, b] <= tolerance for j in range(k, errors.shape[0])):
                result[b] = k * DT
                break
    return result


def test_formation_errors_and_error_away_from_the_formation():
    positions, velocities, targets, target_velocities, _ = make_rollout()
    errors = formation_errors(positions, velocities, targets, target_velocities, SPEC)
    expected = hand_errors(positions, velocities, targets, target_velocities)
    for name, got, want in zip(("radial", "gap", "rate", "speed", "gap_next"), errors, expected):
        assert got.shape == (STEPS + 1, EPISODES, AGENTS)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=name)
    error = formation_error(errors, SPEC)
    np.testing.assert_allclose(error, hand_formation_error(*expected[:4]), rtol=1e-12)
    # Negative gap errors (the state is off the formation both ways): an odd power would show.
    assert (expected[1] < -0.1).any() and (expected[1] > 0.1).any()


def test_metrics_of_float32_states_are_computed_in_float64():
    positions, velocities, targets, target_velocities, actions = make_rollout(1)
    narrow = [array.astype(np.float32) for array in (positions, velocities, targets, target_velocities)]
    wide = [array.astype(np.float64) for array in narrow]
    for got, want in zip(formation_errors(*narrow, SPEC), formation_errors(*wide, SPEC)):
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    for function in (pairwise_distances, minimum_distance):
        got, want = function(narrow[0]), function(wide[0])
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, want, rtol=1e-14)
    got = control_effort(actions.astype(np.float32))
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, control_effort(actions.astype(np.float32).astype(np.float64)), rtol=1e-14)


@pytest.mark.parametrize("final_fraction", [0.1, 0.5])
def test_episode_metrics_summaries_by_hand(final_fraction):
    positions, velocities, targets, target_velocities, actions = make_rollout()
    radial, gap, rate, speed, gap_next = hand_errors(positions, velocities, targets, target_velocities)
    step_errors = hand_formation_error(radial, gap, rate, speed)  # (T + 1, B)
    # A tolerance that episode 0's errors reach from step 3 on (the largest of them equals it:
    # "at or below"), and a safety radius equal to the closest approach of episode 1 (not a
    # collision: the rule is "closer than").
    tolerance = float(step_errors[3:, 0].max())
    distances = hand_min_distance(positions)
    safety_radius = float(distances[:, 1].min())
    metrics = episode_metrics(
        positions, velocities, targets, target_velocities, actions, SPEC, DT,
        tolerance=tolerance, safety_radius=safety_radius, final_fraction=final_fraction,
    )  # fmt: skip
    final_steps = max(1, math.ceil(final_fraction * STEPS))
    assert final_steps == (1 if final_fraction == 0.1 else 3)
    expected = {
        "formation_error": step_errors[1:].mean(axis=0),
        "final_error": step_errors[-final_steps:].mean(axis=0),
        "convergence_time": hand_convergence_time(step_errors, tolerance),
        "min_distance": distances.min(axis=0),
        "collided": distances.min(axis=0) < safety_radius,
        "control_effort": np.array([np.mean([np.mean([actions[t, b, i] @ actions[t, b, i] for i in range(AGENTS)])
                                             for t in range(STEPS)]) for b in range(EPISODES)]),
        "winding_number": np.array([2, 1]),
        "radial_error": np.abs(radial[1:]).mean(axis=(0, 2)),
        "gap_error": np.abs(gap[1:]).mean(axis=(0, 2)),
        "rate_error": np.abs(rate[1:]).mean(axis=(0, 2)),
        "speed_error": np.abs(speed[1:]).mean(axis=(0, 2)),
    }  # fmt: skip
    assert set(metrics) == set(expected)
    for key, want in expected.items():
        assert metrics[key].shape == (EPISODES,), key
        np.testing.assert_allclose(metrics[key], want, rtol=1e-12, err_msg=key)
    assert metrics["collided"].dtype == bool and metrics["winding_number"].dtype == np.int64
    # The winding number is the final step's: the earlier steps of episode 0 are not wound.
    assert np.all(np.rint(gap_next[:-1, 0].sum(axis=-1) / TWO_PI) == 1)
    # The convergence time is defined for episode 0 and differs between the episodes' errors.
    assert math.isfinite(metrics["convergence_time"][0])
    # Passing the precomputed errors gives the same summaries.
    again = episode_metrics(positions, velocities, targets, target_velocities, actions, SPEC, DT, tolerance=tolerance,
                            safety_radius=safety_radius, final_fraction=final_fraction, step_errors=step_errors)  # fmt: skip
    for key in expected:
        np.testing.assert_allclose(again[key], metrics[key], rtol=1e-12, err_msg=key)


def test_episode_metrics_defaults():
    positions, velocities, targets, target_velocities, actions = make_rollout(2)
    step_errors = hand_formation_error(*hand_errors(positions, velocities, targets, target_velocities)[:4])
    distances = hand_min_distance(positions)
    metrics = episode_metrics(positions, velocities, targets, target_velocities, actions, SPEC, DT)
    # tolerance 0.05 (never reached here), safety radius 0.05, final error over ceil(0.1 T) = 1 step.
    assert np.all(step_errors[-1] > 0.05)
    np.testing.assert_array_equal(metrics["convergence_time"], [np.nan, np.nan])
    np.testing.assert_array_equal(metrics["collided"], distances.min(axis=0) < 0.05)
    np.testing.assert_allclose(metrics["final_error"], step_errors[-1], rtol=1e-12)
    # A rollout whose errors end below 0.05 converges; one pair at 0.04 is a collision.
    converged = episode_metrics(positions, velocities, targets, target_velocities, actions, SPEC, DT, step_errors=np.full((STEPS + 1, 2), 0.049))
    np.testing.assert_array_equal(converged["convergence_time"], [0.0, 0.0])
    close = positions.copy()
    close[3, 1, 1] = close[3, 1, 0] + [0.04, 0.0]
    close[2, 0, 1] = close[2, 0, 0] + [0.0, 0.5]
    assert hand_min_distance(close).min(axis=0)[0] == pytest.approx(0.5)
    np.testing.assert_array_equal(episode_metrics(close, velocities, targets, target_velocities, actions, SPEC, DT)["collided"], [False, True])
    # Recorded step k is at time k·dt: converging at steps 2 and 1.
    errors = np.array([[0.9, 0.9], [0.5, 0.04], [0.04, 0.03], [0.03, 0.02], [0.02, 0.01], [0.01, 0.01], [0.01, 0.0]])
    timed = episode_metrics(positions, velocities, targets, target_velocities, actions, SPEC, DT, step_errors=errors)
    np.testing.assert_allclose(timed["convergence_time"], [2 * DT, DT])


def test_episode_metrics_needs_a_step():
    positions, velocities, targets, target_velocities, actions = make_rollout()
    with pytest.raises(ValueError) as raised:
        episode_metrics(positions[:1], velocities[:1], targets[:1], target_velocities[:1], actions[:0], SPEC, DT)
    assert str(raised.value) == "episode_metrics needs at least one step"
    # One step is enough.
    one = episode_metrics(positions[:2], velocities[:2], targets[:2], target_velocities[:2], actions[:1], SPEC, DT)
    assert one["formation_error"].shape == (EPISODES,)


def test_convergence_time_edges():
    times = np.arange(5) * DT
    errors = np.array([[0.9, 0.5, 0.2], [0.3, 0.5, 0.9], [0.2, 0.1, 0.2], [0.25, 0.2, 0.2], [0.2, 0.2, 0.2]])
    # Column 0 at the tolerance from step 1 on (<= counts), column 1 from step 2, column 2 from 2.
    np.testing.assert_allclose(convergence_time(errors, times, 0.3), [DT, 2 * DT, 2 * DT])
    np.testing.assert_allclose(convergence_time(errors, times, 0.25), [2 * DT, 2 * DT, 2 * DT])
    np.testing.assert_array_equal(convergence_time(errors, times, 0.15), [np.nan, np.nan, np.nan])
    # float32 errors are compared with the tolerance in float64: float32(0.1) is above 0.1.
    narrow = np.array([[0.5], [np.float32(0.1)]], dtype=np.float32)
    np.testing.assert_array_equal(convergence_time(narrow, times[:2], 0.1), [np.nan])
    np.testing.assert_array_equal(convergence_time(narrow, times[:2], float(np.float32(0.1))), [DT])
    with pytest.raises(ValueError) as raised:
        convergence_time(errors, times[:4], 0.3)
    assert str(raised.value) == "times must have shape (5,), got (4,)"
    with pytest.raises(ValueError) as raised:
        convergence_time(errors, times, 0.0)
    assert str(raised.value) == "tolerance must be > 0, got 0.0"


@pytest.mark.parametrize("chunk_size", [1, 2, 256])
def test_pair_metrics_over_leading_dimensions_and_chunks(chunk_size):
    positions = make_rollout(3)[0]  # (T + 1, B, N, 2)
    distances = hand_min_distance(positions)
    got = minimum_distance(positions, chunk_size=chunk_size)
    assert got.shape == (STEPS + 1, EPISODES)
    np.testing.assert_allclose(got, distances, rtol=1e-14)
    radius = float(np.median(distances))
    counts = np.array([[sum(np.hypot(*(positions[t, b, i] - positions[t, b, j])) < radius
                            for i in range(AGENTS) for j in range(i + 1, AGENTS)) for b in range(EPISODES)]
                       for t in range(STEPS + 1)])  # fmt: skip
    pairs = collision_pairs(positions, radius, chunk_size=chunk_size)
    assert pairs.shape == (STEPS + 1, EPISODES) and pairs.dtype == np.int64
    np.testing.assert_array_equal(pairs, counts)
    assert counts.max() >= 1 and counts.min() == 0
    full = pairwise_distances(positions)
    assert full.shape == (STEPS + 1, EPISODES, AGENTS, AGENTS)
    np.testing.assert_allclose(full[2, 1, 0, 2], np.hypot(*(positions[2, 1, 0] - positions[2, 1, 2])), rtol=1e-15)
    np.testing.assert_array_equal(np.diagonal(full, axis1=-2, axis2=-1), 0.0)


def test_collision_pairs_of_float32_positions_are_measured_in_float64():
    # Two agents float32(0.1) apart: 0.10000000149 in float64, closer than 0.1000000018
    # (which float32 would round to float32(0.1), and so count no collision).
    positions = np.array([[[0.0, 0.0], [0.1, 0.0], [1.0, 1.0]]], dtype=np.float32)
    assert float(positions[0, 1, 0]) < 0.1000000018 and np.float32(0.1000000018) == positions[0, 1, 0]
    np.testing.assert_array_equal(collision_pairs(positions, 0.1000000018), [1])
    np.testing.assert_array_equal(collision_pairs(positions, 0.1), [0])


def test_control_effort_and_winding_number_shapes():
    actions = make_rollout()[4]  # (T, B, N, 2)
    effort = control_effort(actions)
    assert effort.shape == (STEPS, EPISODES)
    np.testing.assert_allclose(effort[4, 1], np.mean([actions[4, 1, i] @ actions[4, 1, i] for i in range(AGENTS)]), rtol=1e-14)
    winding = winding_number(np.array([[2.0, 2.0, TWO_PI - 4.0], [4.0, 4.0, 4 * math.pi - 8.0]]))
    assert winding.dtype == np.int64
    np.testing.assert_array_equal(winding, [1, 2])
