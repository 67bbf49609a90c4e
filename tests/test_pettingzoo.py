import warnings

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test
from pettingzoo.test.api_test import api_test

import formation_marl as fm
from baselines import LimitCycleExpert

TASK_IDS = [fm.task_id(name) for name in fm.PAPER_TASKS]


@pytest.mark.parametrize("task", TASK_IDS)
def test_parallel_api_on_registered_tasks(task):
    env = pettingzoo.make("parallel", task, max_steps=200)
    assert isinstance(env, fm.FormationParallelEnv)
    parallel_api_test(env, num_cycles=300)


@pytest.mark.parametrize("task", TASK_IDS)
def test_parallel_seed_on_registered_tasks(task):
    parallel_seed_test(lambda: pettingzoo.make("parallel", task, max_steps=200), num_cycles=300)


@pytest.mark.parametrize("task", TASK_IDS)
def test_aec_api_on_registered_tasks(task):
    api_test(pettingzoo.make("aec", task, max_steps=100), num_cycles=150)


@pytest.mark.parametrize("task", TASK_IDS)
def test_render_on_registered_tasks(task):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        render_test(lambda render_mode=None: pettingzoo.make("aec", task, render_mode=render_mode))


def test_rgb_array_shows_the_scene():
    env = fm.parallel_env(formation="paper-1", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 5  # not a blank canvas
    env.close()


def test_contract_views_of_the_state():
    env = fm.parallel_env(formation="paper-1")
    p = fm.FORMATION_PRESETS["paper-1"].desired_points()
    v = np.zeros_like(p)
    env.reset(options={"positions": p, "velocities": v})
    np.testing.assert_array_equal(env.unwrapped.positions, p)
    np.testing.assert_array_equal(env.unwrapped.velocities, v)
    assert env.unwrapped.time == 0.0
    env.step({agent: np.zeros(2) for agent in env.agents})
    assert env.unwrapped.time == pytest.approx(0.05)
    assert env.state().shape == env.state_space.shape


def test_pettingzoo_actions_errors():
    env = fm.parallel_env(formation="paper-1")
    env.reset(seed=0)
    actions = {agent: np.zeros(2) for agent in env.agents}
    missing = dict(actions)
    del missing["agent_2"]
    with pytest.raises(ValueError, match=r"actions are missing for agent\(s\) \['agent_2'\]"):
        env.step(missing)
    with pytest.raises(ValueError, match=r"actions given for unknown agent\(s\) \[.agent_9.\]"):
        env.step({**actions, "agent_9": np.zeros(2)})
    with pytest.raises(ValueError, match=r"action for agent_1 must be finite, got \[nan, 0.0\]"):
        env.step({**actions, "agent_1": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match=r"action for agent_0 must have shape \(2,\), got \(3,\)"):
        env.step({**actions, "agent_0": np.zeros(3)})


@pytest.mark.parametrize("space_dtype", ["float32", "float64"])
def test_pettingzoo_env_is_the_batched_simulator_at_one_env(space_dtype):
    """The same float64 simulation; the observations are its values rounded once to the env's dtype."""
    env = fm.parallel_env(formation="paper-2", target="figure-eight", max_steps=50, space_dtype=space_dtype)
    batched = fm.batched_env(1, formation="paper-2", target="figure-eight", max_steps=50)
    observations, _ = env.reset(seed=11)
    batch_observations, _ = batched.reset(seed=11)
    expert = LimitCycleExpert(env)
    for _ in range(49):
        actions = expert.act(observations)
        observations, rewards, *_ = env.step(actions)
        batch_observations, batch_rewards, *_ = batched.step(np.stack([actions[a] for a in env.possible_agents])[None])
        stacked = np.stack([observations[a] for a in env.possible_agents])
        assert stacked.dtype == np.dtype(space_dtype)
        np.testing.assert_array_equal(stacked, batch_observations[0].astype(space_dtype))
        np.testing.assert_array_equal([rewards[a] for a in env.possible_agents], batch_rewards[0])
    np.testing.assert_array_equal(env.positions, batched.positions[0])


def test_observations_and_state_are_float32_by_default():
    env = fm.parallel_env(formation="paper-1")
    observations, _ = env.reset(seed=0)
    assert env.observation_space("agent_0").dtype == np.float32 and env.state_space.dtype == np.float32
    assert all(observation.dtype == np.float32 and env.observation_space(agent).contains(observation)
               for agent, observation in observations.items())
    assert env.state().dtype == np.float32
    with pytest.raises(ValueError, match=r"^space_dtype must be one of \['float32', 'float64'\], got 'float16'$"):
        fm.parallel_env(formation="paper-1", space_dtype="float16")


def test_expert_accepts_dicts_and_arrays_alike():
    env = fm.parallel_env(formation="paper-3")
    observations, _ = env.reset(seed=2)
    expert = LimitCycleExpert(env)
    as_dict = expert.act(observations)
    as_array = expert.act(np.stack([observations[a] for a in env.agents]))
    np.testing.assert_array_equal(np.stack([as_dict[a] for a in env.agents]), as_array)
