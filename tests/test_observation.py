"""Every observation field against the local information computed by hand (the table of
docs/environment.md, ## Observation space): vectors in the agent's Frenet frame (x-axis
along p̄_i, y-axis 90° counter-clockwise), the formation's own parameters, gaps and rates."""

import math
from pathlib import Path

import numpy as np
import pytest

import formation_marl as fm
from formation_marl.observation import OBSERVATION_FIELDS, WORLD_HEADING_FIELD, ObservationLayout
from formation_marl.spec import FormationSpec

TWO_PI = 2.0 * math.pi
SPEC = FormationSpec(R=[0.8, 1.5, 1.1, 2.0, 0.6], d=[0.9, 1.6, 1.2, 1.4, TWO_PI - 5.1], omega=-0.6)
TARGET = fm.CircleTarget(center=(0.5, 0.25), radius=0.9, angular_rate=0.8, phase=1.1)
RELATIVE = np.array([[1.0, 0.3], [0.2, 1.4], [-1.1, 0.6], [-0.7, -1.6], [0.5, -0.5]])
VELOCITIES = np.array([[0.3, 0.2], [-0.6, 0.1], [0.05, -0.7], [0.8, -0.2], [-0.3, 0.4]])


def target_state(time):
    angle = 0.8 * time + 1.1
    unit = np.array([math.cos(angle), math.sin(angle)])
    tangent = np.array([-math.sin(angle), math.cos(angle)])
    return np.array([0.5, 0.25]) + 0.9 * unit, 0.9 * 0.8 * tangent, -0.9 * 0.64 * unit


def frenet(vector, heading):
    """(radial, tangential) components of a world vector in the frame with x-axis ``heading``."""
    normal = np.array([-heading[1], heading[0]])
    return np.array([vector @ heading, vector @ normal])


def hand_observation(positions, velocities, time, agent):
    """Agent ``agent``'s observation fields by name, computed from world-frame states."""
    count = len(positions)
    target_position, target_velocity, target_acceleration = target_state(time)
    relative = positions - target_position
    relative_velocity = velocities - target_velocity
    rho = np.linalg.norm(relative, axis=1)
    angles = np.arctan2(relative[:, 1], relative[:, 0])
    rates = (relative[:, 0] * relative_velocity[:, 1] - relative[:, 1] * relative_velocity[:, 0]) / rho**2
    following, preceding = (agent + 1) % count, (agent - 1) % count
    heading = relative[agent] / rho[agent]
    gap_next = (angles[following] - angles[agent]) % TWO_PI
    gap_prev = (angles[agent] - angles[preceding]) % TWO_PI
    return {
        "target_distance": [rho[agent]],
        "target_velocity": frenet(relative_velocity[agent], heading),
        "target_acceleration": frenet(target_acceleration, heading),
        "next_position": frenet(positions[following] - positions[agent], heading),
        "next_velocity": frenet(velocities[following] - velocities[agent], heading),
        "prev_position": frenet(positions[preceding] - positions[agent], heading),
        "prev_velocity": frenet(velocities[preceding] - velocities[agent], heading),
        "desired_radius": [SPEC.R[agent]],
        "desired_gap_next": [SPEC.d[agent]],
        "desired_gap_prev": [SPEC.d[preceding]],
        "desired_rate": [SPEC.omega],
        "gap_next": [gap_next],
        "gap_prev": [gap_prev],
        "gap_rate_next": [rates[following] - rates[agent]],
        "gap_rate_prev": [rates[agent] - rates[preceding]],
        "radial_error": [rho[agent] - SPEC.R[agent]],
        "angular_rate": [rates[agent]],
        "world_heading": heading,
    }


@pytest.mark.parametrize("backend", ["auto", "numpy"])
@pytest.mark.parametrize("action_frame", ["frenet", "world"])
def test_every_observation_field_equals_the_local_information_by_hand(action_frame, backend):
    env = fm.parallel_env(formation=SPEC, target=TARGET, dt=0.1, action_frame=action_frame, backend=backend,
                          space_dtype="float64")  # the simulator's values, unrounded
    start_positions = RELATIVE + target_state(0.0)[0]
    observations, _ = env.reset(options={"positions": start_positions, "velocities": VELOCITIES})
    layout = env.unwrapped.layout
    names = [name for name, _, _ in layout.fields]
    assert names[-1] == "world_heading" if action_frame == "world" else "world_heading" not in names
    rng = np.random.default_rng(2)
    for step in range(3):
        positions, velocities = env.positions, env.velocities
        for index, agent in enumerate(env.possible_agents):
            expected = hand_observation(positions, velocities, step * 0.1, index)
            for name in names:
                np.testing.assert_allclose(
                    np.atleast_1d(layout.get(observations[agent], name)), expected[name], rtol=1e-10, atol=1e-12,
                    err_msg=f"{agent} {name} step {step}",
                )  # fmt: skip
        actions = {agent: rng.uniform(-1.0, 1.0, size=2) for agent in env.possible_agents}
        observations, *_ = env.step(actions)


def test_layout_offsets_sizes_and_markdown_table():
    layout = ObservationLayout.for_action_frame("frenet")
    assert layout.size == 23 and layout.fields == OBSERVATION_FIELDS
    # Offsets are the running sum of the sizes, in the documented order.
    sizes = [1, 2, 2, 2, 2, 2, 2, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    for (name, size, _), start, want in zip(OBSERVATION_FIELDS, starts, sizes):
        assert size == want
        assert layout[name] == slice(start, start + size), name
    world = ObservationLayout.for_action_frame("world")
    assert world.size == 25 and world["world_heading"] == slice(23, 25)
    assert world.fields[-1] == WORLD_HEADING_FIELD
    assert layout.field_columns == tuple(int(start) for start in starts)
    assert layout.field_columns._fields == tuple(name for name, _, _ in OBSERVATION_FIELDS)
    assert world.field_columns == layout.field_columns
    np.testing.assert_array_equal(layout.columns((("gap_next", 0), ("target_velocity", 1), ("desired_rate", 0))), [17, 2, 16])
    observations = np.arange(2 * 23, dtype=float).reshape(2, 23)
    np.testing.assert_array_equal(layout.get(observations, "gap_next"), [17.0, 40.0])
    np.testing.assert_array_equal(layout.get(observations, "next_position"), [[5.0, 6.0], [28.0, 29.0]])
    table = layout.markdown_table().splitlines()
    assert table[:2] == ["| index | field | size | meaning |", "|---|---|---|---|"]
    assert table[2] == "| 0 | `target_distance` | 1 | ρ_i = ‖p_i - p0‖ |"
    assert table[3] == "| 1:3 | `target_velocity` | 2 | v̄_i = v_i - v0 (radial, tangential) |"
    assert len(table) == 2 + 17
    with pytest.raises(KeyError, match=r"^\"unknown observation field 'nope'; fields: \['target_distance', "):
        layout["nope"]


def test_docs_observation_table_is_the_layout_table():
    with open(Path(__file__).resolve().parents[1] / "docs" / "environment.md", encoding="utf-8") as stream:
        docs = stream.read()
    for line in ObservationLayout.for_action_frame("frenet").markdown_table().splitlines()[2:]:
        assert line in docs, line
