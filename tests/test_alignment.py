"""The reward-alignment check: its pair count and returns in closed form, and the command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from eval.alignment import RewardSpec, agreeing_pairs, discounted_returns
from formation_marl.reward_shaping import transformed_reward
from formation_marl_cli.main import main


def test_pairs_agree_when_the_returns_order_them_as_the_scores_and_only_pairs_apart_count():
    scores = np.array([[1.0, 1.0], [0.9, 1.01], [1.2, 0.7]])
    returns = np.array([[-1.0, -1.0], [-2.0, 0.0], [0.0, -5.0]])
    # Start 0: pairs (0,1), (0,2), (1,2) all apart by >= 0.02 and ordered alike.
    # Start 1: (0,1) is 0.01 apart (not counted); (0,2) and (1,2) are ordered alike.
    assert agreeing_pairs(scores, returns, 0.02, (0.5, 2.0)) == (5, 5)
    assert agreeing_pairs(scores, -returns, 0.02, (0.5, 2.0)) == (0, 5)
    # Scores outside the near-expert range leave their pairs out.
    assert agreeing_pairs(scores, returns, 0.02, (0.8, 2.0)) == (3, 3)


def test_discounted_returns_sum_the_running_steps_in_closed_form():
    steps, gamma = 50, 0.9
    rewards = np.full((steps, 2, 3), -2.0)
    alive = np.ones((steps + 1, 2), dtype=bool)
    alive[10:, 1] = False  # episode 1 ran steps 0..9
    returns = discounted_returns(rewards, alive, gamma)
    np.testing.assert_allclose(returns, [-2.0 * (1 - gamma**steps) / (1 - gamma), -2.0 * (1 - gamma**10) / (1 - gamma)],
                               rtol=1e-12)


def test_the_log_transform_is_the_cost_over_the_floor_squared_near_zero_and_logarithmic_far():
    np.testing.assert_allclose(transformed_reward([-1e-8], "log", 0.05), [-1e-8 / 0.0025], rtol=1e-5)
    far = transformed_reward([-100.0, -200.0], "log", 0.05)
    np.testing.assert_allclose(far[1] - far[0], -np.log(2.0), rtol=1e-3)
    np.testing.assert_array_equal(transformed_reward([-3.0], "none", 0.05), [-3.0])


@pytest.mark.parametrize("fields, message", [
    ({"env_fields": {"formation": "paper-2"}}, "env_fields: ['formation'] are not reward fields"),
    ({"gammas": (0.0,)}, "gammas must be numbers in (0, 1], got [0.0]"),
    ({"env_fields": {"reward_transform": "sqrt"}}, "reward_transform must be one of ['none', 'log'], got 'sqrt'"),
    ({"env_fields": {"reward_log_floor": -1.0}}, "reward_log_floor must be a finite number > 0, got -1.0"),
])
def test_a_bad_reward_spec_is_refused_naming_the_field(fields, message):
    with pytest.raises(ValueError, match=f"^{__import__('re').escape(message)}"):
        RewardSpec(**fields)


def test_the_command_writes_every_starts_scores_and_returns_and_counts_their_pairs(tmp_path, capsys):
    out = tmp_path / "alignment"
    code = main(["alignment", "--task", "paper-1-v1", "--episodes", "2", "--policy", "expert", "--policy",
                 "scaled-expert:0.8", "--policy", "scaled-expert:0.6", "--env", "reward_transform=none", "--gamma", "0.99",
                 "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "alignment.json").read_text())
    row = report["tasks"]["paper-1-v1"]
    assert row["scores"]["expert"] == [1.0, 1.0]
    scores = np.array([row["scores"][name] for name in report["ladder"]])
    returns = np.array([row["returns"]["0.99"][name] for name in report["ladder"]])
    agreeing, pairs = agreeing_pairs(scores, returns, 0.02, (0.5, 2.0))
    assert row["0.99"] == report["overall"]["0.99"] == {"agreeing": agreeing, "pairs": pairs,
                                                         "fraction": agreeing / pairs if pairs else None}
    assert "| paper-1-v1 |" in (out / "alignment.md").read_text()


def test_the_command_refuses_a_field_that_is_not_the_rewards(tmp_path, capsys):
    code = main(["alignment", "--task", "paper-1-v1", "--env", "dt=0.1", "--out", str(tmp_path), "--no-progress"])
    assert code == 2
    assert "env_fields: ['dt'] are not reward fields" in capsys.readouterr().err
