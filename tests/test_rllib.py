"""``formation-marl train rllib``: runs, faults, the PettingZoo wrapper's fixes, usage errors.

Marked ``rllib`` (deselected by default; ``python -m pytest -m rllib`` in a venv with the
``[rllib]`` extra). Where Ray is missing the Ray-dependent tests are skipped with the reason;
the usage errors that are refused before Ray is imported run everywhere the marker is selected.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from typing import List

import numpy as np
import pytest

pytestmark = pytest.mark.rllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# How long a Ray run may take before a test calls it hung: generous, because Ray starts slowly on
# 2 loaded cores; it guards against hangs and measures nothing.
HANG_GUARD_S = 600
# Small enough for a loaded two-core machine: 960 agent-steps an iteration, a 16-16 network.
TINY_RUN = {"train_batch_size": 960, "minibatch_size": 480, "n_epochs": 1, "horizon": 40, "batch_formations": 4,
            "hidden_sizes": [16, 16], "normaliser_episodes": 2}


def _ray_available() -> bool:
    try:
        import ray.rllib  # noqa: F401
    except ImportError:
        return False
    return True


needs_ray = pytest.mark.skipif(not _ray_available(), reason="Ray RLlib is not installed (pip install -e '.[rllib]')")


def _command(*arguments: str) -> List[str]:
    return [sys.executable, "-m", "formation_marl_cli.main", *arguments]


def _environment() -> dict:
    environment = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1", PYTHONPATH=ROOT)
    environment.setdefault("RAY_DEDUP_LOGS", "0")
    return environment


def _tiny_config(tmp_path, **fields) -> str:
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps({**TINY_RUN, **fields}))
    return str(path)


def _train(tmp_path, out: str, iterations: int, *extra: str, **fields) -> subprocess.Popen:
    return subprocess.Popen(
        _command("train", "rllib", "--task", "paper-1-v1", "--iterations", str(iterations), "--num-env-runners", "2",
                 "--seed", "0", "--out", out, "--config", _tiny_config(tmp_path, **fields), *extra),
        cwd=ROOT, env=_environment(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)


def _finish(process: subprocess.Popen, timeout: float = HANG_GUARD_S) -> str:
    try:
        output, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        output, _ = process.communicate()
        pytest.fail(f"the run did not finish in {timeout} s:\n{output[-4000:]}")
    return output


def _iterations_done(out: str) -> int:
    path = os.path.join(out, "log.csv")
    if not os.path.exists(path):
        return 0
    with open(path, encoding="utf-8") as handle:
        return max(0, len(handle.read().strip().splitlines()) - 1)


def _wait_for(condition, process: subprocess.Popen, timeout: float = HANG_GUARD_S) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        if process.poll() is not None:
            pytest.fail(f"the run ended early (exit {process.returncode}):\n{process.stdout.read()[-4000:]}")
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGKILL)
    pytest.fail("the run did not get there in time")


# ---------------------------------------------------------------------------- runs
@needs_ray
def test_two_iterations_two_runners_write_checkpoints_that_eval_scores(tmp_path):
    out = str(tmp_path / "run")
    output = _finish(_train(tmp_path, out, 2))
    assert "wrote" in output, output[-4000:]
    assert os.path.isfile(os.path.join(out, "checkpoint", "rllib_checkpoint.json"))
    assert os.path.isfile(os.path.join(out, "policy.pt"))
    assert _iterations_done(out) == 2
    snapshots = json.load(open(os.path.join(out, "snapshots", "snapshots.json")))
    assert [entry["iteration"] for entry in snapshots] == [1, 2]
    assert snapshots[1]["step"] > snapshots[0]["step"] > 0

    # The .pt is the RLlib module's deterministic policy, through the shared checkpoint format.
    import torch

    from baselines.learned import TorchMLPPolicy
    from train.rllib.trainer import load_rllib_module

    obs_dim = len(json.load(open(os.path.join(out, "normaliser.json")))["obs_mean"])
    policy = TorchMLPPolicy(os.path.join(out, "policy.pt"), obs_dim)
    module = load_rllib_module(os.path.join(out, "checkpoint"))
    observations = np.random.default_rng(0).normal(size=(5, policy.obs_mean.size))
    normalised = (observations - policy.obs_mean) / policy.obs_std
    expected = module.forward_inference({"obs": torch.as_tensor(normalised, dtype=torch.float32)})["action_dist_inputs"][:, :2]
    np.testing.assert_allclose(policy.act(observations), expected.detach().numpy(), atol=1e-5)

    # The checkpoint unpickles when RLlib restores it: scored only with --allow-pickle.
    checkpoint = os.path.join(out, "checkpoint")
    for policy_path, flags in ((out, []), (checkpoint, ["--allow-pickle"])):
        scores = tmp_path / ("scores-" + os.path.basename(policy_path))
        result = subprocess.run(
            _command("eval", "--policy", policy_path, "--task", "paper-1-v1", "--episodes", "2", "--no-plots",
                     "--no-progress", "--resamples", "50", "--out", str(scores), *flags),
            cwd=ROOT, env=_environment(), capture_output=True, text=True, timeout=HANG_GUARD_S)
        assert result.returncode == 0, result.stderr[-4000:]
        report = json.load(open(scores / "scores.json"))
        assert "paper-1-v1" in json.dumps(report)
    refused = subprocess.run(_command("eval", "--policy", checkpoint, "--task", "paper-1-v1", "--out",
                                      str(tmp_path / "refused")),
                             cwd=ROOT, env=_environment(), capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert refused.returncode == 2 and "RLlib restores a checkpoint by unpickling it" in refused.stderr
    converted = str(tmp_path / "converted.pt")
    result = subprocess.run(_command("convert", checkpoint, "--out", converted, "--allow-pickle"), cwd=ROOT,
                            env=_environment(), capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert result.returncode == 0, result.stderr[-4000:]
    np.testing.assert_array_equal(TorchMLPPolicy(converted, obs_dim).act(observations), policy.act(observations))


@needs_ray
def test_a_killed_env_runner_is_restarted_and_the_run_finishes(tmp_path):
    out = str(tmp_path / "run")
    iterations = 6
    process = _train(tmp_path, out, iterations)
    _wait_for(lambda: _iterations_done(out) >= 1, process)
    pids = json.load(open(os.path.join(out, "env_runner_pids.json")))
    victim = pids["1"]
    os.kill(victim, signal.SIGKILL)
    output = _finish(process)
    assert process.returncode == 0, output[-4000:]
    assert _iterations_done(out) == iterations
    assert os.path.isfile(os.path.join(out, "checkpoint", "rllib_checkpoint.json"))
    assert os.path.isfile(os.path.join(out, "policy.pt"))
    # The loss shows in the log: an iteration with a runner down, or the restart (on a loaded
    # machine a restart can take longer than the rest of this short run).
    with open(os.path.join(out, "log.csv"), encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    lost = [float(row["charts/healthy_env_runners"] or 2) < 2 or float(row["charts/env_runner_restarts"] or 0) > 0
            for row in rows]
    final_pids = json.load(open(os.path.join(out, "env_runner_pids.json")))
    assert any(lost) or final_pids.get("1") not in (None, victim), (pids, final_pids, output[-3000:])


@needs_ray
def test_a_run_killed_whole_resumes_from_its_last_checkpoint(tmp_path):
    out = str(tmp_path / "run")
    iterations = 4
    process = _train(tmp_path, out, iterations)
    _wait_for(lambda: os.path.isfile(os.path.join(out, "checkpoint", "formation_marl_policy.json")), process)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    state = json.load(open(os.path.join(out, "checkpoint", "formation_marl_policy.json")))
    assert 1 <= state["iteration"] < iterations

    resumed = subprocess.run(_command("train", "--resume", out), cwd=ROOT, env=_environment(),
                             capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert resumed.returncode == 0, resumed.stdout[-3000:] + resumed.stderr[-3000:]
    assert f"resuming {out} from iteration {state['iteration']}" in resumed.stdout
    with open(os.path.join(out, "log.csv"), encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert [int(row["iteration"]) for row in rows] == list(range(1, iterations + 1))
    steps = [float(row["step"]) for row in rows]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    final = json.load(open(os.path.join(out, "checkpoint", "formation_marl_policy.json")))
    assert final["iteration"] == iterations
    snapshots = json.load(open(os.path.join(out, "snapshots", "snapshots.json")))
    assert [entry["iteration"] for entry in snapshots] == list(range(1, iterations + 1))
    assert sorted(os.listdir(os.path.join(out, "snapshots"))) == sorted(
        [os.path.basename(entry["path"]) for entry in snapshots] + ["snapshots.json"])


@needs_ray
def test_a_run_joins_an_existing_cluster_by_address(tmp_path):
    """A one-machine cluster of ``ray start --head``; ``ray stop`` at the end ends every Ray
    instance of this machine, so no other Ray run should share the machine with this test."""
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    ray = os.path.join(os.path.dirname(sys.executable), "ray")
    started = subprocess.run([ray, "start", "--head", f"--port={port}", "--num-cpus=3", "--include-dashboard=false",
                              "--disable-usage-stats"], env=_environment(), capture_output=True, text=True, timeout=120)
    try:
        assert started.returncode == 0, started.stderr[-3000:]
        out = str(tmp_path / "run")
        output = _finish(_train(tmp_path, out, 1, "--address", f"127.0.0.1:{port}"))
        assert "wrote" in output, output[-4000:]
        assert os.path.isfile(os.path.join(out, "checkpoint", "rllib_checkpoint.json"))
    finally:
        subprocess.run([ray, "stop"], env=_environment(), capture_output=True, timeout=120)


# ---------------------------------------------------------------------------- the wrapper's faults
@needs_ray
def test_stock_wrapper_and_ours_render():
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    import formation_marl as fm
    from train.rllib.envs import FormationPettingZooEnv

    # The stock wrapper calls render(self.render_mode), its own mode (None): the env renders in its.
    stock = ParallelPettingZooEnv(fm.parallel_env(formation="paper-1", render_mode="rgb_array"))
    stock_frame = stock.render()
    assert isinstance(stock_frame, np.ndarray) and stock_frame.ndim == 3 and stock_frame.shape[-1] == 3
    ours = FormationPettingZooEnv(fm.parallel_env(formation="paper-1", render_mode="rgb_array"), seed=0)
    ours.reset(seed=1)
    frame = ours.render()
    assert isinstance(frame, np.ndarray) and frame.ndim == 3 and frame.shape[-1] == 3


@needs_ray
def test_stock_wrapper_starts_unseeded_and_ours_is_reproducible():
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    import formation_marl as fm
    from train.rllib.envs import FormationPettingZooEnv

    stock = [ParallelPettingZooEnv(fm.parallel_env(formation="paper-1")) for _ in range(2)]
    # Built from fresh OS entropy: two wrappers start from different states.
    assert not np.allclose(stock[0].par_env.positions, stock[1].par_env.positions)
    ours = [FormationPettingZooEnv(fm.parallel_env(formation="paper-1"), seed=7) for _ in range(2)]
    np.testing.assert_array_equal(ours[0].par_env.positions, ours[1].par_env.positions)
    # A later reset without a seed continues the seeded stream, the same in both.
    first = [env.reset()[0]["agent_0"] for env in ours]
    np.testing.assert_array_equal(first[0], first[1])
    assert set(ours[0].possible_agents) == {f"agent_{i}" for i in range(6)}


@needs_ray
def test_batched_env_reports_each_formation_until_it_ends():
    from train.rllib.envs import make_env
    from train.rllib.trainer import RLlibConfig, measure_normalizer

    config = RLlibConfig(task="paper-1-v1", horizon=5, batch_formations=3, normaliser_episodes=1)
    env = make_env({"run": dataclasses.asdict(config), **measure_normalizer(config).checkpoint_fields()})
    observations, _ = env.reset()
    assert len(observations) == 18 and all(value.dtype == np.float32 for value in observations.values())
    for _ in range(5):
        observations, rewards, terminateds, truncateds, _ = env.step({name: np.zeros(2) for name in observations})
        assert set(rewards) == set(observations)
    assert truncateds["__all__"] and not terminateds["__all__"] and env.agents == []
    second, _ = env.reset()
    assert not np.allclose(np.stack(list(second.values())), np.stack(list(observations.values())))


@needs_ray
def test_batched_env_terminates_a_failed_agent_alone_and_drops_it():
    from train.rllib.envs import make_env
    from train.rllib.trainer import RLlibConfig, measure_normalizer

    # paper-1 at dt = 0.05: agent 2 fails at t = 0.1, the end of step 2.
    config = RLlibConfig(task="paper-1-v1", horizon=6, batch_formations=2, normaliser_episodes=1,
                         env_fields=["agent_failures=[[0.1, 2]]", 'failed_agents="vanish"'])
    env = make_env({"run": dataclasses.asdict(config), **measure_normalizer(config).checkpoint_fields()})
    observations, _ = env.reset()
    everyone = {f"f{b}/agent_{i}" for b in range(2) for i in range(6)}
    assert set(observations) == everyone
    reported = []
    for _ in range(6):
        observations, rewards, terminateds, truncateds, _ = env.step({name: np.zeros(2) for name in env.agents})
        reported.append((set(rewards), {name for name, done in terminateds.items() if done and name != "__all__"}))
        assert set(observations) == set(rewards) == set(terminateds) - {"__all__"} == set(truncateds) - {"__all__"}
    failed = {"f0/agent_2", "f1/agent_2"}
    assert reported[0] == (everyone, set()) and reported[1] == (everyone, failed)
    assert all(names == everyone - failed and not done for names, done in reported[2:])
    assert truncateds["__all__"] and not terminateds["__all__"] and env.agents == []
    assert all(truncateds[name] for name in everyone - failed)


@needs_ray
def test_env_fields_reach_the_training_envs_and_bad_ones_name_the_entry():
    from train.common.shell import ConfigError
    from train.rllib.trainer import RLlibConfig

    config = RLlibConfig(task="paper-1-v1", env_fields=["observation_delay=3"]).validate()
    assert config.env_config(config.scenarios()[0]).observation_delay == 3
    with pytest.raises(ConfigError, match="env_fields: formation is set by the trainer's own fields"):
        RLlibConfig(task="paper-1-v1", env_fields=["formation=paper-2"]).validate()
    with pytest.raises(ConfigError, match="env_fields: observation_noise must be"):
        RLlibConfig(task="paper-1-v1", env_fields=["observation_noise=-1"]).validate()


@needs_ray
def test_batched_env_cycles_the_family_formations():
    from train.rllib.envs import make_env
    from train.rllib.trainer import RLlibConfig, measure_normalizer

    config = RLlibConfig(family="small", family_formations=3, horizon=2, batch_formations=2, normaliser_episodes=1)
    env = make_env({"run": dataclasses.asdict(config), **measure_normalizer(config).checkpoint_fields()})
    sizes = [scenario.formation.num_agents for scenario in config.scenarios()]
    seen = []
    for _ in range(3):
        observations, _ = env.reset()
        seen.append(len(observations) // 2)
        assert set(observations) <= set(env.possible_agents)
        while env.agents:
            observations, *_ = env.step({name: np.zeros(2) for name in env.agents})
    assert seen == sizes


# ---------------------------------------------------------------------------- usage errors
def _run(*arguments: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(_command("train", "rllib", *arguments), cwd=ROOT, env=_environment(),
                          capture_output=True, text=True, timeout=timeout)


def test_unknown_task_is_a_usage_error(tmp_path):
    result = _run("--task", "nope-v1", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert "unknown training task 'nope-v1'" in result.stderr and "paper-1" in result.stderr


def test_task_takes_the_suite_paper_and_moving_ids_but_not_its_held_out_formations():
    from train.data.family import training_task_scenario

    assert training_task_scenario("paper-2-v1").target == "figure-eight"
    moving = training_task_scenario("paper-1-figure-eight-v1")
    assert (moving.target, moving.formation.num_agents) == ("figure-eight", 6)
    assert moving.formation == training_task_scenario("paper-1-v1").formation
    for held_out in ("random-n8-v1", "scale-n50-v1"):
        with pytest.raises(ValueError, match="held out"):
            training_task_scenario(held_out)


def test_zero_env_runners_is_a_usage_error(tmp_path):
    result = _run("--task", "paper-1-v1", "--num-env-runners", "0", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert "num_env_runners must be an integer >= 1, got 0" in result.stderr


def test_unreachable_address_fails_fast(tmp_path):
    started = time.monotonic()
    # A port nothing listens on: refused at once (an unroutable host would time out in 3 s).
    result = _run("--task", "paper-1-v1", "--out", str(tmp_path / "run"), "--address", "127.0.0.1:9")
    assert result.returncode == 2
    assert "no Ray cluster answers at 127.0.0.1:9" in result.stderr
    assert time.monotonic() - started < 30


def test_malformed_address_is_a_usage_error(tmp_path):
    result = _run("--task", "paper-1-v1", "--out", str(tmp_path / "run"), "--address", "somewhere")
    assert result.returncode == 2
    assert "address must be HOST:PORT" in result.stderr


def test_check_address_times_out_on_an_unroutable_host():
    from train.common.shell import ConfigError
    from train.rllib.trainer import check_address

    started = time.monotonic()
    with pytest.raises(ConfigError, match="no Ray cluster answers"):
        # TEST-NET-1 (RFC 5737): no Ray head there; the connection is refused or hangs until the timeout.
        check_address("192.0.2.1:6379", timeout=1.0)
    assert time.monotonic() - started < 5


@pytest.mark.skipif(_ray_available(), reason="Ray RLlib is installed here: the missing-Ray message cannot show")
def test_without_ray_the_command_says_how_to_install_it(tmp_path):
    result = _run("--task", "paper-1-v1", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert "Ray RLlib is not installed" in result.stderr and ".[rllib]" in result.stderr


# ---------------------------------------------------------------------------- agents absent from a sample
@needs_ray
def test_agents_absent_from_a_sample_count_zero_steps_not_nan():
    """The per-agent step counts a runner reports after a sample() in which a known agent took no
    step: NaN from RLlib's MetricsLogger (so PPO's int() raises, ray-project/ray issue 62635), 0
    with ``count_absent_agents_as_zero``."""
    from ray.rllib.utils.metrics import NUM_AGENT_STEPS_SAMPLED
    from ray.rllib.utils.metrics.metrics_logger import MetricsLogger

    from train.rllib.trainer import count_absent_agents_as_zero

    def runner_metrics() -> MetricsLogger:
        logger = MetricsLogger()
        for agent in ("f0/agent_0", "f1/agent_0"):
            logger.log_value((NUM_AGENT_STEPS_SAMPLED, agent), 40, reduce="sum")
        logger.reduce()  # the first sample()'s get_metrics()
        logger.log_value((NUM_AGENT_STEPS_SAMPLED, "f0/agent_0"), 40, reduce="sum")  # f1 has ended
        return logger

    stock = runner_metrics().reduce()[NUM_AGENT_STEPS_SAMPLED]
    assert np.isnan(float(stock["f1/agent_0"]))
    with pytest.raises(ValueError, match="NaN"):
        sum(int(count) for count in stock.values())
    logger = runner_metrics()
    assert count_absent_agents_as_zero(metrics_logger=logger, env_runner=None, samples=[]) == 1
    ours = logger.reduce()[NUM_AGENT_STEPS_SAMPLED]
    assert {agent: int(count) for agent, count in ours.items()} == {"f0/agent_0": 40, "f1/agent_0": 0}


@needs_ray
def test_family_run_with_killed_env_runners_finishes(tmp_path):
    """A family run samples whole sample() calls of a smaller formation after a larger one, and so
    without the callback stopped at iteration 4 to 7 of 10 ("cannot convert float NaN to
    integer"), with or without a kill. Env runner 1 is killed after iteration 1 and again once
    it is back."""
    out = str(tmp_path / "run")
    iterations = 10
    config = _tiny_config(tmp_path, family="small", family_formations=3)
    process = subprocess.Popen(
        _command("train", "rllib", "--family", "small", "--iterations", str(iterations), "--num-env-runners", "2",
                 "--seed", "0", "--out", out, "--config", config),
        cwd=ROOT, env=_environment(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    pids_file = os.path.join(out, "env_runner_pids.json")
    victims: List[int] = []
    for _ in range(2):
        _wait_for(lambda: _iterations_done(out) >= 1 and json.load(open(pids_file)).get("1") not in [None, *victims],
                  process)
        victims.append(json.load(open(pids_file))["1"])
        os.kill(victims[-1], signal.SIGKILL)
        if _iterations_done(out) >= iterations - 2:
            break
    output = _finish(process)
    assert process.returncode == 0, output[-4000:]
    assert _iterations_done(out) == iterations
    with open(os.path.join(out, "log.csv"), encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    assert min(float(row["charts/healthy_env_runners"] or 2) for row in rows) < 2, "no iteration ran with a runner lost"
    steps = [float(row["step"]) for row in rows]
    assert steps == sorted(steps) and all(np.isfinite(steps))
