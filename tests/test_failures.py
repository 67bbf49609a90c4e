"""Failing agents (EnvConfig.agent_failures): the agent leaves env.agents and the ring, its
neighbours relink with the summed desired gap, it vanishes or drifts; every adapter."""

import math

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test

import formation_marl as fm
from baselines.policies import LimitCycleExpert
from formation_marl.failures import failure_steps, ring_links, surviving_formation
from formation_marl.geometry import to_frenet

FAILURES = [(0.5, 1), (0.5, 4)]  # step 10 at dt = 0.05


def test_failure_time_is_the_first_step_at_or_after_it():
    assert failure_steps([(10.0, 2), (0.01, 0), (0.26, 3)], 0.05) == [(200, 2), (1, 0), (6, 3)]


def test_ring_links_relink_around_failed_agents_and_gaps_sum_to_two_pi():
    gaps = np.arange(1.0, 7.0) * 2 * np.pi / 21
    active = np.array([[True, False, True, True, False, True], [True] * 6])
    links = ring_links(active, gaps)
    np.testing.assert_array_equal(links.successor[0, active[0]], [2, 3, 5, 0])
    np.testing.assert_array_equal(links.predecessor[0, active[0]], [5, 0, 2, 3])
    np.testing.assert_allclose(links.gaps[0, active[0]], [gaps[0] + gaps[1], gaps[2], gaps[3] + gaps[4], gaps[5]])
    assert links.gaps[0].sum() == pytest.approx(2 * np.pi, abs=1e-12)
    np.testing.assert_array_equal(links.gaps[1], gaps)
    np.testing.assert_array_equal(links.successor[1], (np.arange(6) + 1) % 6)
    running, spec = surviving_formation(fm.FormationSpec(R=np.ones(6), d=gaps, omega=0.1), [1, 4])
    np.testing.assert_array_equal(running, [0, 2, 3, 5])
    assert spec.d.sum() == pytest.approx(2 * np.pi, abs=1e-12)


@pytest.mark.parametrize("mode", ["vanish", "drift"])
def test_after_a_failure_the_agent_is_gone_from_agents_and_every_neighbour_field(mode):
    env = fm.parallel_env(formation="paper-2", agent_failures=FAILURES, failed_agents=mode, space_dtype="float64")
    observations, _ = env.reset(seed=2)
    expert = LimitCycleExpert(env)
    for step in range(1, 16):
        before = env.positions
        running_observations = {agent: observations[agent] for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(expert.act(running_observations))
        if step < 10:
            assert env.agents == env.possible_agents
            continue
        if step == 10:
            assert terminations["agent_1"] and terminations["agent_4"]
            assert infos["agent_1"]["termination"] == fm.TerminationCause.FAILED
            assert not any(terminations[agent] for agent in ("agent_0", "agent_2", "agent_3", "agent_5"))
        else:
            assert set(observations) == {"agent_0", "agent_2", "agent_3", "agent_5"}
            if mode == "vanish":
                np.testing.assert_array_equal(env.positions[[1, 4]], before[[1, 4]])
        assert env.agents == ["agent_0", "agent_2", "agent_3", "agent_5"]
        layout = env.layout
        target_position, target_velocity, _ = env.target_state
        relative = env.positions - target_position
        running = [0, 2, 3, 5]
        successor = {0: 2, 2: 3, 3: 5, 5: 0}
        predecessor = {value: key for key, value in successor.items()}
        desired = 0.0
        for agent in running:
            observation = observations[f"agent_{agent}"]
            heading = relative[agent] / np.linalg.norm(relative[agent])
            for field, neighbour in (("next_position", successor[agent]), ("prev_position", predecessor[agent])):
                expected = to_frenet((relative[neighbour] - relative[agent])[None], heading[None])[0]
                np.testing.assert_allclose(layout.get(observation, field), expected, atol=1e-12, err_msg=field)
            gap = (math.atan2(*relative[successor[agent]][::-1]) - math.atan2(*relative[agent][::-1])) % (2 * np.pi)
            assert layout.get(observation, "gap_next") == pytest.approx(gap, abs=1e-12)
            desired += layout.get(observation, "desired_gap_next")
        assert desired == pytest.approx(2 * np.pi, abs=1e-12)


def test_a_drifting_agent_moves_on_with_zero_action():
    env = fm.batched_env(1, agent_failures=[(0.1, 3)], failed_agents="drift", action_frame="world")
    env.reset(seed=0)
    actions = np.ones((1, 6, 2))
    for _ in range(2):
        env.step(actions)
    position, velocity = env.positions[0, 3].copy(), env.velocities[0, 3].copy()
    for _ in range(5):
        observations, rewards, _, _, infos = env.step(actions)
    np.testing.assert_allclose(env.velocities[0, 3], velocity, atol=1e-15)
    np.testing.assert_allclose(env.positions[0, 3], position + 5 * env.config.dt * velocity, atol=1e-12)
    assert rewards[0, 3] == 0.0 and infos["radial_error"][0, 3] == 0.0
    assert not infos["active"][0, 3]


@pytest.mark.parametrize("mode", ["vanish", "drift"])
def test_pettingzoo_api_tests_pass_with_agents_leaving(mode):
    config = dict(agent_failures=[(0.3, 0), (0.6, 3), (0.6, 5)], failed_agents=mode, max_steps=40)
    parallel_api_test(fm.parallel_env(**config), num_cycles=60)
    api_test(fm.env(**config), num_cycles=60)


def test_sb3_rows_are_kept_done_once_and_masked():
    venv = fm.sb3_vec_env(2, agent_failures=[(0.5, 1)], max_steps=30)
    venv.reset()
    assert venv.num_envs == 12
    for step in range(1, 31):
        observations, rewards, dones, infos = venv.step(np.zeros((12, 2)))
        assert observations.shape[0] == 12
        if step == 10:
            np.testing.assert_array_equal(np.flatnonzero(dones), [1, 7])
            assert infos[1]["failed"] and "terminal_observation" in infos[1]
        elif step < 30:
            assert not dones.any()
        if 10 <= step < 30:
            np.testing.assert_array_equal(np.flatnonzero(~venv.active_rows), [1, 7])
            assert rewards[1] == 0.0 and rewards[7] == 0.0
    assert dones.all() and venv.active_rows.all()  # the time limit resets every environment


def test_failures_reset_with_the_episode_and_resume_from_state():
    env = fm.batched_env(2, agent_failures=[(0.2, 2)], max_steps=10)
    env.reset(seed=1)
    zeros = np.zeros((2, 6, 2))
    for _ in range(6):
        _, _, _, _, infos = env.step(zeros)
    assert not infos["active"][:, 2].any()
    saved = env.get_state()
    resumed = fm.batched_env(2, agent_failures=[(0.2, 2)], max_steps=10)
    resumed.set_state(saved)
    for _ in range(8):
        expected = env.step(zeros)
        result = resumed.step(zeros)
        np.testing.assert_array_equal(result[0], expected[0])
    assert expected[4]["active"][:, 2].all() or env.steps.min() >= 4
