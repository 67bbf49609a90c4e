"""Evaluation: the task suite, scores against the expert, bootstrap intervals and the CLI end to end."""

import json
import math
import os
import re

import numpy as np
import pytest

import formation_marl as fm
from baselines import LimitCycleExpert
from baselines.checkpoints import PolicyLoadError, save_mlp_checkpoint
from baselines.networks import build_mlp
from eval.policies import make_policy
from eval.scores import SCORE_KEYS, aggregate, build_report, evaluate_policy, interquartile_mean, linear_scores
from eval.suite import SUITES, TASKS, UnknownTaskError, get_task, random_formation, resolve_tasks
from formation_marl_cli.main import main


def run_policies(task, names, episodes=3, horizon=120):
    return {name: evaluate_policy(task, name, lambda sim, n=name: make_policy(n, sim, seed=0), episodes, horizon)
            for name in names}


# ---------------------------------------------------------------- suite
def test_suite_has_the_documented_tasks():
    assert all(task_id.endswith("-v1") for task_id in TASKS)
    assert set(SUITES["paper"]) == {"paper-1-v1", "paper-2-v1", "paper-3-v1"}
    assert len(SUITES["moving"]) == 3
    assert [TASKS[t].num_agents for t in SUITES["random"]] == list(range(3, 13))
    assert [TASKS[t].num_agents for t in SUITES["scale"]] == [50, 200]
    assert get_task("paper-2-v1").env_config().target == "figure-eight"


def test_initial_states_are_fixed_and_prefix_stable():
    task = get_task("random-n7-v1")
    positions, velocities = task.initial_states(5)
    again_positions, again_velocities = task.initial_states(3)
    np.testing.assert_array_equal(positions[:3], again_positions)
    np.testing.assert_array_equal(velocities[:3], again_velocities)
    assert positions.shape == (5, 7, 2)
    # Labelled counter-clockwise by angle about the target (static at the origin here? no: any target).
    target = task.env_config().target_trajectory.evaluate(np.zeros(1))[0][0]
    relative = positions - target
    angles = np.mod(np.arctan2(relative[..., 1], relative[..., 0]), 2 * np.pi)
    assert np.all(np.diff(angles, axis=1) > 0)
    # Pinned values: a change here changes the v0 tasks and must bump the version.
    paper_positions, paper_velocities = get_task("paper-1-v1").initial_states(2)
    np.testing.assert_allclose(paper_positions[0, 0], [2.250244579702347, 1.319438800278313], rtol=1e-12)
    np.testing.assert_allclose(paper_velocities[1, 2], [0.17122999842052355, -0.4388330087688167], rtol=1e-12)


def test_random_formations_are_admissible_and_pinned():
    spec = random_formation(3)
    np.testing.assert_allclose(spec.R, [1.215, 1.238, 1.203])
    np.testing.assert_allclose(spec.d, [2.359682410605971, 2.1283814962926115, 1.7951214002810039], rtol=1e-12)
    assert spec.omega == -0.6
    for num_agents in range(3, 13):
        spec = random_formation(num_agents)
        assert spec.d.sum() == pytest.approx(2 * math.pi, abs=1e-12)
        assert spec.d.min() > 0 and spec.R.min() > 0


def test_unknown_task_message():
    with pytest.raises(UnknownTaskError) as raised:
        get_task("nope-v1")
    assert str(raised.value).startswith("unknown task 'nope-v1'; known tasks: paper-1-v1, paper-2-v1")
    assert [task.task_id for task in resolve_tasks(["paper-1-v1,paper", "paper-2-v1"])] == list(SUITES["paper"])


