"""BenchMARL on the native TorchRL env: every suite task as a BenchMARL task, a seconds-long
``formation-marl train benchmarl`` run, its ``.pt`` export, and ``formation-marl eval`` on it.

Runs where BenchMARL is installed (its own venv: it pins torchrl<0.12)."""

import json

import numpy as np
import pytest
import torch

pytest.importorskip("benchmarl", reason="BenchMARL is not installed (its own venv: pip install -e '.[benchmarl]')")

from benchmarl.experiment import Experiment  # noqa: E402
from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from baselines.learned import TorchMLPPolicy  # noqa: E402
from eval.suite import DEFAULT_SUITE, get_task  # noqa: E402
from formation_marl_cli.main import main as formation_marl  # noqa: E402
from tests.helpers import logged_step  # noqa: E402
from train.benchmarl import run as benchmarl_run  # noqa: E402
from train.benchmarl.config import BenchMARLConfig  # noqa: E402
from train.benchmarl.run import EXPORT_TOLERANCE, build_experiment, export_difference, export_network, export_policy  # noqa: E402
from train.benchmarl.task import FormationTask, make_task  # noqa: E402
from train.common.run_logger import RunLogger  # noqa: E402
from train.common.shell import ConfigError, RunFolder  # noqa: E402

pytestmark = [pytest.mark.benchmarl, pytest.mark.filterwarnings("ignore::DeprecationWarning")]

# A few seconds of training: tiny batches, networks and evaluations.
TINY = ["--frames", "240", "--num-envs", "4", "--frames-per-batch", "120", "--evaluation-every-frames", "120",
        "--evaluation-episodes", "2", "--horizon", "30", "--hidden-sizes", "16", "16", "--normaliser-episodes", "2",
        "--overrides", "experiment.on_policy_n_minibatch_iters=1", "experiment.on_policy_minibatch_size=60",
        "experiment.off_policy_n_optimizer_steps=2", "experiment.off_policy_train_batch_size=32"]


@pytest.mark.parametrize("task_id", DEFAULT_SUITE)
def test_every_suite_task_is_a_benchmarl_task_on_the_native_env(task_id):
    suite_task = get_task(task_id)
    task = make_task(task_id, {**suite_task.config, "max_steps": 5})
    env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    check_env_specs(env)
    num_agents = suite_task.num_agents
    assert task.group_map(env) == {"agent": [f"agent_{i}" for i in range(num_agents)]}
    assert task.observation_spec(env)["agent", "observation"].shape == (num_agents, env.simulator.layout.size)
    assert "state" not in task.observation_spec(env).keys()
    assert task.state_spec(env)["state"].shape == (6 * num_agents + 3,)
    assert task.action_spec(env)["agent", "action"].shape == (num_agents, 2)
    assert task.max_steps(env) == 5 and task.supports_continuous_actions() and not task.supports_discrete_actions()


def test_paper_task_enum_is_the_paper_config():
    task = FormationTask.PAPER_2.get_task(config={"env": {"max_steps": 7}})
    assert task.name == "paper-2-v1"
    assert task.config["env"] == {"formation": "paper-2", "target": "figure-eight", "max_steps": 7}


def _config(**fields):
    values = dict(algorithm="mappo", frames=120, num_envs=4, frames_per_batch=120, evaluation_every_frames=120,
                  evaluation_episodes=2, horizon=30, hidden_sizes=[16, 16], normaliser_episodes=2,
                  overrides=["experiment.off_policy_n_optimizer_steps=2", "experiment.off_policy_train_batch_size=32",
                             "experiment.on_policy_n_minibatch_iters=1", "experiment.on_policy_minibatch_size=60"])
    values.update(fields)
    return BenchMARLConfig(**values).validate()


@pytest.mark.parametrize("algorithm", ["mappo", "isac", "iddpg"])
def test_export_reproduces_the_actors_deterministic_action(algorithm, tmp_path):
    config = _config(algorithm=algorithm)
    experiment = build_experiment(config, str(tmp_path), [])
    torch.manual_seed(1)
    with torch.no_grad():
        for parameter in experiment.policy.parameters():
            parameter.normal_(0.0, 0.5)  # saturate the tanh on some steps, not only its linear part
    path = export_policy(str(tmp_path / "policy.pt"), experiment, config, {"test": True})
    payload = torch.load(path, weights_only=True)
    assert payload["config"]["hidden_sizes"] == [16, 16, 2]
    assert payload["config"]["obs_mean"] is not None and payload["extra"]["algorithm"] == f"benchmarl-{algorithm}"
    assert export_difference(path, experiment) < EXPORT_TOLERANCE


