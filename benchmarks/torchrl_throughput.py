"""Frames per second of the native TorchRL env against TorchRL's ``PettingZooWrapper``, one run.

    OMP_NUM_THREADS=1 python benchmarks/torchrl_throughput.py --out benchmarks/torchrl_results.json

A frame is one control step of one formation (all ``N`` agents), TorchRL's ``frames``. Both
envs run ``env.rollout(steps, break_when_any_done=False)`` with TorchRL's random actions on
the same task config (``--task``, episodes of ``--max-steps``, so resets are inside the
timing):

* ``pettingzoo``: ``PettingZooWrapper(formation_marl.parallel_env(...), return_state=True)``,
  one formation a call (the wrapper's per-agent Python loop);
* ``native``: ``formation_marl.torchrl_env(B, ...)`` for each ``B`` of ``--num-envs`` and each
  simulator backend of ``--backends``.

Each measurement is the best of ``--repeats`` timed rollouts after one untimed one (numba's
compilation, caches), all in this process one after another, so the ratios compare runs
that shared the machine the same way; ``uptime`` is recorded because other work on the
machine moves the absolute numbers. Needs the ``[torchrl]`` extra.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from typing import Any, Callable, Dict, List

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from machine_load import uptime  # noqa: E402  (beside this script)


def _frames_per_second(make_env: Callable[[], Any], steps: int, repeats: int) -> float:
    env = make_env()
    env.rollout(min(steps, 20), break_when_any_done=False)
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        best = min(best, time.perf_counter() - started)
    env.close()
    return env.batch_size.numel() * steps / best


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="paper-1-v1", help="an evaluation task id: its formation and target")
    parser.add_argument("--num-envs", default="1,16,64,256", help="batch sizes of the native env, comma-separated")
    parser.add_argument("--backends", default="numpy,numba", help="simulator backends of the native env")
    parser.add_argument("--steps", type=int, default=400, help="steps per timed rollout")
    parser.add_argument("--wrapper-steps", type=int, default=400, help="steps per timed PettingZooWrapper rollout")
    parser.add_argument("--max-steps", type=int, default=200, help="episode length (resets are timed too)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "torchrl_results.json"))
    args = parser.parse_args(argv)

    import torch
    import torchrl
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    import formation_marl
    from eval.suite import get_task

    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
    config = {**get_task(args.task).config, "max_steps": args.max_steps}
    results: Dict[str, Any] = {
        "task": args.task, "max_steps": args.max_steps, "python": platform.python_version(),
        "torch": torch.__version__, "torchrl": torchrl.__version__, "cpus": os.cpu_count(),
        "uptime_before": uptime(), "runs": [],
    }
    for backend in args.backends.split(","):
        wrapper = _frames_per_second(
            lambda backend=backend: PettingZooWrapper(env=formation_marl.parallel_env(**config, backend=backend), use_mask=False,
                                      categorical_actions=False, return_state=True, seed=0),
            args.wrapper_steps, args.repeats)
        results["runs"].append({"env": "pettingzoo", "backend": backend, "num_envs": 1, "frames_per_second": wrapper})
        print(f"pettingzoo  {backend:6s} B=1    {wrapper:10.0f} frames/s", flush=True)
        for num_envs in (int(value) for value in args.num_envs.split(",")):
            native = _frames_per_second(
                lambda num_envs=num_envs, backend=backend: formation_marl.torchrl_env(num_envs, seed=0, backend=backend, **config),
                args.steps, args.repeats)
            results["runs"].append({"env": "native", "backend": backend, "num_envs": num_envs,
                                    "frames_per_second": native, "ratio_to_pettingzoo": native / wrapper})
            print(f"native      {backend:6s} B={num_envs:<4d} {native:10.0f} frames/s  {native / wrapper:6.1f}x", flush=True)
    results["uptime_after"] = uptime()
    with open(args.out, "w", encoding="utf-8") as stream:
        json.dump(results, stream, indent=2)
        stream.write("\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
