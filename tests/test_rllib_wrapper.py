"""RLlib's own ``ParallelPettingZooEnv`` on the env, as RLlib users wrap a PettingZoo env:
episodes through truncation and agent failures, ``render()``, RLlib's env checker and a PPO
iteration with one, two and one-per-agent policies (docs/clients.md, "RLlib").

Marked ``rllib`` (the ``[rllib]`` extra lives in a venv of its own; see ``.ci/run``)."""

from __future__ import annotations

import numpy as np
import pytest

import formation_marl as fm
from eval.suite import get_task

pytestmark = pytest.mark.rllib

ray = pytest.importorskip("ray", reason="Ray RLlib is not installed (pip install -e '.[rllib]')")
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv  # noqa: E402

FAILURES = get_task("challenge-failures-v1").config
FAILURE_STEP = 200


def test_episode_through_truncation_and_render():
    env = ParallelPettingZooEnv(fm.parallel_env(render_mode="rgb_array", max_steps=5))
    agents = [f"agent_{index}" for index in range(6)]
    assert sorted(env.observation_space.keys()) == agents
    assert env.observation_space["agent_0"] == env.par_env.observation_space("agent_0")
    observations, infos = env.reset(seed=3)
    np.testing.assert_array_equal(observations["agent_4"], fm.parallel_env().reset(seed=3)[0]["agent_4"])
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[-1] == 3
    for step in range(1, 6):
        observations, rewards, terminateds, truncateds, infos = env.step(
            {agent: env.action_space[agent].sample() for agent in observations})
        assert sorted(observations) == agents and not terminateds["__all__"]
        assert truncateds["__all__"] == (step == 5)
    assert env.render().shape == frame.shape


def test_failed_agents_leave_the_episode_and_the_others_go_on():
    env = ParallelPettingZooEnv(fm.parallel_env(**{**FAILURES, "max_steps": FAILURE_STEP + 5}))
    observations, _ = env.reset(seed=0)
    for step in range(1, FAILURE_STEP + 6):
        # RLlib sends actions only to the agents that were given an observation.
        observations, rewards, terminateds, truncateds, infos = env.step(
            {agent: np.zeros(2, dtype=np.float64) for agent in observations})
        if step == FAILURE_STEP:
            assert {agent for agent, done in terminateds.items() if done and agent != "__all__"} == {"agent_2", "agent_5"}
            assert not terminateds["__all__"]
        if step > FAILURE_STEP:
            assert "agent_2" not in observations and "agent_5" not in observations and len(observations) == 6
    assert truncateds["__all__"]


def test_rllib_env_checker_passes():
    # The check RLlib runs on a MultiAgentEnv when it builds its env runners.
    from ray.rllib.utils.pre_checks.env import check_multiagent_environments

    check_multiagent_environments(ParallelPettingZooEnv(fm.parallel_env(max_steps=20)))
    check_multiagent_environments(ParallelPettingZooEnv(fm.parallel_env(**FAILURES)))


POLICY_MAPPINGS = {
    "one policy": ({"shared"}, lambda agent_id, *args, **kwargs: "shared"),
    "two policies": ({"even", "odd"}, lambda agent_id, *args, **kwargs: ("even", "odd")[int(agent_id[6:]) % 2]),
    "one per agent": ({f"agent_{index}" for index in range(6)}, lambda agent_id, *args, **kwargs: agent_id),
}


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.mark.parametrize("mapping", list(POLICY_MAPPINGS))
def test_ppo_trains_an_iteration_on_the_stock_wrapper(local_ray, mapping):
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.tune.registry import register_env

    policies, policy_mapping_fn = POLICY_MAPPINGS[mapping]
    register_env("formation-stock-wrapper", lambda config: ParallelPettingZooEnv(fm.parallel_env(**config)))
    config = (
        PPOConfig()
        .environment("formation-stock-wrapper", env_config={"max_steps": 30})
        .env_runners(num_env_runners=0, rollout_fragment_length=40)
        .multi_agent(policies=policies, policy_mapping_fn=policy_mapping_fn)
        .training(train_batch_size_per_learner=240, minibatch_size=120, num_epochs=1)
        .rl_module(model_config={"fcnet_hiddens": [16]})
        .debugging(seed=0)
    )
    algorithm = config.build_algo()
    try:
        result = algorithm.train()
    finally:
        algorithm.stop()
    assert result["env_runners"]["num_episodes"] >= 1  # the iteration crossed an episode end
    assert set(result["learners"]) >= policies
