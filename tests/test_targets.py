"""Target trajectories: each target's velocity and acceleration against finite differences
of its own position, its position against the closed form of its docstring, and the
scalar call against the batched ``evaluate``."""

import math

import numpy as np
import pytest

import formation_marl as fm
from formation_marl.targets import TARGET_PRESETS, CallableTarget, make_target

TARGETS = {
    "static default": fm.StaticTarget(),
    "static elsewhere": fm.StaticTarget(position=(1.5, -0.7)),
    "constant velocity default": fm.ConstantVelocityTarget(),
    "constant velocity": fm.ConstantVelocityTarget(start=(-1.0, 2.0), velocity=(0.3, -0.45)),
    "circle default": fm.CircleTarget(),
    "circle": fm.CircleTarget(center=(0.5, -1.0), radius=1.3, angular_rate=0.7, phase=0.3),
    "circle clockwise": fm.CircleTarget(center=(0.0, 2.0), radius=0.6, angular_rate=-1.1, phase=2.0),
    "figure eight default": fm.FigureEightTarget(),
    "figure eight": fm.FigureEightTarget(width=1.7, height=0.9, angular_rate=0.45),
}
TIMES = np.array([0.0, 0.37, 1.9, 4.2, 11.5, 27.0])


def position_at(target, times):
    return target.evaluate(np.asarray(times, dtype=float))[0]


@pytest.mark.parametrize("name", list(TARGETS))
def test_velocity_and_acceleration_are_the_derivatives_of_the_position(name):
    target = TARGETS[name]
    position, velocity, acceleration = target.evaluate(TIMES)
    assert position.shape == velocity.shape == acceleration.shape == (len(TIMES), 2)
    step = 1e-4
    ahead, behind = position_at(target, TIMES + step), position_at(target, TIMES - step)
    # Central differences: errors of order step² (|p'''| and |p''''| are below 1 here).
    np.testing.assert_allclose(velocity, (ahead - behind) / (2 * step), rtol=0, atol=1e-7)
    np.testing.assert_allclose(acceleration, (ahead - 2 * position + behind) / step**2, rtol=0, atol=2e-5)
    # The acceleration is also the derivative of the returned velocity.
    velocity_ahead = target.evaluate(TIMES + step)[1]
    velocity_behind = target.evaluate(TIMES - step)[1]
    np.testing.assert_allclose(acceleration, (velocity_ahead - velocity_behind) / (2 * step), rtol=0, atol=1e-7)


def test_positions_follow_the_documented_closed_forms():
    t = TIMES
    static = TARGETS["static elsewhere"]
    np.testing.assert_array_equal(position_at(static, t), np.tile([1.5, -0.7], (len(t), 1)))
    constant = TARGETS["constant velocity"]
    np.testing.assert_allclose(position_at(constant, t), np.stack([-1.0 + 0.3 * t, 2.0 - 0.45 * t], axis=1), atol=1e-12)
    circle = TARGETS["circle"]
    angle = 0.7 * t + 0.3
    np.testing.assert_allclose(
        position_at(circle, t), np.stack([0.5 + 1.3 * np.cos(angle), -1.0 + 1.3 * np.sin(angle)], axis=1), atol=1e-12
    )
    eight = TARGETS["figure eight"]
    np.testing.assert_allclose(
        position_at(eight, t), np.stack([1.7 * np.sin(0.45 * t), 0.5 * 0.9 * np.sin(0.9 * t)], axis=1), atol=1e-12
    )


