"""The SB3 VecEnv adapter: B environments × N agents as B·N parameter-sharing rows."""

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.utils import check_for_correct_spaces
from stable_baselines3.common.vec_env import VecCheckNan, VecEnv, VecMonitor, VecNormalize

import formation_marl as fm
from formation_marl.vec_env import FormationVecEnv, sb3_vec_env

NUM_AGENTS = 6


def test_rows_are_agents_of_the_batched_simulator_in_env_major_order():
    venv = sb3_vec_env(3, formation="paper-2", target="circle")
    batched = fm.batched_env(3, formation="paper-2", target="circle")
    assert isinstance(venv, VecEnv)
    assert venv.num_envs == 3 * NUM_AGENTS
    venv.seed(7)
    observations = venv.reset()
    expected, _ = batched.reset(seed=7)
    assert observations.shape == (3 * NUM_AGENTS, venv.layout.size)
    np.testing.assert_array_equal(observations, expected.reshape(3 * NUM_AGENTS, -1))
    rng = np.random.default_rng(0)
    for _ in range(5):
        actions = rng.uniform(-2.0, 2.0, size=(3, NUM_AGENTS, 2))
        observations, rewards, dones, infos = venv.step(actions.reshape(-1, 2))
        expected, expected_rewards, *_ = batched.step(actions)
        np.testing.assert_array_equal(observations, expected.reshape(3 * NUM_AGENTS, -1))
        np.testing.assert_allclose(rewards, expected_rewards.reshape(-1), rtol=1e-6)
        assert rewards.dtype == np.float32 and dones.dtype == bool
        assert len(infos) == venv.num_envs and not dones.any()


def test_time_limit_sets_terminal_observation_and_truncated_flag():
    venv = sb3_vec_env(2, max_steps=3)
    venv.seed(0)
    venv.reset()
    zeros = np.zeros((venv.num_envs, 2))
    for _ in range(2):
        _, _, dones, infos = venv.step(zeros)
        assert not dones.any() and all(info == {} for info in infos)
    last = venv.simulator.observations.reshape(venv.num_envs, -1).copy()
    observations, _, dones, infos = venv.step(zeros)
    assert dones.all()
    for row, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (venv.layout.size,)
        # The terminal observation is one step after `last`, and differs from the new episode's.
        assert not np.array_equal(info["terminal_observation"], last[row])
        assert not np.array_equal(info["terminal_observation"], observations[row])


def test_termination_is_not_a_time_limit():
    venv = sb3_vec_env(1, bound=5.0, action_frame="world")
    points = fm.FORMATION_PRESETS["paper-1"].desired_points()
    venv.set_options({"positions": points, "velocities": np.tile([[200.0, 0.0]], (NUM_AGENTS, 1))})
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((venv.num_envs, 2)))
    assert dones.all()
    assert all(info["TimeLimit.truncated"] is False for info in infos)
    assert all("terminal_observation" in info for info in infos)


def test_vec_env_api_on_shared_rows():
    venv = sb3_vec_env(2, dt=0.02)
    seeds = venv.seed(11)
    assert seeds == [11 + row for row in range(venv.num_envs)]
    first = venv.reset()
    venv.seed(11)
    np.testing.assert_array_equal(venv.reset(), first)
    assert venv.get_attr("num_agents") == [NUM_AGENTS] * venv.num_envs
    assert venv.get_attr("dt", indices=[0, 3]) == [0.02, 0.02]
    assert venv.has_attr("layout") and not venv.has_attr("no_such_attribute")
    with pytest.raises(AttributeError, match="no_such_attribute"):
        venv.get_attr("no_such_attribute")
    venv.set_attr("autoreset", True)
    with pytest.raises(ValueError, match="indices must cover every row"):
        venv.set_attr("autoreset", False, indices=[0])
    with pytest.raises(ValueError, match="row 99"):
        venv.get_attr("num_agents", indices=[99])
    states = venv.env_method("global_state", indices=[1, 2])
    assert len(states) == 2 and states[0].shape == (2, venv.simulator.state_size)
    assert venv.env_is_wrapped(VecMonitor) == [False] * venv.num_envs
    with pytest.raises(ValueError, match="actions must have shape"):
        venv.step(np.zeros((3, 2)))
    with pytest.raises(TypeError, match="unknown config key"):
        sb3_vec_env(2, no_such_key=1)
    with pytest.raises(ValueError, match="num_envs"):
        sb3_vec_env(0)
    with pytest.raises(TypeError, match="config"):
        FormationVecEnv(2, {"dt": 0.1})


def test_sb3_checks_monitor_and_normalize():
    venv = sb3_vec_env(2, max_steps=4)
    check_for_correct_spaces(venv, venv.observation_space, venv.action_space)
    checked = VecCheckNan(venv, raise_exception=True)
    monitored = VecMonitor(checked)
    normalized = VecNormalize(monitored, gamma=0.9)
    normalized.seed(3)
    observations = normalized.reset()
    assert observations.shape == (venv.num_envs, venv.layout.size)
    returns = np.zeros(venv.num_envs)
    episodes = []
    rng = np.random.default_rng(0)
    for _ in range(4):
        actions = rng.uniform(-1.0, 1.0, size=(venv.num_envs, 2))
        observations, _, dones, infos = normalized.step(actions)
        returns += normalized.get_original_reward()
        assert np.all(np.isfinite(observations))
    assert dones.all()
    for row, info in enumerate(infos):
        episodes.append(info["episode"])
        assert info["episode"]["l"] == 4
        assert info["episode"]["r"] == pytest.approx(returns[row], rel=1e-5)
        # VecNormalize normalises the terminal observation as it does the others.
        assert np.all(np.abs(info["terminal_observation"]) <= normalized.clip_obs)
    assert len(episodes) == venv.num_envs


def _train_ppo(seed: int) -> list:
    torch.set_num_threads(1)
    venv = VecNormalize(VecMonitor(sb3_vec_env(4, max_steps=50)))
    # 2 rollouts of 64 steps x 24 rows = 3,072 environment steps, with episode ends inside.
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=2, seed=seed, device="cpu")
    model.learn(total_timesteps=2 * 64 * venv.num_envs)
    return [parameter.detach().clone() for parameter in model.policy.parameters()]


def test_seeded_ppo_is_deterministic():
    first = _train_ppo(seed=5)
    second = _train_ppo(seed=5)
    assert len(first) == len(second)
    for a, b in zip(first, second):
        assert torch.equal(a, b)
