"""TorchRL: the native batched env (:mod:`formation_marl.torchrl`) and the registered tasks inside
TorchRL's ``PettingZooWrapper`` (parallel and AEC)."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pettingzoo
import pytest
import torch

import formation_marl as fm
from eval.suite import DEFAULT_SUITE, get_task
from formation_marl.pettingzoo_env import INFO_KEYS, TerminationCause

pytest.importorskip("torchrl", reason="torchrl is not installed (pip install -e '.[torchrl]')")

from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from formation_marl.simulator_group import member_seed  # noqa: E402
from formation_marl.torchrl import FormationTorchRLEnv  # noqa: E402

TASK_IDS = [fm.task_id(name) for name in fm.PAPER_TASKS]
MAX_STEPS = 7

# TorchRL warns that it was tested against an older PettingZoo; the tests below are the check.
pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")


def wrap_parallel(task, **config):
    return PettingZooWrapper(
        env=pettingzoo.make("parallel", task, **config), use_mask=False, categorical_actions=False, seed=0
    )


@pytest.mark.parametrize("task", TASK_IDS)
def test_parallel_task_passes_torchrl_spec_check_and_rolls_through_truncation(task):
    env = wrap_parallel(task, max_steps=MAX_STEPS)
    check_env_specs(env)
    assert env.group_map == {"agent": [f"agent_{i}" for i in range(6)]}
    assert set(env.observation_spec["agent", "info"].keys()) == set(INFO_KEYS)
    steps = 2 * MAX_STEPS + 3
    rollout = env.rollout(steps, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([steps])
    truncated = rollout["next", "truncated"].squeeze(-1)
    expected = torch.zeros(steps, dtype=torch.bool)
    expected[MAX_STEPS - 1 :: MAX_STEPS] = True
    assert torch.equal(truncated, expected)
    assert not rollout["next", "terminated"].any()
    assert torch.equal(rollout["next", "agent", "truncated"].squeeze(-1), truncated[:, None].expand(steps, 6))
    assert (rollout["next", "agent", "info", "termination"] == TerminationCause.NOT_TERMINATED).all()
    for key in ("observation", "reward"):
        assert torch.isfinite(rollout["next", "agent", key]).all(), key
    # The step after a truncation starts the new episode that the collector's reset made.
    first_of_new_episode = rollout["agent", "observation"][MAX_STEPS]
    assert not torch.equal(first_of_new_episode, rollout["next", "agent", "observation"][MAX_STEPS - 1])


def test_termination_code_reaches_torchrl():
    env = wrap_parallel(TASK_IDS[0], bound=5.0, max_steps=100)
    outward = env.full_action_spec["agent", "action"].zero()
    outward[..., 0] = 20.0  # radial (Frenet x) at the action limit

    def policy(tensordict):
        return tensordict.set(("agent", "action"), outward)

    rollout = env.rollout(100, policy=policy)  # stops at the first done
    assert rollout["next", "terminated"][-1].item() and not rollout["next", "truncated"].any()
    codes = rollout["next", "agent", "info", "termination"]
    assert (codes[-1] == TerminationCause.OUT_OF_BOUNDS).all()
    assert (codes[:-1] == TerminationCause.NOT_TERMINATED).all()
    assert rollout["next", "agent", "info", "out_of_bounds"][-1].any()


@pytest.mark.parametrize("task", TASK_IDS[:1])
def test_aec_task_passes_torchrl_spec_check_and_rolls_through_truncation(task):
    env = PettingZooWrapper(
        env=pettingzoo.make("aec", task, max_steps=MAX_STEPS), use_mask=True, categorical_actions=False, seed=0
    )
    check_env_specs(env)
    # One AEC step is one agent's move: an episode is MAX_STEPS rounds of six moves.
    episode = 6 * MAX_STEPS
    rollout = env.rollout(2 * episode, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([2 * episode])
    truncated_at = rollout["next", "truncated"].squeeze(-1).nonzero().flatten().tolist()
    assert truncated_at == [episode - 1, 2 * episode - 1]
    assert not rollout["next", "terminated"].any()
    # Agents move in label order, one a step.
    assert rollout["agent_0", "mask"].flatten().nonzero().flatten().tolist() == list(range(0, 2 * episode, 6))
    assert set(rollout["next", "agent_0", "info"].keys()) == set(INFO_KEYS)


def load_mappo_example():
    """``examples/torchrl_mappo.py`` as a module (examples/ is not a package)."""
    path = Path(__file__).resolve().parents[1] / "examples" / "torchrl_mappo.py"
    spec = importlib.util.spec_from_file_location("torchrl_mappo", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass resolves annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def mappo():
    return load_mappo_example()


@pytest.mark.parametrize("task_id", DEFAULT_SUITE)
def test_native_env_passes_torchrl_spec_check_on_every_suite_task(task_id):
    task = get_task(task_id)
    env = fm.torchrl_env(2, seed=0, **{**task.config, "max_steps": MAX_STEPS})
    check_env_specs(env)
    num_agents = task.num_agents
    assert env.group_map == {"agent": [f"agent_{i}" for i in range(num_agents)]}
    assert env.observation_spec["state"].shape == (2, 6 * num_agents + 3)
    assert env.full_action_spec["agent", "action"].shape == (2, num_agents, 2)


def test_native_env_has_the_wrappers_keys_and_steps_as_parallel_env():
    config = {"formation": "paper-1", "max_steps": MAX_STEPS}
    native = fm.torchrl_env(4, seed=5, **config)
    wrapped = PettingZooWrapper(env=fm.parallel_env(**config), use_mask=False, categorical_actions=False,
                                return_state=True, seed=0)
    for spec in ("observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        keys = set(getattr(native, spec).keys(True, True))
        wrapper_keys = {key for key in getattr(wrapped, spec).keys(True, True) if "info" not in key}
        assert keys == wrapper_keys, spec
    # One formation, seeded: the same start and steps as parallel_env, in float32.
    single = fm.torchrl_env(1, seed=5, **config)
    parallel = fm.parallel_env(**config)
    observations, _ = parallel.reset(seed=5)
    tensordict = single.reset()
    generator = torch.Generator().manual_seed(0)
    for _ in range(MAX_STEPS):
        expected = torch.tensor(
            np.stack([observations[agent] for agent in parallel.possible_agents]), dtype=torch.float32
        )
        assert torch.equal(tensordict["agent", "observation"][0], expected)
        assert torch.equal(tensordict["state"][0], torch.tensor(parallel.state(), dtype=torch.float32))
        actions = torch.rand(1, 6, 2, generator=generator, dtype=torch.float64) * 4 - 2
        tensordict["agent", "action"] = actions.float()
        tensordict = single.step(tensordict)
        observations, rewards, _, truncations, _ = parallel.step(
            dict(zip(parallel.possible_agents, actions[0].float().double().numpy()))
        )
        expected_rewards = torch.tensor([rewards[agent] for agent in parallel.possible_agents], dtype=torch.float32)
        assert torch.equal(tensordict["next", "agent", "reward"][0, :, 0], expected_rewards)
        assert tensordict["next", "truncated"].item() == truncations["agent_0"]
        tensordict = tensordict["next"]


def test_native_env_rolls_200_steps_resetting_only_the_finished_formations():
    # A tight bound ends some episodes early (terminated), the time limit the others (truncated).
    env = fm.torchrl_env(8, seed=3, formation="paper-1", max_steps=40, bound=8.0)
    rollout = env.rollout(200, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([8, 200])
    terminated = rollout["next", "terminated"].squeeze(-1)
    truncated = rollout["next", "truncated"].squeeze(-1)
    assert terminated.any() and truncated.any() and not (terminated & truncated).any()
    done = terminated | truncated
    assert torch.equal(rollout["next", "done"].squeeze(-1), done)
    assert torch.equal(rollout["next", "agent", "terminated"].squeeze(-1), terminated[..., None].expand(8, 200, 6))
    # Episode lengths: each formation's own count since its last reset, never past max_steps.
    for env_index in range(8):
        ends = done[env_index].nonzero().flatten().tolist()
        lengths = [later - earlier for earlier, later in zip([-1] + ends, ends)]
        assert all(1 <= length <= 40 for length in lengths)
        for end, length in zip(ends, lengths):
            assert terminated[env_index, end] or (truncated[env_index, end] and length == 40)
    # After a done, the next step starts from a fresh start: the observation changes discontinuously
    # only in the formation that finished.
    env_index, step = (int(i) for i in done[:, :-1].nonzero()[0])
    assert not torch.equal(rollout["agent", "observation"][env_index, step + 1],
                           rollout["next", "agent", "observation"][env_index, step])
    for key in (("next", "agent", "observation"), ("next", "agent", "reward"), ("next", "state")):
        assert torch.isfinite(rollout[key]).all(), key


def test_native_env_seed_reproduces_the_starts_and_set_seed_restarts_the_stream():
    def observations(env, steps):
        zero = env.full_action_spec["agent", "action"].zero()
        return env.rollout(steps, policy=lambda td: td.set(("agent", "action"), zero),
                           break_when_any_done=False)["agent", "observation"]

    first = observations(fm.torchrl_env(3, seed=11, formation="paper-2", max_steps=5), 12)
    again = fm.torchrl_env(3, seed=11, formation="paper-2", max_steps=5)
    assert torch.equal(observations(again, 12), first)
    other = observations(fm.torchrl_env(3, seed=12, formation="paper-2", max_steps=5), 12)
    assert not torch.equal(other[:, 0], first[:, 0])
    again.set_seed(11)
    assert torch.equal(observations(again, 12), first)


def test_native_env_over_a_family_passes_the_spec_check_and_its_rows_follow_their_formations():
    configs = [fm.EnvConfig.from_kwargs({"formation": "paper-1", "target": target, "max_steps": MAX_STEPS})
               for target in ("static", "circle", "figure-eight")]
    check_env_specs(FormationTorchRLEnv(6, configs, seed=4))
    env = FormationTorchRLEnv(6, configs, seed=4)
    rollout = env.rollout(2 * MAX_STEPS, break_when_any_done=False)
    assert rollout.batch_size == torch.Size([6, 2 * MAX_STEPS])
    # Rows 2 and 3 are the circle target's: the same starts as its simulator alone, seeded as a member.
    alone = fm.FormationSimulator(2, configs[1], autoreset=False)
    observations, _ = alone.reset(seed=member_seed(4, 1))
    assert torch.equal(rollout["agent", "observation"][2:4, 0], torch.as_tensor(observations, dtype=torch.float32))


def test_native_env_refuses_a_non_finite_action_naming_the_agent():
    env = fm.torchrl_env(2, seed=0, formation="paper-1")
    tensordict = env.reset()
    action = torch.zeros(2, 6, 2)
    action[1, 4, 0] = float("nan")
    tensordict["agent", "action"] = action
    with pytest.raises(ValueError, match="agent_4 \\(env 1\\)"):
        env.step(tensordict)


def test_mappo_export_reproduces_the_actors_deterministic_action(mappo, tmp_path):
    args = mappo.parse_args(["--out", str(tmp_path / "policy.pt"), "--normaliser-steps", "64", "--num-envs", "64"])
    normaliser = mappo.observation_statistics(args, 23)
    env = mappo.make_env(args, normaliser)
    actor = mappo.make_actor(env, args)
    torch.manual_seed(1)
    with torch.no_grad():
        for parameter in actor.parameters():
            parameter.normal_(0.0, 0.5)  # saturate the tanh on some steps, not only its linear part
    mappo.export_checkpoint(actor, normaliser, 20.0, args, extra={"test": True})
    payload = torch.load(args.out, weights_only=True)
    assert payload["config"]["hidden_sizes"] == [64, 64, 2]
    assert payload["config"]["obs_mean"] == pytest.approx(normaliser.loc.double().tolist())
    assert mappo.check_checkpoint(actor, normaliser, args) < mappo.CHECKPOINT_TOLERANCE


def test_mappo_example_trains_and_writes_a_checkpoint_that_eval_loads(mappo, tmp_path):
    from baselines.learned import TorchMLPPolicy

    out = tmp_path / "policy.pt"
    tiny = ["--frames", "256", "--num-envs", "8", "--frames-per-batch", "128", "--minibatch-size", "64"]
    mappo.main([*tiny, "--epochs", "1", "--normaliser-steps", "64", "--out", str(out), "--seed", "3"])
    policy = TorchMLPPolicy(str(out), 23)
    assert policy.extra["frames"] == 256 and policy.extra["args"]["seed"] == 3
    actions = policy.act(np.zeros((6, 23)))
    assert actions.shape == (6, 2) and np.all(np.abs(actions) <= 20.0)


def float32_policy(observation_size: int):
    """A float32 actor, as written for ``fm.torchrl_env``: observation in, bounded action out."""
    from tensordict.nn import TensorDictModule

    torch.manual_seed(0)
    network = torch.nn.Sequential(torch.nn.Linear(observation_size, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2))
    return TensorDictModule(network, in_keys=[("agent", "observation")], out_keys=[("agent", "action")])


def test_one_float32_policy_runs_on_the_native_env_and_on_the_wrapped_parallel_env():
    config = {"formation": "paper-2", "target": "figure-eight", "max_steps": MAX_STEPS}
    native = fm.torchrl_env(1, seed=5, **config)
    policy = float32_policy(native.observation_spec["agent", "observation"].shape[-1])
    # Both simulate in float64 and hand out float32: no transform between the policy and the wrapper.
    wrapped = PettingZooWrapper(env=fm.parallel_env(**config), use_mask=False, categorical_actions=False,
                                return_state=True)
    assert wrapped.observation_spec["agent", "observation"].dtype == torch.float32
    assert wrapped.full_action_spec["agent", "action"].dtype == torch.float32
    native_rollout = native.rollout(MAX_STEPS, policy=policy)[0]
    wrapped_rollout = wrapped.rollout(MAX_STEPS, policy=policy, auto_reset=False, tensordict=wrapped.reset(seed=5))
    for key in (("agent", "observation"), ("agent", "action"), ("next", "agent", "observation"),
                ("next", "agent", "reward"), ("next", "state"), ("next", "truncated")):
        assert torch.equal(native_rollout[key], wrapped_rollout[key]), key
    assert native_rollout["next", "truncated"][-1].item()


def test_a_float32_policy_steps_the_wrapped_parallel_env_with_no_transform():
    env = PettingZooWrapper(env=fm.parallel_env(), use_mask=False, categorical_actions=False)
    assert env.observation_spec["agent", "observation"].dtype == torch.float32
    check_env_specs(env)
    policy = torch.nn.Linear(env.observation_spec["agent", "observation"].shape[-1], 2)  # float32 weights

    def act(tensordict):
        return tensordict.set(("agent", "action"), policy(tensordict["agent", "observation"]).detach())

    rollout = env.rollout(5, policy=act)
    assert rollout["next", "agent", "observation"].dtype == torch.float32 and rollout.batch_size == (5,)
    float64 = PettingZooWrapper(env=fm.parallel_env(space_dtype="float64"), use_mask=False, categorical_actions=False)
    assert float64.observation_spec["agent", "observation"].dtype == torch.float64


@pytest.mark.parametrize("group_map", ["ALL_IN_ONE_GROUP", "ONE_GROUP_PER_AGENT"])
def test_wrapper_group_maps_pass_the_spec_check_on_the_failure_track(group_map):
    from torchrl.envs.utils import MarlGroupMapType

    config = {**get_task("challenge-failures-v1").config, "max_steps": 205}
    # done_on_any=False: the episode goes on while some agents run (TorchRL's default for a
    # parallel env ends it at the first agent that is done).
    env = PettingZooWrapper(env=fm.parallel_env(**config), use_mask=True, categorical_actions=False,
                            group_map=getattr(MarlGroupMapType, group_map), done_on_any=False, seed=0)
    check_env_specs(env)
    # Zero actions: random ones at the limit leave the bound before the failure.
    rollout = env.rollout(205, policy=lambda tensordict: tensordict.update(env.full_action_spec.zero()),
                          break_when_any_done=False)
    assert not rollout["next", "terminated"].any()
    # A failed agent is masked out once it has failed (its failure is reported at step 200).
    mask = {agent: rollout[group, "mask"].reshape(205, -1)[:, index]
            for group, agents in env.group_map.items() for index, agent in enumerate(agents)}
    assert sorted(mask) == sorted(f"agent_{index}" for index in range(8))
    for agent, column in mask.items():
        assert column[:200].all(), agent
        assert column[200:].any() == (agent not in ("agent_2", "agent_5")), agent
    assert rollout["next", "truncated"][-1].item()


def test_native_env_takes_max_cycles_for_the_episode_length():
    env = fm.torchrl_env(1, seed=0, max_cycles=4)
    rollout = env.rollout(4)
    assert rollout["next", "truncated"].flatten().tolist() == [False, False, False, True]
