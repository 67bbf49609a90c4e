"""Profile of one batched step (``cProfile``, sorted by own time) on either backend.

Usage (from the repository root)::

    python benchmarks/profile_step.py numpy 30
    OMP_WAIT_POLICY=PASSIVE python benchmarks/profile_step.py numba 100

B = 4,096 environments of paper-1 (N = 6) with random actions drawn before timing; three
warm-up steps (and numba's compilation) run before the profiler starts.
"""

from __future__ import annotations

import cProfile
import io
import os
import pstats
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import formation_marl as fm  # noqa: E402

NUM_ENVS = 4096
ACTION_POOL = 8


def main() -> int:
    backend = sys.argv[1] if len(sys.argv) > 1 else "numba"
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 100
    simulator = fm.batched_env(NUM_ENVS, formation="paper-1", backend=backend)
    simulator.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1.0, 1.0, size=(ACTION_POOL, NUM_ENVS, simulator.num_agents, 2))
    for index in range(3):
        simulator.step(actions[index])
    profiler = cProfile.Profile()
    started = time.perf_counter()
    profiler.enable()
    for index in range(steps):
        simulator.step(actions[index % ACTION_POOL])
    profiler.disable()
    elapsed = time.perf_counter() - started
    print(f"{simulator.backend}: {steps} steps in {elapsed:.3f} s, {steps * NUM_ENVS / elapsed:,.0f} env-steps/s")
    report = io.StringIO()
    pstats.Stats(profiler, stream=report).sort_stats("tottime").print_stats(9)
    print(report.getvalue())
    return 0


if __name__ == "__main__":
    sys.exit(main())
