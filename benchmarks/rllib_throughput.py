"""RLlib PPO throughput against the number of env runners, beside SB3 PPO on the same task.

    python benchmarks/rllib_throughput.py --out benchmarks/rllib_results.json

For each environment kind (``batched``: the simulator's arrays as one MultiAgentEnv of 8
formations; ``pettingzoo``: one ``ParallelPettingZooEnv`` per env runner; ``pettingzoox8``:
eight of them per env runner, RLlib's own vectorisation) and each number of env runners, one
``formation-marl train rllib`` run on ``--task`` (PPO, batches of ``--batch`` agent-steps,
the same network and epochs everywhere). Reported per run, over the iterations after the
first (which holds the env runners' start-up): agent-steps per second of whole iterations
(sampled and trained), of sampling alone (RLlib's sampling timer) and of the learner update
alone. SB3 PPO (``formation_marl.sb3_vec_env`` + ``stable_baselines3.PPO``) learns the same
number of agent-steps with the same batch, minibatch, epochs and network, in this process.

Runs one after another, never side by side, so that the runs share the cores the same way;
``uptime`` is recorded with every run because other work on the machine moves the numbers.
Needs the ``[rllib]`` extra.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from machine_load import uptime  # noqa: E402  (beside this script)


def _rllib_run(task: str, env: str, runners: int, iterations: int, batch: int, minibatch: int, epochs: int,
               folder: str) -> Dict[str, Any]:
    kind, _, vector = env.partition("x")
    config = {"train_batch_size": batch, "minibatch_size": minibatch, "num_epochs": epochs, "env": kind,
              "horizon": 200, "batch_formations": 8, "num_envs_per_env_runner": int(vector or 1)}
    config_path = os.path.join(folder, f"{env}-{runners}.json")
    with open(config_path, "w", encoding="utf-8") as handle:
        json.dump(config, handle)
    out = os.path.join(folder, f"run-{env}-{runners}")
    load = uptime()
    started = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-m", "formation_marl_cli.main", "train", "rllib", "--task", task, "--iterations",
         str(iterations), "--num-env-runners", str(runners), "--seed", "0", "--out", out, "--config", config_path],
        cwd=ROOT, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    wall = time.perf_counter() - started
    if result.returncode != 0:
        raise RuntimeError(f"train rllib failed ({env}, {runners} runners):\n{result.stderr[-3000:]}")
    with open(os.path.join(out, "log.csv"), encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    steps = [float(row["agent_steps"]) for row in rows]
    later = rows[1:]
    increments = [steps[k] - steps[k - 1] for k in range(1, len(rows))]
    seconds = sum(float(row["charts/iteration_seconds"]) for row in later)
    sample = sum(float(row["charts/sample_seconds"] or "nan") for row in later)
    learn = sum(float(row["charts/learn_seconds"] or "nan") for row in later)
    return {
        "trainer": "rllib", "env": env, "env_runners": runners, "iterations": len(rows),
        "agent_steps": steps[-1], "agent_steps_per_s": sum(increments) / seconds,
        "sampling_agent_steps_per_s": sum(increments) / sample, "learner_agent_steps_per_s": sum(increments) / learn,
        "run_seconds": wall, "uptime": load,
    }


def _sb3_run(task: str, agent_steps: int, batch: int, minibatch: int, epochs: int) -> Dict[str, Any]:
    import torch
    from stable_baselines3 import PPO

    import formation_marl
    from train.data.family import task_scenario

    torch.set_num_threads(1)
    scenario = task_scenario(task)
    formations = 8
    env = formation_marl.sb3_vec_env(formations, formation=scenario.formation, target=scenario.target, max_steps=200)
    rows = env.num_envs
    model = PPO("MlpPolicy", env, n_steps=max(1, batch // rows), batch_size=minibatch, n_epochs=epochs,
                learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, seed=0, device="cpu",
                policy_kwargs={"net_arch": [64, 64], "activation_fn": torch.nn.Tanh}, verbose=0)
    load = uptime()
    started = time.perf_counter()
    model.learn(total_timesteps=agent_steps)
    seconds = time.perf_counter() - started
    return {"trainer": "sb3", "env": "sb3_vec_env", "env_runners": 0, "agent_steps": float(model.num_timesteps),
            "agent_steps_per_s": model.num_timesteps / seconds, "run_seconds": seconds, "uptime": load}


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="paper-1-v1")
    parser.add_argument("--runners", default="1,2", help="numbers of env runners, comma-separated")
    parser.add_argument("--envs", default="batched,pettingzoo,pettingzoox8",
                        help="environment kinds, comma-separated; KINDxM steps M envs in each env runner")
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--batch", type=int, default=4000, help="agent-steps per iteration")
    parser.add_argument("--minibatch", type=int, default=500)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "rllib_results.json"))
    args = parser.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as folder:
        for env in args.envs.split(","):
            for runners in (int(text) for text in args.runners.split(",")):
                entry = _rllib_run(args.task, env, runners, args.iterations, args.batch, args.minibatch, args.epochs,
                                   folder)
                print(json.dumps(entry), flush=True)
                results.append(entry)
    sb3 = _sb3_run(args.task, args.batch * args.iterations, args.batch, args.minibatch, args.epochs)
    print(json.dumps(sb3), flush=True)
    results.append(sb3)
    import ray

    report = {
        "command": "python benchmarks/rllib_throughput.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "task": args.task, "batch": args.batch, "minibatch": args.minibatch, "epochs": args.epochs,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "ray": ray.__version__},
        "results": results,
    }
    with open(args.out, "w", encoding="utf-8") as handle:
        json.dump(report, handle, indent=2)
        handle.write("\n")
    print("| trainer | env | env runners | agent-steps/s (iteration) | sampling | learner | uptime |")
    print("|---|---|---|---|---|---|---|")
    for entry in results:
        print(f"| {entry['trainer']} | {entry['env']} | {entry['env_runners']} | {entry['agent_steps_per_s']:.0f} | "
              f"{entry.get('sampling_agent_steps_per_s', float('nan')):.0f} | "
              f"{entry.get('learner_agent_steps_per_s', float('nan')):.0f} | {entry['uptime'].split('load')[-1]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
