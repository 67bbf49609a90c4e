"""Throughput of formation-marl side by side with its peers, as ratios measured in one run.

Usage (from the repository root; peers from ``pip install -e '.[bench]'``)::

    python benchmarks/throughput.py                 # table, JSON and plot
    python benchmarks/throughput.py --quick         # shorter timings, smaller sweeps
    python benchmarks/throughput.py --no-peers      # formation-marl only

Rates are environment steps per second (one env-step advances one environment of N
agents by one control period); each is the best of ``--repeats`` timed windows of
``--seconds`` seconds, so that other load on the machine costs every contender alike.
Random actions are drawn once, before timing, from a pool the loop cycles through, for
formation-marl and the peers alike, so that no contender pays for a sampler.

Contenders:

* formation-marl PettingZoo ``parallel_env`` (N = 6, the full dict API: a dict of actions
  in, dicts of observations, rewards, flags and infos out) against MPE2
  ``simple_formation_v1`` (N = 6, parallel API, continuous actions).
* ``formation_marl.batched_env`` at B = 4,096, N = 6 (observations, rewards and infos
  computed every step), with random actions and with ``LimitCycleExpert`` in the loop,
  against VMAS ``flocking`` (N = 6, ``n_obstacles=0``, CPU) and, for reference, VMAS ``wheel``;
  and with sensing noise and delay on (``observation_noise=0.01, observation_delay=2``),
  against the nominal batched row of the same run (goal: at least 0.5x).
* Scaling sweeps of formation-marl: cost per agent-step against N at about 25,000 agents
  in all, and against B at N = 6; peak memory per agent (``tracemalloc``, which sees
  numpy's allocations).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import time
import tracemalloc
from dataclasses import asdict, dataclass
from typing import Any, Callable, Dict, List, Optional

# How long idle OpenMP threads spin before they sleep, for every contender alike (numba's
# and torch's GNU OpenMP runtimes read it when they start). Measured here at B = 4,096:
# sleeping at once (OMP_WAIT_POLICY=PASSIVE) halves formation-marl's rate on a quiet
# machine (a worker is woken twice per step), the default spin (300,000) loses a third,
# and a spin long enough to bridge the Python between the kernel's two passes is fastest;
# under heavy load from other jobs PASSIVE was best (5x the default). Set either to override.
if "OMP_WAIT_POLICY" not in os.environ:
    os.environ.setdefault("GOMP_SPINCOUNT", "1000000")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import formation_marl as fm  # noqa: E402
from baselines.policies import LimitCycleExpert  # noqa: E402

ACTION_POOL = 64  # distinct random action sets cycled through by every contender

# Reference rates of the peers on an idle 2-core machine of this kind, for a second,
# conservative ratio when the peers run slower in a given run than they can.
REFERENCE_RATES = {"MPE2 simple_formation_v1 N=6": 1_700.0, "VMAS flocking N=6 B=4096": 220_000.0}


@dataclass
class Timing:
    """One measured rate: ``rate`` env-steps/s, ``agents`` agents per env."""

    name: str
    rate: float
    agents: int
    envs: int

    @property
    def ns_per_agent_step(self) -> float:
        return 1e9 / (self.rate * self.agents)


def _window_rate(step: Callable[[], None], envs_per_call: int, seconds: float) -> float:
    """Env-steps/s of one window of about ``seconds``."""
    calls_per_check = 1
    calls = 0
    start = time.perf_counter()
    while True:
        for _ in range(calls_per_check):
            step()
        calls += calls_per_check
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return calls * envs_per_call / elapsed
        # Check the clock about every 10 ms, not after every call.
        calls_per_check = max(1, int(calls / elapsed * 0.01))


def best_rate(step: Callable[[], None], envs_per_call: int, seconds: float, repeats: int) -> float:
    """Best env-steps/s of ``repeats`` windows of about ``seconds`` each (after a warm-up)."""
    return best_rates([step], envs_per_call, seconds, repeats)[0]


def best_rates(steps: List[Callable[[], None]], envs_per_call: int, seconds: float, repeats: int) -> List[float]:
    """:func:`best_rate` of several contenders whose windows alternate (a, b, a, b, ...), so
    that a ratio between them sees the same load on the machine in every window."""
    for step in steps:
        step()
    best = [0.0] * len(steps)
    for _ in range(repeats):
        for index, step in enumerate(steps):
            best[index] = max(best[index], _window_rate(step, envs_per_call, seconds))
    return best


# ----------------------------------------------------------------------------- formation-marl
def cost_spread(rows: List[Dict[str, Any]]) -> float:
    """Largest over smallest cost per agent-step of a sweep (the scaling goal: within 2)."""
    costs = [row["ns_per_agent_step"] for row in rows]
    return max(costs) / min(costs)


def parallel_api_rate(env: Any, seconds: float, repeats: int) -> float:
    """Env-steps/s of a PettingZoo ParallelEnv stepped with dicts of random actions from a
    pre-drawn pool (the same loop for formation-marl and its peers)."""
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    spaces = {agent: env.action_space(agent) for agent in env.possible_agents}
    pool = [
        {agent: rng.uniform(space.low, space.high).astype(space.dtype) for agent, space in spaces.items()}
        for _ in range(ACTION_POOL)
    ]
    counter = [0]

    def step() -> None:
        counter[0] += 1
        env.step(pool[counter[0] % ACTION_POOL])
        if not env.agents:
            env.reset()

    return best_rate(step, 1, seconds, repeats)


def formation_parallel_env(seconds: float, repeats: int, backend: str = "auto") -> float:
    return parallel_api_rate(fm.parallel_env(formation="paper-1", backend=backend), seconds, repeats)


# The perturbed batched row: sensing noise and an observation delay (docs/challenges.md).
PERTURBED = {"observation_noise": 0.01, "observation_delay": 2}


def batched_step(num_envs: int, num_agents: int, expert: bool = False, backend: str = "auto",
                 **config: Any) -> Callable[[], None]:  # fmt: skip
    """One step of a reset ``batched_env`` of paper-1 (or an N-agent polygon), with random
    actions from a pre-drawn pool or with the expert in the loop."""
    formation = "paper-1" if num_agents == 6 else fm.FormationSpec.regular_polygon(num_agents, omega=-0.2)
    env = fm.batched_env(num_envs, formation=formation, backend=backend, **config)
    observations = [env.reset(seed=0)[0]]
    if expert:
        policy = LimitCycleExpert(env)

        def step() -> None:
            observations[0] = env.step(policy.act(observations[0]))[0]
    else:
        rng = np.random.default_rng(0)
        pool = rng.uniform(-1.0, 1.0, size=(min(ACTION_POOL, 8), num_envs, num_agents, 2))
        counter = [0]

        def step() -> None:
            counter[0] += 1
            env.step(pool[counter[0] % len(pool)])

    return step


def formation_batched(num_envs: int, num_agents: int, seconds: float, repeats: int, expert: bool = False,
                      backend: str = "auto", **config: Any) -> float:  # fmt: skip
    step = batched_step(num_envs, num_agents, expert, backend, **config)
    return best_rate(step, num_envs, seconds, repeats)


def peak_bytes_per_agent(num_envs: int, num_agents: int) -> float:
    """Peak traced memory of building, resetting and stepping a batched env, per agent."""
    formation = "paper-1" if num_agents == 6 else fm.FormationSpec.regular_polygon(num_agents, omega=-0.2)
    actions = np.zeros((num_envs, num_agents, 2))
    gc.collect()
    tracemalloc.start()
    env = fm.batched_env(num_envs, formation=formation)
    env.reset(seed=0)
    for _ in range(3):
        result = env.step(actions)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del env, result
    return (peak - actions.nbytes) / (num_envs * num_agents)


# ----------------------------------------------------------------------------- peers
def mpe2_simple_formation(seconds: float, repeats: int) -> Optional[float]:
    try:
        from mpe2 import simple_formation_v1
    except ImportError:
        return None
    env = simple_formation_v1.parallel_env(N=6, continuous_actions=True, max_cycles=1000)
    return parallel_api_rate(env, seconds, repeats)


def vmas_scenario(scenario: str, num_envs: int, seconds: float, repeats: int, **kwargs) -> Optional[float]:
    try:
        import torch
        import vmas
    except ImportError:
        return None
    env = vmas.make_env(scenario, num_envs=num_envs, device="cpu", continuous_actions=True, seed=0, **kwargs)
    env.reset()
    generator = torch.Generator().manual_seed(0)
    pool = [
        [torch.rand((num_envs, env.get_agent_action_size(agent)), generator=generator) * 2 - 1 for agent in env.agents]
        for _ in range(8)
    ]
    counter = [0]

    def step() -> None:
        counter[0] += 1
        env.step(pool[counter[0] % len(pool)])

    return best_rate(step, num_envs, seconds, repeats)


# ----------------------------------------------------------------------------- report
def ratio(numerator: Optional[float], denominator: Optional[float], digits: int = 1) -> str:
    if numerator is None or denominator is None:
        return "n/a"
    return f"{numerator / denominator:.{digits}f}x"


def rate_text(rate: Optional[float]) -> str:
    return "not installed" if rate is None else f"{rate:,.0f}"


def main(argv: Optional[List[str]] = None) -> Dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="length of one timed window")
    parser.add_argument("--repeats", type=int, default=3, help="timed windows per contender (best is kept)")
    parser.add_argument("--quick", action="store_true", help="short windows and small sweeps")
    parser.add_argument("--no-peers", action="store_true", help="skip MPE2 and VMAS")
    parser.add_argument("--json", default="benchmarks/results.json", help="where to write the numbers")
    parser.add_argument("--plot", default="docs/figures/throughput.png", help="where to draw the sweeps ('' skips)")
    args = parser.parse_args(argv)
    seconds, repeats = (0.3, 2) if args.quick else (args.seconds, args.repeats)
    backend = fm.batched_env(1).backend
    threads = "n/a"
    if backend == "numba":
        import numba

        threads = str(numba.get_num_threads())
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# formation-marl throughput — backend {backend} ({threads} threads), {os.cpu_count()} CPUs, "
          f"{platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT')}, "
          f"load average at start {load:.2f}")  # fmt: skip

    large = 4096
    results: Dict[str, Optional[float]] = {}
    results["formation parallel_env N=6"] = formation_parallel_env(seconds, repeats)
    results["formation parallel_env N=6 (numpy fallback)"] = formation_parallel_env(seconds, repeats, backend="numpy")
    # The nominal and perturbed rows in alternating windows, so that their ratio sees one load.
    nominal, perturbed = best_rates(
        [batched_step(large, 6), batched_step(large, 6, **PERTURBED)], large, seconds, repeats
    )
    results[f"formation batched B={large} N=6 random"] = nominal
    results[f"formation batched B={large} N=6 random, noise 0.01 + delay 2"] = perturbed
    results[f"formation batched B={large} N=6 expert"] = formation_batched(large, 6, seconds, repeats, expert=True)
    results[f"formation batched B={large} N=6 random (numpy fallback)"] = formation_batched(
        large, 6, seconds, repeats, backend="numpy"
    )
    if not args.no_peers:
        results["MPE2 simple_formation_v1 N=6"] = mpe2_simple_formation(seconds, repeats)
        results["VMAS flocking N=6 B=1"] = vmas_scenario("flocking", 1, seconds, repeats, n_agents=6, n_obstacles=0)
        results[f"VMAS flocking N=6 B={large}"] = vmas_scenario(
            "flocking", large, seconds, repeats, n_agents=6, n_obstacles=0
        )
        results[f"VMAS wheel N=6 B={large}"] = vmas_scenario("wheel", large, seconds, repeats, n_agents=6)

    mpe = results.get("MPE2 simple_formation_v1 N=6")
    flocking = results.get(f"VMAS flocking N=6 B={large}")
    mpe_reference = REFERENCE_RATES["MPE2 simple_formation_v1 N=6"]
    flocking_reference = REFERENCE_RATES["VMAS flocking N=6 B=4096"]
    parallel_key, batched_key = "formation parallel_env N=6", f"formation batched B={large} N=6"
    rows = [
        ("formation parallel_env N=6 (dict API)", results[parallel_key], mpe, mpe_reference, "MPE2 (goal 15x)"),
        ("formation parallel_env N=6, numpy fallback", results[parallel_key + " (numpy fallback)"], mpe, mpe_reference, "MPE2"),
        ("MPE2 simple_formation_v1 N=6", mpe, mpe, mpe_reference, "MPE2"),
        (f"formation batched B={large} N=6, random", results[batched_key + " random"], flocking, flocking_reference, "VMAS flocking (goal 15x)"),
        (f"formation batched B={large} N=6, LimitCycleExpert", results[batched_key + " expert"], flocking, flocking_reference, "VMAS flocking (goal 15x)"),
        (f"formation batched B={large} N=6, random, numpy fallback", results[batched_key + " random (numpy fallback)"], flocking, flocking_reference, "VMAS flocking"),
        (f"formation batched B={large} N=6, random, noise 0.01 + delay 2", results[batched_key + " random, noise 0.01 + delay 2"], results[batched_key + " random"], None, "formation batched, random (goal 0.5x)"),
        (f"VMAS flocking N=6 B={large} (no obstacles)", flocking, flocking, flocking_reference, "VMAS flocking"),
        ("VMAS flocking N=6 B=1", results.get("VMAS flocking N=6 B=1"), flocking, flocking_reference, "VMAS flocking B=4096"),
        (f"VMAS wheel N=6 B={large}", results.get(f"VMAS wheel N=6 B={large}"), flocking, flocking_reference, "VMAS flocking B=4096"),
    ]  # fmt: skip
    print()
    print("| contender | env-steps/s | ratio (same run) | ratio (reference peer rate) | against |")
    print("|---|---:|---:|---:|---|")
    for name, rate, peer, reference, against in rows:
        if args.no_peers and rate is None:
            continue
        digits = 2 if rate is not None and peer is not None and rate < peer else 1
        ratios = f"{ratio(rate, peer, digits)} | {ratio(rate, reference, digits)}"
        print(f"| {name} | {rate_text(rate)} | {ratios} | {against} |")

    # Scaling sweeps: cost per agent-step.
    total_agents = 25_000
    agent_counts = [3, 6, 30, 100, 1000] if args.quick else [3, 6, 10, 30, 100, 300, 1000]
    env_counts = [1024, 4096, 16384] if args.quick else [1024, 4096, 16384, 65536]
    sweep_seconds = max(0.2, seconds / 2)
    by_agents = []
    for num_agents in agent_counts:
        num_envs = max(1, total_agents // num_agents)
        rate = formation_batched(num_envs, num_agents, sweep_seconds, repeats)
        by_agents.append(asdict(Timing(f"N={num_agents}", rate, num_agents, num_envs)))
        by_agents[-1]["ns_per_agent_step"] = Timing(f"N={num_agents}", rate, num_agents, num_envs).ns_per_agent_step
    by_envs = []
    for num_envs in env_counts:
        rate = formation_batched(num_envs, 6, sweep_seconds, repeats)
        timing = Timing(f"B={num_envs}", rate, 6, num_envs)
        by_envs.append(dict(asdict(timing), ns_per_agent_step=timing.ns_per_agent_step,
                            bytes_per_agent=peak_bytes_per_agent(num_envs, 6)))  # fmt: skip
    print()
    print(f"Cost per agent-step against N (B = {total_agents:,} // N):")
    print()
    print("| N | B | env-steps/s | ns per agent-step |")
    print("|---:|---:|---:|---:|")
    for row in by_agents:
        print(f"| {row['agents']} | {row['envs']} | {row['rate']:,.0f} | {row['ns_per_agent_step']:.1f} |")
    spread = cost_spread(by_agents)
    print(f"\nmax / min cost per agent-step over N: {spread:.2f} (goal within 2)")
    print()
    print("Cost per agent-step and peak memory against B (N = 6):")
    print()
    print("| B | env-steps/s | ns per agent-step | peak bytes per agent |")
    print("|---:|---:|---:|---:|")
    for row in by_envs:
        print(f"| {row['envs']} | {row['rate']:,.0f} | {row['ns_per_agent_step']:.1f} | {row['bytes_per_agent']:,.0f} |")
    spread_b = cost_spread(by_envs)
    print(f"\nmax / min cost per agent-step over B: {spread_b:.2f} (goal within 2)")

    report = {
        "backend": backend,
        "threads": threads,
        "cpus": os.cpu_count(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "gomp_spincount": os.environ.get("GOMP_SPINCOUNT"),
        "load_average_at_start": load,
        "seconds": seconds,
        "repeats": repeats,
        "rates": results,
        "perturbed_ratio": results[batched_key + " random, noise 0.01 + delay 2"] / results[batched_key + " random"],
        "by_agents": by_agents,
        "by_envs": by_envs,
    }
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json, "w") as handle:
            json.dump(report, handle, indent=2)
    if args.plot:
        plot(report, args.plot)
    return report


def plot(report: Dict, path: str) -> None:
    """Throughput against B (N = 6) and cost per agent-step against N (about 25,000 agents)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    by_envs, by_agents = report["by_envs"], report["by_agents"]
    left.loglog([r["envs"] for r in by_envs], [r["rate"] for r in by_envs], "o-", label="formation-marl")
    flocking = report["rates"].get("VMAS flocking N=6 B=4096")
    if flocking:
        left.loglog([4096], [flocking], "s", color="tab:red", label="VMAS flocking (B=4096)")
    left.set_xlabel("B (environments), N = 6")
    left.set_ylabel("env-steps / s")
    left.set_title("throughput against B")
    left.grid(True, which="both", alpha=0.3)
    left.legend()
    right.semilogx([r["agents"] for r in by_agents], [r["ns_per_agent_step"] for r in by_agents], "o-")
    right.set_xlabel("N (agents per environment), B·N ≈ 25,000")
    right.set_ylabel("ns per agent-step")
    right.set_ylim(bottom=0)
    right.set_title("cost per agent-step against N")
    right.grid(True, which="both", alpha=0.3)
    figure.suptitle(f"formation-marl, backend {report['backend']} ({report['threads']} threads, {report['cpus']} CPUs)")
    figure.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)


if __name__ == "__main__":
    main()
