"""``state()`` (the centralised critic's input) against the world-frame state built by hand:
``p̄`` (N·2), ``v̄`` (N·2), ``a0`` (2), ``R`` (N), ``d`` (N), ``Ω`` (1), relative to the target
(docs/environment.md, ``FormationSimulator.global_state``)."""

import math

import numpy as np
import pytest

import formation_marl as fm
from formation_marl.spec import FormationSpec

TWO_PI = 2.0 * math.pi
# R and d of different values (and different from each other) so that a swap shows.
SPEC = FormationSpec(R=[0.9, 1.4, 2.0], d=[1.1, 2.5, TWO_PI - 3.6], omega=-0.35)
TARGET = fm.CircleTarget(center=(1.0, -0.5), radius=1.2, angular_rate=0.6, phase=0.2)
DT = 0.05


def hand_state(positions, velocities, time):
    angle = 0.6 * time + 0.2
    target_position = np.array([1.0 + 1.2 * math.cos(angle), -0.5 + 1.2 * math.sin(angle)])
    target_velocity = 1.2 * 0.6 * np.array([-math.sin(angle), math.cos(angle)])
    target_acceleration = -1.2 * 0.36 * np.array([math.cos(angle), math.sin(angle)])
    return np.concatenate(
        [
            (positions - target_position).ravel(),  # agent_0 x, agent_0 y, agent_1 x, ...
            (velocities - target_velocity).ravel(),
            target_acceleration,
            [0.9, 1.4, 2.0],
            [1.1, 2.5, TWO_PI - 3.6],
            [-0.35],
        ]
    )


@pytest.mark.parametrize("backend", ["auto", "numpy"])
@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_state_is_the_world_frame_state_relative_to_the_target(backend, dtype):
    env = fm.parallel_env(formation=SPEC, target=TARGET, dt=DT, backend=backend, dtype=dtype, space_dtype=dtype)
    positions = np.array([[2.5, 0.0], [0.0, 1.5], [-0.5, -1.0]])
    velocities = np.array([[0.1, -0.2], [0.3, 0.4], [-0.5, 0.05]])
    env.reset(options={"positions": positions, "velocities": velocities})
    assert env.state_space.shape == (6 * 3 + 3,)
    rtol = 1e-12 if dtype == "float64" else 1e-6
    state = env.state()
    assert state.shape == (21,) and state.dtype == np.dtype(dtype)
    np.testing.assert_allclose(state, hand_state(positions, velocities, 0.0), rtol=rtol, atol=rtol)
    rng = np.random.default_rng(4)
    for step in range(1, 4):
        actions = {agent: rng.uniform(-2, 2, size=2) for agent in env.agents}
        env.step(actions)
        # The env's own world-frame positions are the state that state() must describe.
        expected = hand_state(env.positions.astype(float), env.velocities.astype(float), step * DT)
        np.testing.assert_allclose(env.state(), expected, rtol=rtol, atol=rtol)
        assert env.state_space.contains(env.state())


def test_batched_global_state_has_one_row_per_env():
    env = fm.batched_env(2, formation=SPEC, target=TARGET, dt=DT)
    positions = np.array([[[2.5, 0.0], [0.0, 1.5], [-0.5, -1.0]], [[1.0, 2.0], [-1.0, 0.3], [0.2, -2.0]]])
    velocities = np.zeros_like(positions)
    env.reset(options={"positions": positions, "velocities": velocities})
    state = env.global_state()
    assert state.shape == (2, 21)
    for row in range(2):
        np.testing.assert_allclose(state[row], hand_state(positions[row], velocities[row], 0.0), rtol=1e-12, atol=1e-14)