# ---------------------------------------------------------------- scores
def test_linear_scores_expert_one_zero_zero_and_a_half_gain_expert_lands_between():
    task = get_task("paper-1-v1")
    results = run_policies(task, ["expert", "zero", "scaled-expert:0.5"], episodes=3, horizon=200)
    errors = {name: result.metrics["formation_error"] for name, result in results.items()}
    expert_scores = linear_scores(errors["expert"], errors["expert"], errors["zero"])
    zero_scores = linear_scores(errors["zero"], errors["expert"], errors["zero"])
    assert expert_scores.tolist() == [1.0] * 3
    assert zero_scores.tolist() == [0.0] * 3
    half = linear_scores(errors["scaled-expert:0.5"], errors["expert"], errors["zero"])
    assert 0.0 < half.mean() < 1.0
    report = build_report({task.task_id: results}, ["expert", "zero", "scaled-expert:0.5"], seed=0, resamples=200)
    assert report["aggregate"]["expert"]["iqm"] == {"value": 1.0, "ci_low": 1.0, "ci_high": 1.0}
    assert report["aggregate"]["zero"]["mean"] == {"value": 0.0, "ci_low": 0.0, "ci_high": 0.0}
    half_iqm = report["aggregate"]["scaled-expert:0.5"]["iqm"]
    assert 0.0 < half_iqm["ci_low"] <= half_iqm["value"] <= half_iqm["ci_high"] < 1.0
    summary = report["tasks"]["paper-1-v1"]["policies"]["scaled-expert:0.5"]
    assert set(SCORE_KEYS) <= set(summary)
    assert summary["error_ratio"]["value"] > 1.0


def test_same_task_gives_identical_expert_results():
    task = get_task("paper-3-v1")
    first = run_policies(task, ["expert"], episodes=2, horizon=30)["expert"]
    second = run_policies(task, ["expert"], episodes=2, horizon=30)["expert"]
    np.testing.assert_array_equal(first.step_errors, second.step_errors)


def test_undefined_scores_are_nan():
    scores = linear_scores(np.array([1.0, 2.0]), np.array([1.0, 3.0]), np.array([2.0, 3.0]))
    assert scores[0] == 1.0 and math.isnan(scores[1])


def test_interquartile_mean_of_known_values():
    assert interquartile_mean(np.arange(8.0)) == pytest.approx(3.5)  # mean of 2, 3, 4, 5
    assert interquartile_mean(np.array([0.0, 1.0, 1.0, 100.0])) == pytest.approx(1.0)


def test_bootstrap_intervals_cover_the_true_value_at_about_the_stated_rate():
    rng = np.random.default_rng(12345)
    true_means = np.array([0.2, 0.5, 0.9])
    repetitions = 200
    covered_mean = covered_iqm = 0
    for repetition in range(repetitions):
        # Three tasks (strata) with different means; mean of task means is the target of "mean".
        scores = {f"task{k}": rng.normal(true_means[k], 0.3, size=25) for k in range(3)}
        result = aggregate(scores, seed=repetition, resamples=500)
        covered_mean += result["mean"]["ci_low"] <= true_means.mean() <= result["mean"]["ci_high"]
        # Identical symmetric strata: the IQM of the population is its mean.
        symmetric = {f"task{k}": rng.normal(0.7, 0.3, size=25) for k in range(3)}
        result = aggregate(symmetric, seed=repetition, resamples=500)
        covered_iqm += result["iqm"]["ci_low"] <= 0.7 <= result["iqm"]["ci_high"]
    assert 0.9 <= covered_mean / repetitions <= 0.99
    assert 0.9 <= covered_iqm / repetitions <= 0.99


# ---------------------------------------------------------------- policies
def test_missing_and_foreign_checkpoints_have_clear_errors(tmp_path):
    simulator = get_task("paper-1-v1").make_simulator(1, 1)
    missing = str(tmp_path / "missing.pt")
    with pytest.raises(PolicyLoadError, match="^checkpoint not found: .*missing.pt$"):
        make_policy(missing, simulator)
    foreign = tmp_path / "foreign.pt"
    foreign.write_text("not a checkpoint")
    # The whole message; only the name of torch's own exception type is left open.
    with pytest.raises(PolicyLoadError, match=rf"^cannot load policy from {re.escape(str(foreign))}: not a torch checkpoint \(\w+\)$"):
        make_policy(str(foreign), simulator)
    unknown = (
        "unknown policy 'nope'; built-in policies: expert, predictive-expert, lookahead-expert, fitted-law, "
        "fitted-law-alternating, zero, "
        "random, scaled-expert:F, "
        "or a path to a .pt / .zip checkpoint"
    )
    with pytest.raises(PolicyLoadError, match=f"^{re.escape(unknown)}$"):
        make_policy("nope", simulator)


