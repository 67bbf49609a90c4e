"""The challenge family of the task suite: versioned perturbed tasks, in `all`, not in `default`."""

import numpy as np

from eval.cli import run_eval
from eval.policies import make_policy
from eval.scores import evaluate_policy
from eval.suite import PERTURBATION_KEYS, SUITES, TASKS, resolve_tasks


def test_challenge_family_is_in_all_but_not_in_default():
    challenge = SUITES["challenge"]
    assert len(challenge) >= 8
    assert all(task_id.startswith("challenge-") and task_id.endswith("-v1") for task_id in challenge)
    assert set(challenge) <= set(SUITES["all"])
    assert not set(challenge) & set(SUITES["default"])
    assert [task.task_id for task in resolve_tasks(["challenge"])] == list(challenge)
    perturbed = [task_id for task_id in challenge if set(TASKS[task_id].config) & set(PERTURBATION_KEYS)]
    assert len(perturbed) == len(challenge) - 1  # the 64-agent ring's challenge is its random starts


def test_without_perturbations_keeps_the_starts_and_drops_the_perturbation():
    task = TASKS["challenge-delay-5-v1"]
    nominal = task.without_perturbations()
    assert nominal.env_config().observation_delay == 0 and task.env_config().observation_delay == 5
    for first, second in zip(task.initial_states(3), nominal.initial_states(3)):
        np.testing.assert_array_equal(first, second)


def test_eval_runs_the_challenge_suite(tmp_path, capsys):
    code = run_eval(
        ["--task", "challenge", "--policy", "expert", "--episodes", "1", "--horizon", "30", "--no-plots",
         "--no-progress", "--out", str(tmp_path)]
    )  # fmt: skip
    assert code == 0
    assert "challenge-failures-v1" in (tmp_path / "scores.md").read_text()


def test_a_noisy_task_scores_every_policy_on_the_same_draws_in_every_run():
    # Gusts and noise come from the simulator's generator, seeded by the task: two runs of the
    # expert are the same run, whatever ran before them.
    for task_id in ("challenge-gusts-v1", "challenge-sensing-noise-high-v1", "challenge-actuator-noise-v1"):
        task = TASKS[task_id]
        first, second = (evaluate_policy(task, "expert", lambda sim: make_policy("expert", sim), 2, 40)
                         for _ in range(2))
        np.testing.assert_array_equal(first.step_errors, second.step_errors)
        zero = evaluate_policy(task, "zero", lambda sim: make_policy("zero", sim), 2, 40)
        assert not np.array_equal(zero.step_errors, first.step_errors)


def test_eval_starts_with_a_delayed_task(tmp_path):
    # The policies are loaded on the first task before any rollout: its delay must fit that env.
    code = run_eval(["--task", "challenge-delay-5-v1", "--policy", "expert", "--episodes", "1", "--horizon", "30",
                     "--no-plots", "--out", str(tmp_path), "--no-progress"])
    assert code == 0
