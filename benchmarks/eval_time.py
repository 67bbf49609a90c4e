"""Wall time of the main job, ``formation-marl eval``, with its plots against ``--no-plots``.

Usage (from the repository root)::

    python benchmarks/eval_time.py            # two pairs, back to back
    python benchmarks/eval_time.py --pairs 3 --out /tmp/eval-time

Each pair runs ``python -m formation_marl_cli eval --no-plots`` and then the same command
with its plots, one after the other, so that both see about the same load from other
jobs; the ratio of the two wall times (the whole command, imports included) is the
number that counts. The load average is printed at the start and end of each run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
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


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=2, help="pairs of runs (default 2)")
    parser.add_argument("--out", default="results/eval-time", help="folder for the runs' outputs")
    args = parser.parse_args(argv)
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