def test_torch_mlp_checkpoint_round_trip(tmp_path):
    import torch

    task = get_task("paper-1-v1")
    simulator = task.make_simulator(2, 5)
    obs_dim = simulator.layout.size
    torch.manual_seed(0)
    network = build_mlp(obs_dim, [16, 16])
    path = str(tmp_path / "mlp.pt")
    mean, std = np.zeros(obs_dim), np.full(obs_dim, 2.0)
    save_mlp_checkpoint(path, network, obs_dim, [16, 16], obs_mean=mean, obs_std=std)
    policy = make_policy(path, simulator)
    observations, _ = simulator.reset(seed=1)
    actions = policy.act(observations)
    with torch.no_grad():
        expected = network(torch.as_tensor(observations / 2.0, dtype=torch.float32)).numpy()
    assert actions.shape == (2, 6, 2)
    np.testing.assert_allclose(actions, expected, rtol=1e-6)
    torch.save({"weights": 1}, str(tmp_path / "other.pt"))
    other = str(tmp_path / "other.pt")
    message = (
        f"cannot load policy from {other}: not a formation-marl MLP checkpoint "
        "(expected a dict with format one of ['formation-marl-mlp-v1', 'formation-marl-residual-v1', "
        "'formation-marl-residual-v2', 'formation-marl-gap-scaled-v1'], 'state_dict' and 'config')"
    )
    with pytest.raises(PolicyLoadError, match=f"^{re.escape(message)}$"):
        make_policy(other, simulator)


