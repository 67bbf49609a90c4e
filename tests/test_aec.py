"""The AEC view (``formation_marl.env``) against the parallel env: under the same seed and
the same actions, every observation, reward, flag, info and state is equal, step by step,
up to the episode's end (truncation and termination)."""

import numpy as np
import pytest

import formation_marl as fm


def actions_for(step, agents, rng_seed, scale):
    rng = np.random.default_rng([rng_seed, step])
    return {agent: rng.uniform(-scale, scale, size=2) for agent in agents}


def assert_same_info(aec_info, parallel_info):
    assert aec_info.keys() == parallel_info.keys()
    for key in parallel_info:
        assert aec_info[key] == parallel_info[key], key


def run_both(config, seed, scale, push_out=False):
    """Step an AEC and a parallel env side by side; returns (steps taken, how the episode ended)."""
    parallel = fm.parallel_env(**config)
    aec = fm.env(**config)
    parallel_observations, parallel_infos = parallel.reset(seed=seed)
    aec.reset(seed=seed)
    assert aec.possible_agents == parallel.possible_agents
    np.testing.assert_array_equal(aec.unwrapped.positions, parallel.positions)
    np.testing.assert_array_equal(aec.state(), parallel.state())
    rewards = dict.fromkeys(parallel.possible_agents, 0.0)
    terminations = dict.fromkeys(parallel.possible_agents, False)
    truncations = dict.fromkeys(parallel.possible_agents, False)
    step = 0
    while parallel.agents:
        actions = actions_for(step, parallel.agents, seed, scale)
        if push_out:
            # Straight out from the target, at the box: the bound is left in a few steps.
            actions = {agent: np.array([scale, 0.0]) for agent in parallel.agents}
        assert aec.agents == parallel.agents
        for agent in parallel.agents:
            assert aec.agent_selection == agent
            observation, reward, terminated, truncated, info = aec.last()
            np.testing.assert_array_equal(observation, parallel_observations[agent])
            np.testing.assert_array_equal(aec.observe(agent), parallel_observations[agent])
            assert reward == rewards[agent]
            assert terminated == terminations[agent] and truncated == truncations[agent]
            assert_same_info(info, parallel_infos[agent])
            aec.step(actions[agent])
        parallel_observations, rewards, terminations, truncations, parallel_infos = parallel.step(actions)
        step += 1
        # After the last agent acts the AEC env has taken the same parallel step.
        np.testing.assert_array_equal(aec.unwrapped.positions, parallel.positions)
        np.testing.assert_array_equal(aec.unwrapped.velocities, parallel.velocities)
        np.testing.assert_array_equal(aec.state(), parallel.state())
        assert aec.unwrapped.time == parallel.time
        for agent in parallel.possible_agents:
            assert aec.rewards[agent] == rewards[agent]
            assert aec.terminations[agent] == terminations[agent]
            assert aec.truncations[agent] == truncations[agent]
    # The episode is over: the AEC env reports the last step to each agent, then drops it.
    for agent in parallel.possible_agents:
        observation, reward, terminated, truncated, info = aec.last()
        assert aec.agent_selection == agent
        np.testing.assert_array_equal(observation, parallel_observations[agent])
        assert reward == rewards[agent]
        assert (terminated, truncated) == (terminations[agent], truncations[agent])
        assert terminated or truncated
        assert_same_info(info, parallel_infos[agent])
        aec.step(None)
    assert aec.agents == []
    ended = "terminated" if all(terminations.values()) else "truncated" if all(truncations.values()) else "?"
    return step, ended


@pytest.mark.parametrize(
    "config",
    [
        dict(formation="paper-1", target="static", max_steps=30),
        dict(formation="paper-2", target="figure-eight", reward="team", max_steps=25),
        dict(formation="paper-3", target="circle", action_frame="world", reward="imitation", max_steps=20),
    ],
    ids=["paper-1 local", "paper-2 team", "paper-3 imitation world"],
)
def test_aec_and_parallel_trajectories_are_equal_to_truncation(config):
    steps, ended = run_both(config, seed=7, scale=3.0)
    assert (steps, ended) == (config["max_steps"], "truncated")


def test_aec_and_parallel_trajectories_are_equal_to_termination():
    config = dict(formation="paper-1", bound=4.0, max_steps=500)
    steps, ended = run_both(config, seed=3, scale=20.0, push_out=True)
    assert ended == "terminated" and steps < 500


def test_aec_reset_with_a_seed_repeats_the_episode():
    aec = fm.env(formation="paper-2", max_steps=5)
    first = []
    for _ in range(2):
        aec.reset(seed=11)
        observations = []
        for _ in aec.agent_iter():
            observation, _, terminated, truncated, _ = aec.last()
            observations.append(observation.copy())
            aec.step(None if terminated or truncated else np.array([0.5, -0.5]))
        first.append(np.array(observations))
    np.testing.assert_array_equal(first[0], first[1])
    assert len(first[0]) == 6 * (5 + 1)
