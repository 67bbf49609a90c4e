"""PPO with parameter sharing (train/ppo/trainer.py), SB3 models in eval, and learning curves (train/common/curves.py)."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from stable_baselines3 import PPO  # noqa: E402

import formation_marl as fm  # noqa: E402
from baselines.checkpoints import PolicyLoadError, save_mlp_checkpoint  # noqa: E402
from baselines.learned import SB3Policy, TorchMLPPolicy  # noqa: E402
from baselines.networks import build_mlp  # noqa: E402
from formation_marl.metrics import formation_error, formation_errors  # noqa: E402
from formation_marl_cli.curves import run_curves  # noqa: E402
from train.cli import run_train  # noqa: E402
from train.common.curves import LearningCurve, read_marl_eval, summarize, to_marl_eval  # noqa: E402
from train.ppo.envs import FamilyVecEnv, TaskVecEnv  # noqa: E402
from train.ppo.trainer import PPOConfig, train_ppo  # noqa: E402


def run_ppo(argv):
    return run_train(["ppo", *argv])

OBS_DIM = 23


def small_config(**overrides):
    values = dict(task="paper-1", timesteps=1536, num_envs=2, n_steps=32, batch_size=128, n_epochs=2,
                  hidden_sizes=[16, 16], horizon=50, checkpoint_every_agent_steps=768, snapshot_every_agent_steps=768, seed=3)
    values.update(overrides)
    return PPOConfig(**values)


def weights(path):
    return torch.load(path, weights_only=True)["state_dict"]


def assert_same_weights(first, second):
    assert first.keys() == second.keys()
    for name in first:
        assert torch.equal(first[name], second[name]), name


def observations(count=3, seed=11, **config):
    simulator = fm.batched_env(count, formation=config.pop("formation", "paper-1"), **config)
    obs, _ = simulator.reset(seed=seed)
    return obs


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ppo") / "run")
    train_ppo(small_config(), out, show_progress=False)
    return out


def test_seeded_run_is_deterministic(trained_run, tmp_path):
    again = str(tmp_path / "again")
    train_ppo(small_config(), again, show_progress=False)
    assert_same_weights(weights(os.path.join(trained_run, "policy.pt")), weights(os.path.join(again, "policy.pt")))
    other = str(tmp_path / "other")
    train_ppo(small_config(seed=4), other, show_progress=False)
    first, second = weights(os.path.join(trained_run, "policy.pt")), weights(os.path.join(other, "policy.pt"))
    assert any(not torch.equal(first[name], second[name]) for name in first)


def test_run_writes_its_files(trained_run):
    for name in ("policy.pt", "model.zip", "vecnormalize.pkl", "config.json", "log.csv"):
        assert os.path.isfile(os.path.join(trained_run, name)), name
    snapshots = sorted(os.listdir(os.path.join(trained_run, "snapshots")))
    assert snapshots[0] == "step_0000000000.pt" and len(snapshots) >= 3
    with open(os.path.join(trained_run, "log.csv"), encoding="utf-8") as stream:
        rows = stream.read().splitlines()
    assert rows[0].startswith("step,") and int(rows[-1].split(",")[0]) >= 1536


def test_exported_policy_is_the_deterministic_sb3_action_on_normalised_inputs(trained_run):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from baselines.learned import _spaces_only_vec_env

    model = PPO.load(os.path.join(trained_run, "model.zip"), device="cpu")
    normalizer = VecNormalize.load(os.path.join(trained_run, "vecnormalize.pkl"),
                                   _spaces_only_vec_env(model.observation_space, model.action_space))
    rows = observations(count=4).reshape(-1, OBS_DIM)
    expected, _ = model.predict(normalizer.normalize_obs(rows), deterministic=True)
    exported = TorchMLPPolicy(os.path.join(trained_run, "policy.pt"), OBS_DIM)
    limit = model.action_space.high
    np.testing.assert_allclose(np.clip(exported.act(rows), -limit, limit), expected, rtol=0, atol=1e-5)
    # The divisor is never below the floor: a constant input (the desired radius) is not amplified.
    assert np.all(exported.obs_std >= 1.0 - 1e-12)


def test_eval_of_the_zip_with_its_statistics_matches_the_exported_policy(trained_run):
    from eval.policies import make_policy
    from eval.scores import evaluate_policy
    from eval.suite import get_task

    task = get_task("paper-1-v1")
    zipped = evaluate_policy(task, "zip", lambda sim: make_policy(os.path.join(trained_run, "model.zip"), sim), 2, 40)
    exported = evaluate_policy(task, "pt", lambda sim: make_policy(os.path.join(trained_run, "policy.pt"), sim), 2, 40)
    np.testing.assert_allclose(zipped.metrics["formation_error"], exported.metrics["formation_error"], rtol=1e-5)
    assert make_policy(os.path.join(trained_run, "model.zip"), task.make_simulator(1, 5)).statistics is not None


def test_zip_that_needs_statistics_and_has_none_is_refused(trained_run, tmp_path, capsys):
    lonely = str(tmp_path / "lonely.zip")
    shutil.copy(os.path.join(trained_run, "model.zip"), lonely)
    with pytest.raises(PolicyLoadError, match="VecNormalize"):
        SB3Policy(lonely, OBS_DIM)
    from formation_marl_cli.main import main

    assert main(["eval", "--policy", lonely, "--task", "paper-1-v1", "--episodes", "1", "--no-plots",
                 "--out", str(tmp_path / "eval")]) == 2
    assert "VecNormalize" in capsys.readouterr().err
    # Beside its statistics under the name SB3 users give them, the same model loads.
    shutil.copy(os.path.join(trained_run, "vecnormalize.pkl"), str(tmp_path / "lonely_vecnormalize.pkl"))
    assert SB3Policy(lonely, OBS_DIM).statistics is not None


def bc_checkpoint(path, hidden_sizes=(16, 16)):
    torch.manual_seed(0)
    network = build_mlp(OBS_DIM, hidden_sizes, "tanh")
    rng = np.random.default_rng(0)
    save_mlp_checkpoint(path, network, OBS_DIM, hidden_sizes, "tanh",
                        obs_mean=rng.normal(size=OBS_DIM), obs_std=rng.uniform(0.5, 2.0, size=OBS_DIM))
    return TorchMLPPolicy(path, OBS_DIM)


def test_warm_start_reproduces_the_bc_actions(tmp_path):
    bc = bc_checkpoint(str(tmp_path / "bc.pt"))
    out = str(tmp_path / "warm")
    # The critic warms up for the whole run: the policy must still be the BC network at the end.
    config = small_config(init=str(tmp_path / "bc.pt"), hidden_sizes=[8], critic_warmup_agent_steps=10_000, init_log_std=-2.0)
    train_ppo(config, out, show_progress=False)
    rows = observations(count=4).reshape(-1, OBS_DIM)
    for path in (os.path.join(out, "snapshots", "step_0000000000.pt"), os.path.join(out, "policy.pt")):
        np.testing.assert_allclose(TorchMLPPolicy(path, OBS_DIM).act(rows), bc.act(rows), rtol=1e-5, atol=1e-5)
    zipped = SB3Policy(os.path.join(out, "model.zip"), OBS_DIM, allow_pickle=True)  # SB3's own model, for log_std
    limit = zipped.model.action_space.high
    np.testing.assert_allclose(zipped.act(rows), np.clip(bc.act(rows), -limit, limit), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.exp(zipped.model.policy.log_std.detach().numpy()), np.exp(-2.0), rtol=1e-6)


def exported_algorithm(run_folder):
    return torch.load(os.path.join(run_folder, "policy.pt"), weights_only=False)["extra"]["algorithm"]


def test_a_warm_start_names_what_went_into_the_policy(trained_run, tmp_path):
    bc_checkpoint(str(tmp_path / "bc.pt"))
    from_bc, from_ppo = str(tmp_path / "from-bc"), str(tmp_path / "from-ppo")
    train_ppo(small_config(init=str(tmp_path / "bc.pt"), timesteps=768), from_bc, show_progress=False)
    # PPO continued from a PPO policy trained from scratch is still from scratch.
    train_ppo(small_config(init=os.path.join(trained_run, "policy.pt"), timesteps=768), from_ppo, show_progress=False)
    # BC, then PPO, then PPO again: still a BC warm start continued by PPO.
    from_bc_ppo = str(tmp_path / "from-bc-ppo")
    train_ppo(small_config(init=os.path.join(from_bc, "policy.pt"), timesteps=768), from_bc_ppo, show_progress=False)
    assert exported_algorithm(trained_run) == "ppo"
    assert exported_algorithm(from_bc) == "bc+ppo"
    assert exported_algorithm(from_ppo) == "ppo"
    assert exported_algorithm(from_bc_ppo) == "bc+ppo"


def test_killed_run_resumes_to_the_uninterrupted_weights(trained_run, tmp_path):
    out = str(tmp_path / "killed")
    train_ppo(small_config(), out, stop_at_step=1100, show_progress=False)
    assert not os.path.exists(os.path.join(out, "policy.pt"))
    assert torch.load(os.path.join(out, "checkpoint", "state.pt"), weights_only=False)["num_timesteps"] == 768
    assert run_train(["--resume", out, "--no-progress"]) == 0
    assert_same_weights(weights(os.path.join(trained_run, "policy.pt")), weights(os.path.join(out, "policy.pt")))
    with open(os.path.join(out, "log.csv"), encoding="utf-8") as stream:
        steps = [int(line.split(",")[0]) for line in stream.read().splitlines()[1:]]
    assert steps == sorted(set(steps)), "a resumed run logs each rollout once"


@pytest.mark.parametrize("sample_every", [8, -1])
def test_state_dependent_exploration_resumes_to_the_uninterrupted_weights(sample_every, tmp_path):
    config = small_config(use_sde=True, sde_sample_freq=sample_every, init_log_std=-2.0)
    whole, killed = str(tmp_path / "whole"), str(tmp_path / "killed")
    train_ppo(config, whole, show_progress=False)
    train_ppo(config, killed, stop_at_step=1100, show_progress=False)
    assert run_train(["--resume", killed, "--no-progress"]) == 0
    assert_same_weights(weights(os.path.join(whole, "policy.pt")), weights(os.path.join(killed, "policy.pt")))
    model = PPO.load(os.path.join(whole, "model.zip"), device="cpu")
    assert model.use_sde and model.sde_sample_freq == sample_every
    # One exploration weight per hidden unit of the policy's last layer and per action component.
    assert tuple(model.policy.log_std.shape) == (16, 2)


def test_formation_error_reward_is_minus_the_evaluations_formation_error():
    rows = TaskVecEnv(PPOConfig(task="paper-2", num_envs=3, reward="formation-error", horizon=50))
    rows.reset()
    actions = np.random.default_rng(0).normal(size=(rows.num_envs, 2))
    for _ in range(4):
        rows.step_async(actions)
        _, rewards, _, _ = rows.step_wait()
    simulator = rows.simulator
    target_positions, target_velocities, _ = simulator.target_state
    spec = rows.config.spec
    expected = formation_error(formation_errors(simulator.positions, simulator.velocities, target_positions,
                                                target_velocities, spec), spec)
    np.testing.assert_allclose(rewards.reshape(3, spec.num_agents), -expected[:, None] * np.ones(spec.num_agents),
                               rtol=1e-5)
    assert len(set(np.round(expected, 6))) == 3, "three formations, three errors"


def test_family_rows_stay_fixed_across_formation_redraws(tmp_path):
    out = str(tmp_path / "family")
    config = small_config(task=None, family="small", envs_per_agent_count=1, resample_every=1, timesteps=600, n_steps=8,
                          batch_size=75, snapshot_every_agent_steps=0)
    train_ppo(config, out, show_progress=False)
    assert os.path.isfile(os.path.join(out, "policy.pt"))


def test_each_ended_episode_is_logged_once_in_task_and_family_rows():
    task_rows = TaskVecEnv(small_config(horizon=5))
    family_rows = FamilyVecEnv("small", small_config(task=None, family="small", envs_per_agent_count=1, horizon=5))
    for rows, formations in ((task_rows, 2), (family_rows, sum(slot.num_formations for slot in family_rows.slots))):
        rows.reset()
        for step in range(5):
            assert rows.take_episode_ends() == [], step
            rows.step_async(np.zeros((rows.num_envs, 2)))
            rows.step_wait()
        ends = rows.take_episode_ends()
        assert len(ends) == formations and all(np.isfinite(ends)) and min(ends) > 0
        assert rows.take_episode_ends() == []


@pytest.mark.parametrize("argv, message", [
    (["--task", "paper-9", "--out", "OUT"], "unknown training task"),
    (["--task", "paper-1", "--family", "small", "--out", "OUT"], "give task or family, not both"),
    (["--task", "paper-1", "--timesteps", "0", "--out", "OUT"], "timesteps must be an integer >= 1"),
    (["--task", "paper-1", "--init", "missing.pt", "--out", "OUT"], "init: policy file not found: missing.pt"),
    (["--task", "paper-1", "--use-sde", "--sde-sample-freq", "0", "--out", "OUT"],
     "sde_sample_freq must be -1 (once per rollout) or >= 1 steps, got 0"),
    (["--task", "paper-1", "--sde-sample-freq", "4", "--out", "OUT"], "sde_sample_freq 4 sets gSDE's draws: give use_sde too"),
])
def test_bad_configuration_exits_2_naming_the_field(argv, message, tmp_path, capsys):
    argv = [str(tmp_path / "out") if value == "OUT" else value for value in argv]
    assert run_ppo(argv) == 2
    assert message in capsys.readouterr().err


def test_bad_flag_and_existing_output_exit_2(trained_run, capsys):
    with pytest.raises(SystemExit) as stop:
        run_ppo(["--task", "paper-1", "--timesteps", "many", "--out", "x"])
    assert stop.value.code == 2
    assert run_ppo(["--task", "paper-1", "--out", trained_run]) == 2
    assert "--force" in capsys.readouterr().err
    assert run_train(["ppo", "--task", "paper-1", "--out", trained_run]) == 2


def test_marl_eval_layout_and_round_trip(tmp_path):
    curves = []
    for seed in range(3):
        curve = LearningCurve("ppo", "paper-1-v1", seed)
        for index in range(4):
            curve.add(index * 100, index * 1.5, score=[0.1 * index + 0.01 * seed] * 8, converged=[1.0] * 8)
        curves.append(curve)
    data = to_marl_eval(curves)
    run = data["formation_marl"]["paper-1-v1"]["ppo"]["seed_2"]
    assert list(run)[-1] == "absolute_metrics" and run["step_3"]["step_count"] == 300
    assert run["absolute_metrics"]["score"] == run["step_3"]["score"] and len(run["step_0"]["score"]) == 8
    path = str(tmp_path / "curves.json")
    with open(path, "w", encoding="utf-8") as stream:
        json.dump(data, stream)
    assert [curve.to_dict() for curve in read_marl_eval(path)] == [curve.to_dict() for curve in curves]
    summary = summarize(curves)
    np.testing.assert_allclose(summary.mean, [0.01, 0.11, 0.21, 0.31])
    assert np.all(summary.low < summary.mean) and np.all(summary.high > summary.mean) and summary.seeds == 3


def test_curve_summary_keeps_the_last_point_when_seeds_end_at_different_steps():
    curves = []
    for seed, last in enumerate((330, 310, 320)):
        curve = LearningCurve("dagger", "default", seed)
        for step, score in ((0, 0.5), (100, 0.7), (last, 0.9)):
            curve.add(step, 1.0, score=[score] * 2)
        curves.append(curve)
    summary = summarize(curves)
    # The common range ends at the earliest last step, 310; every seed is interpolated there.
    np.testing.assert_allclose(summary.x, [0, 100, 310])
    np.testing.assert_allclose(summary.mean[:2], [0.5, 0.7])
    assert 0.88 < summary.mean[-1] < 0.9


def test_curves_of_labelled_runs_put_every_algorithm_in_one_marl_eval_file(trained_run, tmp_path, capsys):
    out = str(tmp_path / "both")
    assert run_curves(["--run", f"first={trained_run}", "--run", f"second={trained_run}", "--task", "paper-1-v1",
                       "--episodes", "1", "--every", "99", "--out", out]) == 0
    data = json.loads(open(out + ".marl-eval.json").read())
    runs = data["formation_marl"]["paper-1-v1"]
    assert sorted(runs) == ["first", "second"]
    assert runs["first"] == runs["second"] and list(runs["first"]) == ["seed_3"]
    assert os.path.getsize(out + ".png") > 0
    # The same algorithm and seed twice cannot go into one marl-eval file.
    assert run_curves(["--run", trained_run, "--run", trained_run, "--task", "paper-1-v1", "--episodes", "1",
                       "--every", "99", "--out", str(tmp_path / "twice")]) == 2
    assert "two curves for formation_marl/paper-1-v1/ppo/seed_3" in capsys.readouterr().err
    assert not os.path.exists(str(tmp_path / "twice.curves.json"))


def test_curves_read_a_repeated_task_flag_as_the_comma_separated_list(trained_run, tmp_path):
    files = {}
    for name, task_flags in (("repeated", ["--task", "paper-1-v1", "--task", "paper-2-v1"]),
                             ("commas", ["--task", "paper-1-v1,paper-2-v1"])):
        out = str(tmp_path / name)
        assert run_curves(["--run", trained_run, *task_flags, "--episodes", "1", "--every", "99", "--out", out]) == 0
        data = json.loads(open(out + ".marl-eval.json").read())
        runs = data["formation_marl"]["paper-1-v1,paper-2-v1"]["ppo"]["seed_3"]
        files[name] = {step: values["score"] for step, values in runs.items() if step.startswith("step_")}
    assert files["repeated"] == files["commas"]
    assert all(len(scores) == 2 for scores in files["commas"].values())