def test_default_targets_match_the_documented_trajectories():
    t = TIMES
    # docs/environment.md: the moving target of paper-2/3, p0(t) = (2 sin(0.1 t), 0.5 sin(0.2 t)).
    np.testing.assert_allclose(
        position_at(fm.FigureEightTarget(), t), np.stack([2 * np.sin(0.1 * t), 0.5 * np.sin(0.2 * t)], axis=1), atol=1e-12
    )
    # The default circle starts at its lowest point (phase -π/2) and turns counter-clockwise.
    start, velocity, acceleration = fm.CircleTarget()(0.0)
    np.testing.assert_allclose(start, [0.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(velocity, [0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(acceleration, [0.0, 0.02], atol=1e-12)
    np.testing.assert_allclose(fm.ConstantVelocityTarget()(2.0)[0], [0.4, 0.2], atol=1e-12)
    np.testing.assert_array_equal(fm.StaticTarget()(5.0)[0], [0.0, 0.0])


def test_circle_acceleration_points_to_the_center():
    # Uniform circular motion: a = -w² (p - center), |v| = r |w|.
    target = TARGETS["circle clockwise"]
    position, velocity, acceleration = target.evaluate(TIMES)
    np.testing.assert_allclose(acceleration, -(1.1**2) * (position - np.array([0.0, 2.0])), atol=1e-12)
    np.testing.assert_allclose(np.hypot(*velocity.T), 0.6 * 1.1, atol=1e-12)
    # Clockwise: the cross product of (p - center) and v is negative.
    relative = position - np.array([0.0, 2.0])
    assert np.all(relative[:, 0] * velocity[:, 1] - relative[:, 1] * velocity[:, 0] < 0)


@pytest.mark.parametrize("name", list(TARGETS))
def test_scalar_call_equals_the_batched_evaluate(name):
    target = TARGETS[name]
    batched = target.evaluate(TIMES)
    for row, time in enumerate(TIMES):
        single = target(time)
        assert all(part.shape == (2,) for part in single)
        for part, full in zip(single, batched):
            np.testing.assert_array_equal(part, full[row])


def test_callable_target_passes_values_through_for_repeated_and_unsorted_times():
    def trajectory(time):
        return (time, -time), (2 * time, 1.0), (0.5, 3 * time)

    target = make_target(trajectory)
    assert isinstance(target, CallableTarget)
    times = np.array([2.0, 0.5, 2.0, 1.0, 0.5])
    position, velocity, acceleration = target.evaluate(times)
    np.testing.assert_array_equal(position, np.stack([times, -times], axis=1))
    np.testing.assert_array_equal(velocity, np.stack([2 * times, np.ones_like(times)], axis=1))
    np.testing.assert_array_equal(acceleration, np.stack([np.full_like(times, 0.5), 3 * times], axis=1))
    np.testing.assert_array_equal(target(1.5)[0], [1.5, -1.5])


def test_make_target_presets():
    assert set(TARGET_PRESETS) == {"static", "constant-velocity", "circle", "figure-eight"}
    assert make_target("static") == fm.StaticTarget()
    assert make_target("constant-velocity") == fm.ConstantVelocityTarget()
    assert make_target("circle") == fm.CircleTarget()
    assert make_target("figure-eight") == fm.FigureEightTarget()
    target = fm.CircleTarget(radius=3.0)
    assert make_target(target) is target


@pytest.mark.parametrize("name", ["circle", "figure eight", "constant velocity"])
def test_the_env_target_follows_the_trajectory_exactly(name):
    target = TARGETS[name]
    env = fm.parallel_env(formation="paper-1", target=target, dt=0.05)
    env.reset(seed=0)
    for step in range(1, 6):
        env.step({agent: np.zeros(2) for agent in env.agents})
        expected = target(step * 0.05)
        for part, want in zip(env.target_state, expected):
            np.testing.assert_allclose(part, want, atol=1e-13)
    assert math.isclose(env.time, 0.25)


def test_targets_with_integer_parameters_and_times_give_float64_states():
    integer_times = np.arange(4)
    for target in (fm.StaticTarget(position=(1, 2)), fm.ConstantVelocityTarget(start=(1, -1), velocity=(2, 3)),
                   fm.CircleTarget(center=(1, 1), radius=2, angular_rate=1, phase=0), fm.FigureEightTarget(2, 1, 1),
                   make_target(lambda t: ((1, 2), (0, 0), (0, 0)))):  # fmt: skip
        for part in target.evaluate(integer_times):
            assert part.dtype == np.float64 and part.shape == (4, 2), target
    position = fm.ConstantVelocityTarget(start=(1, -1), velocity=(2, 3)).evaluate(integer_times)[0]
    np.testing.assert_array_equal(position, [[1, -1], [3, 2], [5, 5], [7, 8]])


@pytest.mark.parametrize(
    "returned, message",
    [
        (((0.0, 0.0), (0.0, 0.0)), "target: callable must return (position, velocity, acceleration), got ((0.0, 0.0), (0.0, 0.0))"),
        (None, "target: callable must return (position, velocity, acceleration), got None"),
        (("ab", (0.0, 0.0), (0.0, 0.0)), "target: position must be a pair of numbers, got 'ab' at t=0.5"),
        (((0.0, 0.0), (1.0, 2.0, 3.0), (0.0, 0.0)), "target: velocity must have shape (2,), got (3,) at t=0.5"),
        (((0.0, 0.0), (0.0, 0.0), (0.0, math.inf)), "target: acceleration must be finite, got [0.0, inf] at t=0.5"),
        (((math.nan, 0.0), (0.0, 0.0), (0.0, 0.0)), "target: position must be finite, got [nan, 0.0] at t=0.5"),
        (((0.0, 0.0), [[1.0], [2.0]], (0.0, 0.0)), "target: velocity must have shape (2,), got (2, 1) at t=0.5"),
        (((0.0, 0.0), (0.0, 0.0), "xy"), "target: acceleration must be a pair of numbers, got 'xy' at t=0.5"),
    ],
)
def test_callable_target_errors_name_the_component_and_the_time(returned, message):
    target = make_target(lambda t: returned)
    with pytest.raises(ValueError) as raised:
        target(0.5)
    assert str(raised.value) == message


def test_make_target_rejects_other_objects_and_unknown_presets():
    with pytest.raises(TypeError) as raised:
        make_target(3)
    assert str(raised.value) == "target must be a preset name, a Target or a callable t -> (p, v, a), got 3"
    with pytest.raises(ValueError) as raised:
        make_target("spiral")
    assert str(raised.value) == (
        "target: unknown preset 'spiral'; known presets: ['circle', 'constant-velocity', 'figure-eight', 'static']"
    )


@pytest.mark.parametrize("name", list(TARGETS))
def test_float32_times_give_the_float64_states_of_the_same_times(name):
    target = TARGETS[name]
    narrow = TIMES.astype(np.float32)
    for got, want in zip(target.evaluate(narrow), target.evaluate(narrow.astype(np.float64))):
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, want, rtol=1e-15, atol=1e-15)