def test_sb3_zip_checkpoint_predicts_per_agent_rows(tmp_path):
    gymnasium = pytest.importorskip("gymnasium")
    stable_baselines3 = pytest.importorskip("stable_baselines3")
    simulator = get_task("paper-1-v1").make_simulator(2, 5)
    obs_dim = simulator.layout.size

    class RowEnv(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gymnasium.spaces.Box(-20.0, 20.0, (2,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action):
            return np.zeros(obs_dim, np.float32), 0.0, True, False, {}

    model = stable_baselines3.PPO("MlpPolicy", RowEnv(), n_steps=8, batch_size=8, seed=0, device="cpu")
    path = str(tmp_path / "ppo.zip")
    model.save(path)
    policy = make_policy(path, simulator)
    observations, _ = simulator.reset(seed=2)
    actions = policy.act(observations)
    expected, _ = model.predict(observations.reshape(-1, obs_dim), deterministic=True)
    assert actions.shape == (2, 6, 2)
    np.testing.assert_allclose(actions.reshape(-1, 2), expected, rtol=1e-6)
    (tmp_path / "junk.zip").write_bytes(b"PK junk")
    junk = str(tmp_path / "junk.zip")
    # The whole message; inside the parentheses, SB3's own exception type and text.
    prefix = f"cannot load policy from {junk}: not a Stable-Baselines3 PPO model ("
    with pytest.raises(PolicyLoadError, match=rf"^{re.escape(prefix)}\w+: .+\)$"):
        make_policy(junk, simulator)


# ---------------------------------------------------------------- CLI
def test_cli_eval_end_to_end_writes_documented_files(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["eval", "--task", "paper-1-v1", "--episodes", "2", "--horizon", "20",
                 "--seed", "3", "--out", str(out), "--no-progress", "--resamples", "100"])
    assert code == 0
    report = json.loads((out / "scores.json").read_text())
    assert {"version", "seed", "policies", "tasks", "aggregate", "command", "plots", "total_seconds"} <= set(report)
    assert report["policies"] == ["expert", "zero", "random", "scaled-expert:0.5"]
    assert set(report["tasks"]) == {"paper-1-v1"}
    task = report["tasks"]["paper-1-v1"]
    assert {"num_agents", "episodes", "horizon", "policies"} <= set(task)
    assert task["episodes"] == 2 and task["horizon"] == 20
    assert set(SCORE_KEYS) <= set(task["policies"]["random"])
    assert set(report["aggregate"]["random"]) >= {
        "iqm", "mean", "num_scores", "undefined_scores", "error_ratio", "final_error_ratio", "linear_score"}
    assert report["version"] == 2
    assert report["aggregate"]["expert"]["iqm"]["value"] == 1.0
    markdown = (out / "scores.md").read_text()
    assert "| policy | IQM score [95% CI] |" in markdown and "| paper-1-v1 | 6 | random |" in markdown
    assert "| error ratio to expert [95% CI] | final-error ratio to expert [95% CI] |" in markdown
    for plot in report["plots"]:
        assert (out / plot).stat().st_size > 1000
    assert "plots/paper-1-v1_errors.png" in report["plots"]
    assert not [name for name in os.listdir(out) if name.startswith(".tmp-")]
    assert "| expert | 1.000 [1.000, 1.000]" in capsys.readouterr().out


def test_cli_unknown_task_and_missing_checkpoint_exit_2(tmp_path, capsys):
    assert main(["eval", "--task", "nope-v1", "--out", str(tmp_path)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("formation-marl eval: error: unknown task 'nope-v1'; known tasks: paper-1-v1,")
    missing = str(tmp_path / "missing.pt")
    assert main(["eval", "--policy", missing, "--task", "paper-1-v1", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == f"formation-marl eval: error: checkpoint not found: {missing}\n"
    assert main(["eval", "--policy", "nope", "--task", "paper-1-v1", "--out", str(tmp_path)]) == 2
    assert "unknown policy 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "scores.json").exists()


def test_cli_bad_flag_names_the_flag(capsys):
    with pytest.raises(SystemExit) as raised:
        main(["eval", "--episodes", "many"])
    assert raised.value.code == 2
    assert "argument --episodes: invalid int value: 'many'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--no-such-flag"])
    assert "unrecognized arguments: --no-such-flag" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--horizon", "0"])
    assert "argument --horizon: must be >= 1" in capsys.readouterr().err


def test_cli_analyze_forwards_its_arguments(monkeypatch):
    import formation_marl_cli.main as cli

    seen = []
    monkeypatch.setattr(cli, "run_analyze", lambda argv: seen.append(list(argv)) or 0)
    assert main(["analyze", "--x", "1"]) == 0
    assert seen == [["--x", "1"]]


def test_animation_writes_a_gif(tmp_path):
    from eval.plots import animate_episode

    task = get_task("paper-3-v1")
    result = run_policies(task, ["expert"], episodes=1, horizon=10)["expert"]
    written = animate_episode(result.trajectory, task.spec, str(tmp_path / "movie.gif"), max_frames=4)
    assert written[0].endswith("movie.gif")
    assert (tmp_path / "movie.gif").read_bytes()[:6] in (b"GIF87a", b"GIF89a")


def test_predictive_expert_is_the_expert_predicting_half_a_period_ahead():
    simulator = fm.batched_env(3, formation="paper-2", target="figure-eight", dt=0.1)
    observations, _ = simulator.reset(seed=4)
    policy = make_policy("predictive-expert", simulator)
    expected = LimitCycleExpert(simulator, predictive=True).act(observations)
    np.testing.assert_array_equal(policy.act(observations), expected)
    # At dt = 0.1 on a moving target the prediction changes the action.
    assert np.abs(expected - LimitCycleExpert(simulator).act(observations)).max() > 1e-3