def test_bad_configs_name_the_field():
    for fields, message in (({"algorithm": "qmix"}, "algorithm must be one of"),
                            ({"task": "random-n6-v1"}, "held out"),
                            ({"frames_per_batch": 121}, "multiple of num_envs"),
                            ({"overrides": ["lr=1"]}, "SECTION.FIELD=VALUE")):
        with pytest.raises(ConfigError, match=message):
            _config(**fields)
    with pytest.raises(ConfigError, match="experiment has no field 'not_a_field'"):
        build_experiment(_config(overrides=["experiment.not_a_field=1"]), "/tmp", [])


def test_train_benchmarl_writes_a_policy_that_eval_scores(tmp_path, capsys):
    out = tmp_path / "run"
    code = formation_marl(["train", "benchmarl", "--algorithm", "mappo", "--task", "paper-1-v1", "--seed", "3",
                           *TINY, "--out", str(out), "--no-progress"])
    assert code == 0
    assert sorted(path.name for path in (out / "snapshots").iterdir()) == [
        "step_0000000000.pt", "step_0000000120.pt", "step_0000000240.pt"]
    marl_eval = json.loads((out / "benchmarl.marl-eval.json").read_text())
    assert "formation_marl" in marl_eval and "paper-1-v1" in marl_eval["formation_marl"]
    policy = TorchMLPPolicy(str(out / "policy.pt"), 23)
    assert policy.extra["frames"] == 240 and policy.extra["config"]["seed"] == 3
    assert np.all(np.abs(policy.act(np.zeros((6, 23)))) <= 20.0)
    log = (out / "log.csv").read_text().splitlines()
    assert log[0].startswith("step,agent_steps,wall_seconds") and len(log) == 3
    capsys.readouterr()
    assert formation_marl(["eval", "--policy", str(out), "--task", "paper-1-v1", "--episodes", "2", "--no-plots",
                           "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    scores = json.loads((tmp_path / "eval" / "scores.json").read_text())
    assert str(out) in json.dumps(scores)
    assert RunFolder(str(out)).trainer_name() == "benchmarl"


def test_train_benchmarl_on_a_family_trains_on_its_formations_of_one_agent_count(tmp_path):
    config = _config(family="small", family_agents=5, family_formations=3)
    scenarios = config.scenarios()
    assert config.name == "small-family-n5" and len(scenarios) == 3
    assert all(scenario.formation.num_agents == 5 and scenario.name.startswith("small/") for scenario in scenarios)
    out = tmp_path / "family"
    assert formation_marl(["train", "benchmarl", "--algorithm", "ippo", "--family", "small", "--family-agents", "5",
                           "--family-formations", "3", *TINY, "--out", str(out), "--no-progress"]) == 0
    assert "small-family-n5" in json.loads((out / "benchmarl.marl-eval.json").read_text())["formation_marl"]
    policy = TorchMLPPolicy(str(out / "policy.pt"), 23)
    assert policy.extra["source"] == "small-family-n5" and policy.extra["trainer"] == "benchmarl"
    with pytest.raises(ConfigError, match=r"family_agents must be an integer in \[3, 12\], got 40"):
        _config(family="small", family_agents=40)


def test_a_diverged_run_says_so_and_names_its_last_finite_snapshot(tmp_path, monkeypatch):
    def diverge(experiment):
        for parameter in experiment.policy.parameters():
            parameter.data.fill_(float("nan"))
        raise ValueError("action for agent_0 (env 0) must be finite, got [nan, nan]")

    monkeypatch.setattr(Experiment, "run", diverge)
    folder = RunFolder(str(tmp_path / "run"))
    config = _config()
    folder.start("benchmarl", config, [])
    with pytest.raises(RuntimeError, match=r"training diverged: .* the last finite policy is .*step_0000000000\.pt"):
        benchmarl_run.train_benchmarl(config, folder, show_progress=False)
    assert (tmp_path / "run" / "snapshots" / "step_0000000000.pt").is_file()


def test_reward_scale_reaches_the_learner_and_not_the_logs(tmp_path):
    config = _config(reward_scale=0.25)
    folder = RunFolder(str(tmp_path / "run"))
    folder.start("benchmarl", config, [])
    logger = RunLogger(folder, benchmarl_run.LOG_COLUMNS)
    callback = benchmarl_run._RunCallback(config, folder, logger, 6)
    reward = -torch.arange(2 * 3 * 6, dtype=torch.float32).reshape(2, 3, 6, 1)
    done = torch.tensor([[False, True, False], [True, False, False]]).unsqueeze(-1)
    batch = TensorDict({"next": {"agent": {"reward": reward.clone(), "episode_reward": reward.clone()},
                                 "done": done}}, batch_size=[2, 3])
    callback.on_batch_collected(batch)
    logger.close()
    # BenchMARL computes advantages from the batch after this callback: they see the scaled reward.
    assert torch.equal(batch["next", "agent", "reward"], reward * 0.25)
    assert callback.batch_values["charts/mean_reward"] == pytest.approx(float(reward.mean()))
    assert callback.batch_values["charts/episode_reward_mean"] == pytest.approx(
        float(reward.mean(-2).squeeze(-1)[done.squeeze(-1)].mean()))


def test_actor_output_gain_scales_the_actors_output_layer_and_nothing_else(tmp_path):
    plain, scaled = (export_network(build_experiment(_config(seed=5, actor_output_gain=gain), str(tmp_path),
                                                     []))[0].state_dict() for gain in (None, 0.01))
    assert plain.keys() == scaled.keys()
    for name in plain:
        factor = 0.01 if name.startswith("4.") else 1.0  # 4: the output layer of the 16-16 actor
        torch.testing.assert_close(scaled[name], plain[name] * factor, rtol=1e-6, atol=0.0)


def test_normalize_advantage_reaches_the_ppo_loss_and_is_refused_off_policy(tmp_path):
    for algorithm in ("mappo", "ippo"):
        for flag in (False, True):
            experiment = build_experiment(_config(algorithm=algorithm, normalize_advantage=flag), str(tmp_path), [])
            assert [loss.normalize_advantage for loss in experiment.losses.values()] == [flag]
    with pytest.raises(ConfigError, match="normalize_advantage: only mappo and ippo have advantages, not masac"):
        _config(algorithm="masac", normalize_advantage=True)


# A run of five batches checkpointed after each; the kills fall between checkpoints.
RESUMABLE = ["train", "benchmarl", "--algorithm", "mappo", "--task", "paper-1-v1", "--seed", "3", "--frames", "600",
             "--num-envs", "4", "--frames-per-batch", "120", "--evaluation-every-frames", "240",
             "--checkpoint-every-frames", "120", "--evaluation-episodes", "2", "--horizon", "30", "--hidden-sizes", "16",
             "16", "--normaliser-episodes", "2", "--overrides", "experiment.on_policy_n_minibatch_iters=1",
             "experiment.on_policy_minibatch_size=60", "--no-progress"]


def _subprocess_environment():
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return root, dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1", PYTHONPATH=root)


@pytest.mark.chaos
def test_a_killed_run_resumes_from_its_checkpoint_and_ends_near_the_uninterrupted_weights(tmp_path):
    """Killed twice at seeded points and resumed: every batch is logged once, the same snapshots
    are written, and the weights end near the uninterrupted run's. Not bit for bit: the first
    batch collected after a restore differs from the uninterrupted run's, although the
    optimisers, the envs' simulators, the collector's step and torch's generator are restored
    (docs/reliability.md)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    root, environment = _subprocess_environment()
    command = [sys.executable, "-m", "formation_marl_cli.main"]
    whole, killed = str(tmp_path / "whole"), str(tmp_path / "killed")
    done = subprocess.run([*command, *RESUMABLE, "--out", whole], cwd=root, env=environment, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    rng = np.random.default_rng(52)
    arguments = [*RESUMABLE, "--out", killed]
    kills = 0
    for frames in np.sort(rng.choice([240, 360, 480], size=2, replace=False)):
        process = subprocess.Popen([*command, *arguments], cwd=root, env=environment, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.PIPE, start_new_session=True)
        deadline = time.monotonic() + 300
        while process.poll() is None and logged_step(killed) < frames and time.monotonic() < deadline:
            time.sleep(0.01)
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            kills += 1
        arguments = ["train", "--resume", killed, "--no-progress"]
    assert kills == 2
    resumed = subprocess.run([*command, *arguments], cwd=root, env=environment, capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming" in resumed.stdout
    first = torch.load(os.path.join(whole, "policy.pt"), weights_only=True)["state_dict"]
    second = torch.load(os.path.join(killed, "policy.pt"), weights_only=True)["state_dict"]
    assert first.keys() == second.keys()
    assert max(float((first[key] - second[key]).abs().max()) for key in first) < 1e-3
    frames = [int(line.split(",")[0]) for line in (tmp_path / "killed" / "log.csv").read_text().splitlines()[1:]]
    assert frames == [120, 240, 360, 480, 600], "each batch is logged once across the resumes"
    assert sorted(os.listdir(os.path.join(killed, "snapshots"))) == sorted(os.listdir(os.path.join(whole, "snapshots")))
