"""How often the PettingZoo view's observation box clips: the share of agent-steps with some
component outside the box (:mod:`formation_marl.spaces`), per paper task, under the expert
and under uniform random actions at the limit, from the env's random starts:

    python examples/observation_clip_rate.py --envs 64 --steps 1000

The batched simulator runs ``--envs`` formations for ``--steps`` steps each, resetting each
one that ends; its observations are the ones the PettingZoo env clips.
"""

from __future__ import annotations

import argparse
from typing import Optional, Sequence

import numpy as np

import formation_marl as fm
from baselines import LimitCycleExpert


def clip_counts(task: str, policy: str, envs: int, steps: int, seed: int) -> tuple:
    """``(clipped agent-steps, agent-steps)`` for one paper task and policy."""
    config = fm.PAPER_TASKS[task]
    box = fm.parallel_env(**config).observation_space("agent_0")
    simulator = fm.batched_env(envs, **config)
    observations, _ = simulator.reset(seed=seed)
    expert = LimitCycleExpert(simulator)
    rng = np.random.default_rng(seed + 1)
    limit = simulator.config.max_acceleration
    clipped = total = 0
    for _ in range(steps):
        if policy == "expert":
            actions = expert.act(observations)
        else:
            actions = rng.uniform(-limit, limit, size=observations.shape[:2] + (2,))
        observations, *_ = simulator.step(actions)
        outside = ((observations < box.low) | (observations > box.high)).any(axis=-1)
        clipped += int(outside.sum())
        total += outside.size
    return clipped, total


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64, help="formations run side by side")
    parser.add_argument("--steps", type=int, default=1000, help="steps of each formation")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print("| task | policy | clipped agent-steps | share |")
    print("|---|---|---|---|")
    for task in fm.PAPER_TASKS:
        for policy in ("expert", "random"):
            clipped, total = clip_counts(task, policy, args.envs, args.steps, args.seed)
            print(f"| {task} | {policy} | {clipped} / {total} | {clipped / total:.1e} |")


if __name__ == "__main__":
    main()
