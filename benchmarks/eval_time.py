"""Wall time of the main job, ``formation-marl eval``, with its plots against ``--no-plots``.

Usage (from the repository root)::

    python benchmarks/eval_time.py            # two pairs, back to back
    python benchmarks/eval_time.py --pairs 3 --out /tmp/eval-time

Each pair runs ``python -m formation_marl_cli eval --no-plots`` and then the same command
with its plots, one after the other, so that both see about the same load from other
jobs; the ratio of the two wall times (the whole command, imports included) is the
number that counts. The load average is printed at the start and end of each run.

``--cpu`` instead measures the CPU time (``time.process_time``) of the default suite's
rollouts and of drawing its 90 plot files, both in this one process, one after the other:
what the plots cost whichever process draws them.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from typing import List, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def timed_eval(extra: Sequence[str], out: str) -> float:
    """Seconds of one ``eval`` command (its output is thrown away; a failure stops the script)."""
    command = [sys.executable, "-m", "formation_marl_cli", "eval", "--no-progress", "--out", out, *extra]
    started = time.perf_counter()
    subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - started


def load_average() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


def cpu_seconds() -> None:
    """CPU seconds of the default suite's rollouts and of drawing its plots, in this process."""
    import matplotlib

    matplotlib.use("Agg")
    sys.path.insert(0, ROOT)
    from eval import plots
    from eval.cli import DEFAULT_POLICIES, REFERENCE_POLICIES
    from eval.policies import make_policy
    from eval.scores import evaluate_policy
    from eval.suite import resolve_tasks

    policies = list(DEFAULT_POLICIES) + [name for name in REFERENCE_POLICIES if name not in DEFAULT_POLICIES]
    styles = plots.policy_styles(policies)
    tasks = resolve_tasks(["default"])
    started = time.process_time()
    results = {
        task.task_id: {
            name: evaluate_policy(task, name, lambda simulator, name=name: make_policy(name, simulator, seed=0))
            for name in policies
        }
        for task in tasks
    }
    rollouts = time.process_time() - started
    started = time.process_time()
    files = 0
    with tempfile.TemporaryDirectory() as folder:
        for task in tasks:
            by_policy = results[task.task_id]
            plots.plot_error_curves({name: by_policy[name].step_errors for name in policies}, task.env_config().dt,
                                    os.path.join(folder, "errors.png"), title=f"{task.task_id}\n{task.description}",
                                    tolerance=task.tolerance, styles=styles)  # fmt: skip
            for name in policies:
                plots.plot_episode(by_policy[name].trajectory, task.spec, os.path.join(folder, "episode.png"),
                                   title=f"{task.task_id}, policy {name}, start 0", safety_radius=task.safety_radius)  # fmt: skip
            files += 1 + len(policies)
    drawing = time.process_time() - started
    print(f"CPU time in one process: rollouts {rollouts:.1f} s, {files} plot files {drawing:.1f} s "
          f"(load average {load_average():.2f})")  # fmt: skip


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=2, help="pairs of runs (default 2)")
    parser.add_argument("--out", default="results/eval-time", help="folder for the runs' outputs")
    parser.add_argument("--cpu", action="store_true", help="CPU time of rollouts and plots in this process instead")
    args = parser.parse_args(argv)
    if args.cpu:
        cpu_seconds()
        return 0
    print(f"# formation-marl eval wall time, {os.cpu_count()} CPUs, Python {sys.version.split()[0]}")
    print("| pair | --no-plots (s) | with plots (s) | ratio | load average (start → end) |")
    print("|---:|---:|---:|---:|---|")
    for pair in range(1, args.pairs + 1):
        start_load = load_average()
        without = timed_eval(["--no-plots"], os.path.join(args.out, f"pair{pair}-no-plots"))
        with_plots = timed_eval([], os.path.join(args.out, f"pair{pair}-plots"))
        print(f"| {pair} | {without:.1f} | {with_plots:.1f} | {with_plots / without:.2f}x | "
              f"{start_load:.2f} → {load_average():.2f} |", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
