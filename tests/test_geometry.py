"""The geometry module's public functions against hand computations: Frenet rotations of
batched vectors, the gap wrapping at its edges, and every field of ``compute_geometry`` for
a batch of environments."""

import math

import numpy as np

from formation_marl.geometry import (
    TWO_PI,
    compute_geometry,
    from_frenet,
    to_frenet,
    wrap_angle_difference,
    wrap_gap,
)


def test_to_frenet_and_from_frenet_rotate_batched_vectors():
    rng = np.random.default_rng(0)
    # (B, N, 2) with B != N, so that a wrong stacking axis changes the shape.
    angles = rng.uniform(-math.pi, math.pi, size=(3, 5))
    heading = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    vectors = rng.normal(size=(3, 5, 2))
    frenet = to_frenet(vectors, heading)
    assert frenet.shape == (3, 5, 2)
    for b in range(3):
        for i in range(5):
            c, s = heading[b, i]
            # Components along the heading and along its 90° counter-clockwise turn.
            np.testing.assert_allclose(frenet[b, i], [c * vectors[b, i, 0] + s * vectors[b, i, 1],
                                                      -s * vectors[b, i, 0] + c * vectors[b, i, 1]], atol=1e-15)
    back = from_frenet(frenet, heading)
    assert back.shape == (3, 5, 2)
    np.testing.assert_allclose(back, vectors, atol=1e-14)
    # The Frenet x-axis itself is (1, 0) in its own frame, and (0, 1) maps to the heading turned 90°.
    np.testing.assert_allclose(to_frenet(heading, heading), np.broadcast_to([1.0, 0.0], (3, 5, 2)), atol=1e-15)
    turned = from_frenet(np.broadcast_to([0.0, 1.0], (3, 5, 2)), heading)
    np.testing.assert_allclose(turned, np.stack([-heading[..., 1], heading[..., 0]], axis=-1), atol=1e-15)


def test_wrap_gap_maps_to_zero_two_pi():
    values = np.array([0.0, 1.0, -1.0, TWO_PI, TWO_PI + 0.5, -TWO_PI - 0.25, 3 * TWO_PI + 2.0, -1e-17])
    expected = np.array([0.0, 1.0, TWO_PI - 1.0, 0.0, 0.5, TWO_PI - 0.25, 2.0, 0.0])
    np.testing.assert_allclose(wrap_gap(values), expected, rtol=0, atol=1e-12)
    # Exact on [0, 2π) and never 2π itself.
    inside = np.array([0.0, 1e-20, 0.3, 3.0, 6.28])
    np.testing.assert_array_equal(wrap_gap(inside), inside)
    assert wrap_gap(-1e-17) == 0.0 and wrap_gap(-1e-17) < TWO_PI


def test_wrap_angle_difference_at_its_edges():
    # Differences of two angles in (-π, π]: negative ones gain 2π, [0, 2π) is kept exactly.
    inside = np.array([0.0, 1e-20, 0.3, 1.0, 3.0, 2 * math.pi - 1e-9])
    np.testing.assert_array_equal(wrap_angle_difference(inside), inside)
    np.testing.assert_allclose(wrap_angle_difference(np.array([-0.5, -3.0])), [TWO_PI - 0.5, TWO_PI - 3.0], atol=1e-15)
    # A tiny negative difference rounds to exactly 2π after the turn is added; that is 0.
    assert wrap_angle_difference(np.array([-1e-17]))[0] == 0.0
    assert wrap_angle_difference(-1e-17) == 0.0
    # The dtype is kept.
    assert wrap_angle_difference(np.array([-0.5], dtype=np.float32)).dtype == np.float32


def test_compute_geometry_fields_for_a_batch():
    # Two environments of three agents about different targets; every field by hand.
    positions = np.array([[[2.0, 1.0], [0.0, 3.0], [-1.0, -1.0]], [[1.0, 1.0], [1.0, 2.5], [3.0, 1.0]]])
    velocities = np.array([[[0.0, 1.0], [-1.0, 0.5], [0.3, -0.2]], [[0.2, 0.2], [-0.5, 0.0], [0.0, 1.5]]])
    target_position = np.array([[1.0, 1.0], [2.0, 1.5]])
    target_velocity = np.array([[0.0, 0.0], [0.1, -0.1]])
    geometry = compute_geometry(positions, velocities, target_position, target_velocity)
    for b in range(2):
        relative = positions[b] - target_position[b]
        relative_velocity = velocities[b] - target_velocity[b]
        np.testing.assert_allclose(geometry.relative_position[b], relative)
        np.testing.assert_allclose(geometry.relative_velocity[b], relative_velocity)
        rho = np.sqrt((relative**2).sum(axis=1))
        np.testing.assert_allclose(geometry.distance[b], rho)
        np.testing.assert_allclose(geometry.heading[b], relative / rho[:, None])
        angles = np.array([math.atan2(y, x) for x, y in relative])
        np.testing.assert_allclose(geometry.angle[b], angles)
        rates = np.array([(x * w - y * u) / (x * x + y * y) for (x, y), (u, w) in zip(relative, relative_velocity)])
        np.testing.assert_allclose(geometry.angular_rate[b], rates)
        for i in range(3):
            following, preceding = (i + 1) % 3, (i - 1) % 3
            np.testing.assert_allclose(geometry.gap_next[b, i], (angles[following] - angles[i]) % TWO_PI)
            np.testing.assert_allclose(geometry.gap_prev[b, i], (angles[i] - angles[preceding]) % TWO_PI)
            np.testing.assert_allclose(geometry.gap_rate_next[b, i], rates[following] - rates[i])
            np.testing.assert_allclose(geometry.gap_rate_prev[b, i], rates[i] - rates[preceding])
    # The two environments differ in every field, so mixing them up shows.
    assert not np.allclose(geometry.gap_rate_next[0], geometry.gap_rate_next[1])


def test_compute_geometry_at_the_target_uses_the_documented_frame():
    positions = np.array([[[1.0, 1.0], [2.0, 1.0]]])
    velocities = np.array([[[0.5, 0.5], [0.0, 1.0]]])
    geometry = compute_geometry(positions, velocities, np.array([[1.0, 1.0]]), np.zeros((1, 2)))
    np.testing.assert_array_equal(geometry.heading[0, 0], [1.0, 0.0])
    assert geometry.distance[0, 0] == 0.0 and geometry.angular_rate[0, 0] == 0.0
    np.testing.assert_allclose(geometry.angular_rate[0, 1], 1.0)
