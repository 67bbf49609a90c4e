"""Chaos: training runs SIGKILLed at seeded random points and resumed with
``formation-marl train --resume`` end with the weights of an uninterrupted run (BC, DAgger,
PPO, offline and evolution strategies promise an exact resume); a kill while a checkpoint is written leaves the previous
one usable. RLlib's faults (a lost env runner, the whole run killed) are in
``tests/test_rllib_chaos.py`` in the ``[rllib]`` venv.

Run with ``python -m pytest -q -m chaos`` (docs/reliability.md, "Faults during training")."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from typing import List

import numpy as np
import pytest

from tests.helpers import logged_step

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.chaos

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KILLS = 3
TRAINERS = {
    "bc": ["--task", "paper-1", "--episodes", "2", "--horizon", "20", "--hidden-sizes", "16", "--batch-size", "64",
           "--steps", "3000", "--log-every-minibatches", "50", "--checkpoint-every-minibatches", "100", "--seed", "5"],
    "dagger": ["--task", "paper-1", "--episodes", "2", "--horizon", "20", "--hidden-sizes", "16", "--batch-size", "64",
               "--steps", "1200", "--rounds", "3", "--steps-per-round", "600", "--log-every-minibatches", "50",
               "--checkpoint-every-minibatches", "100", "--seed", "5"],
    "ppo": ["--task", "paper-1", "--timesteps", "40000", "--num-envs", "4", "--n-steps", "64", "--batch-size", "512",
            "--n-epochs", "2", "--hidden-sizes", "16", "--horizon", "60", "--checkpoint-every-agent-steps", "3000",
            "--snapshot-every-agent-steps", "0", "--seed", "5"],
    "es": ["--formations", "3", "--large-agent-counts", "--alternating-formations", "1", "--formations-per-generation",
           "2", "--episodes", "2", "--horizon", "40", "--population", "3", "--hidden-sizes", "8", "--generations", "40",
           "--checkpoint-every-generations", "3", "--snapshot-every-generations", "10", "--selection-formations", "2",
           "--selection-agent-counts", "--selection-episodes", "2", "--seed", "5"],
    "apg": ["--formations", "3", "--large-agent-counts", "--alternating-formations", "1", "--formations-per-iteration",
            "2", "--episodes", "2", "--horizon", "20", "--hidden-sizes", "8", "--iterations", "30",
            "--checkpoint-every-iterations", "3", "--snapshot-every-iterations", "10", "--selection-formations", "2",
            "--selection-agent-counts", "--selection-episodes", "2", "--seed", "5"],
}
# The log row a kill waits for, as a fraction of the run's last step (drawn from a seeded generator).
LAST_STEP = {"bc": 3000, "dagger": 3000, "ppo": 40000, "es": 40, "apg": 30}


def _command(*arguments: str) -> List[str]:
    return [sys.executable, "-m", "formation_marl_cli.main", *arguments]


def _environment() -> dict:
    return dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1", PYTHONPATH=ROOT)


def _run_to_step_and_kill(arguments: List[str], out: str, step: int) -> bool:
    """Start ``arguments``; SIGKILL the process group once ``log.csv`` reaches ``step``.
    Returns whether it was killed (``False``: it finished first)."""
    process = subprocess.Popen(_command(*arguments), cwd=ROOT, env=_environment(), stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 300
    while process.poll() is None and time.monotonic() < deadline:
        if logged_step(out) >= step:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            return True
        time.sleep(0.02)
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
        pytest.fail(f"{arguments} did not reach step {step} in time")
    assert process.returncode == 0, process.stderr.read().decode()[-3000:]
    return False


def _weights(path: str) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


@pytest.mark.parametrize("trainer", sorted(TRAINERS))
def test_a_run_killed_three_times_and_resumed_ends_with_the_uninterrupted_weights(trainer, tmp_path):
    whole, killed = str(tmp_path / "whole"), str(tmp_path / "killed")
    flags = [*TRAINERS[trainer], "--no-progress"]
    done = subprocess.run(_command("train", trainer, *flags, "--out", whole), cwd=ROOT, env=_environment(),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    rng = np.random.default_rng([24, sorted(TRAINERS).index(trainer)])
    kill_steps = np.sort(rng.uniform(0.1, 0.9, size=KILLS)) * LAST_STEP[trainer]
    kills = 0
    arguments = ["train", trainer, *flags, "--out", killed]
    for step in kill_steps:
        kills += _run_to_step_and_kill(arguments, killed, int(step))
        arguments = ["train", "--resume", killed, "--no-progress"]
    resumed = subprocess.run(_command(*arguments), cwd=ROOT, env=_environment(), capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert kills == KILLS
    first, second = _weights(os.path.join(whole, "policy.pt")), _weights(os.path.join(killed, "policy.pt"))
    assert first.keys() == second.keys() and all(torch.equal(first[key], second[key]) for key in first)
    with open(os.path.join(killed, "log.csv"), newline="", encoding="utf-8") as stream:
        steps = [int(float(row["step"])) for row in csv.DictReader(stream)]
    assert steps == sorted(set(steps)), "each step is logged once across the resumes"


PARTIAL_WRITE = r"""
import os, sys, time
from train.common.shell import RunFolder
folder = RunFolder(sys.argv[1])

def write(temporary):
    with open(temporary, "wb") as stream:
        stream.write(b"half a checkpoint")
        stream.flush()
        open(sys.argv[2], "w").close()
        time.sleep(60)

folder.save("state.pt", write)
"""


def test_a_kill_while_a_checkpoint_is_written_leaves_the_previous_one_usable(tmp_path):
    out = str(tmp_path / "run")
    flags = [*TRAINERS["bc"], "--steps", "400", "--no-progress"]
    assert _run_to_step_and_kill(["train", "bc", *flags, "--out", out], out, 200)
    state = os.path.join(out, "state.pt")
    before = open(state, "rb").read()
    ready = str(tmp_path / "writing")
    writer = subprocess.Popen([sys.executable, "-c", PARTIAL_WRITE, out, ready], cwd=ROOT, env=_environment(),
                              start_new_session=True)
    deadline = time.monotonic() + 60
    while not os.path.exists(ready) and time.monotonic() < deadline:
        time.sleep(0.02)
    os.killpg(writer.pid, signal.SIGKILL)
    writer.wait()
    assert open(state, "rb").read() == before
    resumed = subprocess.run(_command("train", "--resume", out, "--no-progress"), cwd=ROOT, env=_environment(),
                             capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    whole = str(tmp_path / "whole")
    done = subprocess.run(_command("train", "bc", *flags, "--out", whole), cwd=ROOT, env=_environment(),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    first, second = _weights(os.path.join(whole, "policy.pt")), _weights(os.path.join(out, "policy.pt"))
    assert all(torch.equal(first[key], second[key]) for key in first)
