"""Chaos for ``formation-marl train rllib`` (the ``[rllib]`` venv): env runners SIGKILLed at
seeded random iterations of a 60-iteration run, and the whole run SIGKILLed at seeded random
iterations and resumed each time, go on to the end and write their checkpoint.

Run with ``OMP_NUM_THREADS=1 python -m pytest -q -m chaos tests/test_rllib_chaos.py``."""

from __future__ import annotations

import json
import os
import signal
import subprocess

import numpy as np
import pytest

from tests.test_rllib import ROOT, _command, _environment, _finish, _iterations_done, _tiny_config, _wait_for, needs_ray

pytestmark = [pytest.mark.rllib, pytest.mark.chaos]

ITERATIONS = 60
KILLS = 3


def _start(arguments, out):
    return subprocess.Popen(_command(*arguments), cwd=ROOT, env=_environment(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _kill_iterations(seed: int) -> list:
    rng = np.random.default_rng([24, seed])
    return sorted(int(k) for k in rng.choice(np.arange(5, ITERATIONS - 10), size=KILLS, replace=False))


@needs_ray
def test_env_runners_killed_at_three_random_iterations_and_a_resume_after_a_loss_finish(tmp_path):
    out = str(tmp_path / "run")
    arguments = ["train", "rllib", "--task", "paper-1-v1", "--iterations", str(ITERATIONS), "--num-env-runners", "2",
                 "--seed", "0", "--out", out, "--config", _tiny_config(tmp_path)]
    process = _start(arguments, out)
    pids_file = os.path.join(out, "env_runner_pids.json")
    killed = []
    for iteration in _kill_iterations(0):
        _wait_for(lambda iteration=iteration: _iterations_done(out) >= iteration, process, timeout=600)
        pids = json.load(open(pids_file))
        victim = pids.get(str(1 + len(killed) % 2))
        if victim is not None:
            os.kill(victim, signal.SIGKILL)
            killed.append(victim)
    # After the last runner loss, the whole run is killed too, then resumed.
    _wait_for(lambda: _iterations_done(out) >= ITERATIONS - 5, process, timeout=600)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert len(killed) == KILLS
    resumed = _start(["train", "--resume", out, "--no-progress"], out)
    output = _finish(resumed, timeout=600)
    assert resumed.returncode == 0, output[-4000:]
    assert _iterations_done(out) == ITERATIONS
    state = json.load(open(os.path.join(out, "checkpoint", "formation_marl_policy.json")))
    assert state["iteration"] == ITERATIONS and os.path.isfile(os.path.join(out, "policy.pt"))


@needs_ray
def test_the_whole_run_killed_at_three_random_iterations_and_resumed_each_time_finishes(tmp_path):
    out = str(tmp_path / "run")
    iterations = 20
    arguments = ["train", "rllib", "--task", "paper-1-v1", "--iterations", str(iterations), "--num-env-runners", "2",
                 "--seed", "0", "--out", out, "--config", _tiny_config(tmp_path)]
    rng = np.random.default_rng([24, 1])
    for kill_at in sorted(int(k) for k in rng.choice(np.arange(2, iterations - 2), size=KILLS, replace=False)):
        process = _start(arguments, out)
        _wait_for(lambda kill_at=kill_at: _iterations_done(out) >= kill_at, process, timeout=600)
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        arguments = ["train", "--resume", out, "--no-progress"]
    process = _start(arguments, out)
    output = _finish(process, timeout=600)
    assert process.returncode == 0, output[-4000:]
    assert _iterations_done(out) == iterations
    state = json.load(open(os.path.join(out, "checkpoint", "formation_marl_policy.json")))
    assert state["iteration"] == iterations
