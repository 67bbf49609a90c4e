"""Agent steps per second of BenchMARL MAPPO runs, one config after another in one invocation.

    OMP_NUM_THREADS=1 python benchmarks/benchmarl_speed.py --out benchmarks/benchmarl_speed.json

Each config of ``--configs`` (default: BenchMARL's defaults in
``train/configs/benchmarl-paper-1.json`` first, the 2-core config
``train/configs/benchmarl-paper-1-fast.json`` second) trains ``formation-marl train benchmarl
--algorithm mappo`` for the same ``--frames`` and seed in a fresh process with
``OMP_NUM_THREADS=1`` (the configs set ``threads`` 1), one run after the other, so the ratios
compare runs that shared the machine the same way. A frame is one step of one formation; an
agent step is one step of one agent (a frame of ``paper-1-v1`` is 6 agent steps).

The rates come from BenchMARL's own timers of every iteration (its experiment folder's
``timers_*.csv``): the training loop is collection plus optimisation, BenchMARL's evaluations
are reported apart (each config evaluates as often as it says), and the wall clock of the
whole command (imports, the expert normaliser fit, the export check) beside them. ``uptime``
is recorded because other work on the machine moves the absolute numbers. Needs the
``[benchmarl]`` extra (BenchMARL's venv).
"""

from __future__ import annotations

import argparse
import csv
import glob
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
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from machine_load import uptime  # noqa: E402  (beside this script)

from formation_marl.io import atomic_write_text  # noqa: E402

DEFAULT_CONFIGS = [os.path.join("train", "configs", "benchmarl-paper-1.json"),
                   os.path.join("train", "configs", "benchmarl-paper-1-fast.json")]


def _timer_sum(scalars: str, name: str) -> float:
    with open(os.path.join(scalars, f"{name}.csv"), encoding="utf-8") as stream:
        return sum(float(row[1]) for row in csv.reader(stream))


def _agents_per_frame(run: str) -> int:
    with open(os.path.join(run, "log.csv"), encoding="utf-8") as stream:
        first = next(csv.DictReader(stream))
    return int(float(first["agent_steps"])) // int(float(first["step"]))


def measure(config: str, frames: int, seed: int, run: str) -> Dict[str, Any]:
    """Train ``config`` for ``frames`` into ``run`` in a fresh process; its timers and rates."""
    command = [sys.executable, "-m", "formation_marl_cli", "train", "benchmarl", "--config", config, "--algorithm",
               "mappo", "--frames", str(frames), "--seed", str(seed), "--out", run, "--no-progress"]
    environment = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
        [ROOT, *filter(None, [os.environ.get("PYTHONPATH")])])}
    started = time.perf_counter()
    finished = subprocess.run(command, cwd=ROOT, env=environment, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if finished.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{finished.stderr[-3000:]}")
    folders = glob.glob(os.path.join(run, "benchmarl", "*", "*", "scalars"))
    if len(folders) != 1:
        raise SystemExit(f"expected one BenchMARL scalars folder under {run}, found {folders}")
    scalars = folders[0]
    trained = int(_timer_sum(scalars, "counters_current_frames"))
    agents = _agents_per_frame(run)
    collection = _timer_sum(scalars, "timers_collection_time")
    training = _timer_sum(scalars, "timers_training_time")
    evaluation = _timer_sum(scalars, "timers_evaluation_time")
    with open(config, encoding="utf-8") as stream:
        fields = json.load(stream)
    return {"config": config.replace(os.sep, "/"), "fields": fields, "frames": trained, "agents_per_frame": agents,
            "agent_steps": trained * agents, "collection_seconds": round(collection, 2),
            "optimisation_seconds": round(training, 2), "evaluation_seconds": round(evaluation, 2),
            "command_seconds": round(wall, 1),
            "loop_agent_steps_per_second": round(trained * agents / (collection + training), 1),
            "agent_steps_per_second_with_evaluation": round(trained * agents / (collection + training + evaluation), 1)}


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", nargs="+", default=DEFAULT_CONFIGS,
                        help="train benchmarl --config files; the first is the one the others are compared with")
    parser.add_argument("--frames", type=int, default=48_000,
                        help="frames of every run (a multiple of every config's frames_per_batch)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "benchmarl_speed.json"))
    args = parser.parse_args(argv)

    import benchmarl
    import torch
    import torchrl

    results: Dict[str, Any] = {
        "frames": args.frames, "seed": args.seed, "python": platform.python_version(), "torch": torch.__version__,
        "torchrl": torchrl.__version__, "benchmarl": getattr(benchmarl, "__version__", "unknown"),
        "cpus": os.cpu_count(), "uptime_before": uptime(), "runs": [],
    }
    with tempfile.TemporaryDirectory(prefix="benchmarl-speed-") as scratch:
        for index, config in enumerate(args.configs):
            row = measure(config, args.frames, args.seed, os.path.join(scratch, f"run{index}"))
            row["ratio_to_first"] = round(row["loop_agent_steps_per_second"]
                                          / (results["runs"][0]["loop_agent_steps_per_second"] if results["runs"]
                                             else row["loop_agent_steps_per_second"]), 2)
            results["runs"].append(row)
            print(f"{config}: {row['frames']} frames, loop {row['loop_agent_steps_per_second']:.0f} agent-steps/s "
                  f"({row['ratio_to_first']:.1f}x), collection {row['collection_seconds']} s, optimisation "
                  f"{row['optimisation_seconds']} s, evaluation {row['evaluation_seconds']} s, "
                  f"command {row['command_seconds']} s", flush=True)
    results["uptime_after"] = uptime()
    atomic_write_text(args.out, json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
