"""The registered tasks inside TorchRL's ``PettingZooWrapper`` (parallel and AEC)."""

import pettingzoo
import pytest
import torch

import formation_marl as fm
from formation_marl.pettingzoo_env import INFO_KEYS, TerminationCause

pytest.importorskip("torchrl", reason="torchrl is not installed (pip install -e '.[torchrl]')")

from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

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
