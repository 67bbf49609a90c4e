"""Where a batched step's time goes, phase by phase, on the compiled path.

Usage (from the repository root)::

    python benchmarks/profile_phases.py              # B = 4,096, N = 6, 300 steps
    python benchmarks/profile_phases.py --steps 1000 --repeats 5

``batched_env(4096, formation="paper-1")`` steps with random actions (drawn before timing)
and with ``LimitCycleExpert`` in the loop; each phase is timed with ``perf_counter`` around
the calls the simulator makes (the kernel's two passes are attributes of its
``FusedKernels``, wrapped here), best of ``--repeats`` runs of ``--steps`` steps:

* ``first pass``: the zero-order-hold step (clip, frame, effort term, integration) and the
  geometry (relative state, distance, heading, angular rate, finiteness of the state);
* ``angles``: the rest of the kernel call (numpy's ``arctan2`` of every agent, the new
  output arrays);
* ``second pass``: neighbour gaps, observation writes, error components, finiteness of the
  outputs, rewards and episode flags;
* ``simulator``: the rest of ``step`` (validation, infos, auto-resets);
* ``expert``: ``LimitCycleExpert.act`` on the observations (the expert row only).

The floor rows time compiled loops over the same ``(B, N)`` agents that do only the named
work: one ``atan2``, ``sin``, ``cos`` and ``sqrt`` per agent (what a step cannot do
without), and writing the observation array alone.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Callable, Dict, List

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numba  # noqa: E402

import formation_marl as fm  # noqa: E402
from baselines.policies import LimitCycleExpert  # noqa: E402

NUM_ENVS = 4096
ACTION_POOL = 8


class PhaseClock:
    """Seconds spent in each wrapped callable."""

    def __init__(self) -> None:
        self.seconds: Dict[str, float] = {}

    def wrap(self, name: str, function: Callable) -> Callable:
        self.seconds.setdefault(name, 0.0)

        def timed(*args, **kwargs):
            started = time.perf_counter()
            result = function(*args, **kwargs)
            self.seconds[name] += time.perf_counter() - started
            return result

        return timed


def phase_seconds(expert: bool, steps: int) -> Dict[str, float]:
    """Seconds per step of each phase over ``steps`` steps (after three warm-up steps)."""
    env = fm.batched_env(NUM_ENVS, formation="paper-1")
    observations = env.reset(seed=0)[0]
    kernels = env._kernels
    clock = PhaseClock()
    kernels.first_pass = clock.wrap("first pass", kernels.first_pass)
    kernels.second_pass = clock.wrap("second pass", kernels.second_pass)
    kernels._run = clock.wrap("kernel call", kernels._run)
    step = clock.wrap("step", env.step)
    pool = np.random.default_rng(0).uniform(-1.0, 1.0, size=(ACTION_POOL, NUM_ENVS, env.num_agents, 2))
    act = clock.wrap("expert", LimitCycleExpert(env).act) if expert else None
    for index in range(3 + steps):
        if index == 3:
            clock.seconds = dict.fromkeys(clock.seconds, 0.0)
        actions = act(observations) if expert else pool[index % ACTION_POOL]
        observations = step(actions)[0]
    seconds = {name: value / steps for name, value in clock.seconds.items()}
    seconds["angles"] = seconds["kernel call"] - seconds["first pass"] - seconds["second pass"]
    seconds["simulator"] = seconds["step"] - seconds["kernel call"]
    return seconds


@numba.njit(parallel=True, cache=False)
def _trig_floor(x, y, out):
    for env in numba.prange(x.shape[0]):
        for agent in range(x.shape[1]):
            angle = np.arctan2(y[env, agent], x[env, agent])
            out[env, agent] = np.sin(angle) + np.cos(angle) + np.sqrt(x[env, agent] ** 2 + y[env, agent] ** 2)


@numba.njit(parallel=True, cache=False)
def _write_floor(x, out):
    for env in numba.prange(out.shape[0]):
        for agent in range(out.shape[1]):
            value = x[env, agent]
            for column in range(out.shape[2]):
                out[env, agent, column] = value


def floor_seconds(repeats: int, calls: int, obs_dim: int) -> Dict[str, float]:
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, NUM_ENVS, 6))
    result: Dict[str, float] = {}
    for name, run in (
        ("floor: atan2 + sin + cos + sqrt", lambda: _trig_floor(x, y, np.empty_like(x))),
        ("floor: write the observations", lambda: _write_floor(x, np.empty((NUM_ENVS, 6, obs_dim)))),
    ):
        run()
        best = float("inf")
        for _ in range(repeats):
            started = time.perf_counter()
            for _ in range(calls):
                run()
            best = min(best, (time.perf_counter() - started) / calls)
        result[name] = best
    return result


def main(argv: List[str] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"# B = {NUM_ENVS}, N = 6, numba {numba.__version__} with {numba.get_num_threads()} threads, "
          f"load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    order = ["first pass", "angles", "second pass", "simulator", "expert"]
    for expert in (False, True):
        best: Dict[str, float] = {}
        for _ in range(args.repeats):
            seconds = phase_seconds(expert, args.steps)
            if not best or seconds["step"] + seconds.get("expert", 0.0) < best["step"] + best.get("expert", 0.0):
                best = seconds
        total = best["step"] + best.get("expert", 0.0)
        print(f"\n{'expert in the loop' if expert else 'random actions'}: {total * 1e3:.3f} ms per step, "
              f"{NUM_ENVS / total:,.0f} env-steps/s")  # fmt: skip
        print("| phase | µs per step | share |\n|---|---:|---:|")
        for name in order:
            if name in best:
                print(f"| {name} | {best[name] * 1e6:,.0f} | {best[name] / total:.0%} |")
    obs_dim = fm.batched_env(1, formation="paper-1").layout.size
    print("\n| floor | µs per step | env-steps/s |\n|---|---:|---:|")
    for name, seconds in floor_seconds(args.repeats, 200, obs_dim).items():
        print(f"| {name} | {seconds * 1e6:,.0f} | {NUM_ENVS / seconds:,.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
