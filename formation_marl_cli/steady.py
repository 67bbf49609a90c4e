"""Steady-state errors of policies on a suite task at another control period.

    python -m formation_marl_cli.steady --task paper-2-v1 --dt 0.1 --policy expert --policy runs/ppo-paper-2-dt0.1

Rolls each policy out from the task's held-out starts (the same starts as
``formation-marl eval``) at control period ``--dt`` for ``--time`` time units and prints,
per policy, a Markdown row: the starts that reached the formation (winding number 1 and
formation error below ``--tolerance`` over the last ``--window`` time units), and over
those starts the largest radial, gap and angular-rate errors over agents and over the
window (the measure of docs/environment.md's steady-error table), with their medians.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Optional, Sequence

import numpy as np

__all__ = ["run_steady"]


def run_steady(argv: Sequence[str]) -> int:
    """Print the steady-error table; returns the exit code (2 for a bad flag or policy)."""
    import torch

    from eval.policies import PolicyLoadError, make_policy
    from eval.rollout import rollout
    from eval.suite import UnknownTaskError, get_task
    from formation_marl.geometry import compute_geometry
    from formation_marl.metrics import formation_error, formation_errors, winding_number

    parser = argparse.ArgumentParser(prog="python -m formation_marl_cli.steady", description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="paper-2-v1")
    parser.add_argument("--dt", type=float, default=0.1)
    parser.add_argument("--policy", action="append", required=True)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--time", type=float, default=80.0, help="time units per episode")
    parser.add_argument("--window", type=float, default=10.0, help="the last time units measured")
    parser.add_argument("--tolerance", type=float, default=0.3,
                        help="reached: winding number 1 and formation error below this over the window (default 0.3: "
                             "the zero-order hold leaves the expert E = 0.14 at dt = 0.1 on paper-2)")
    args = parser.parse_args(list(argv))
    if not args.dt > 0 or not args.time > args.window > 0 or args.episodes < 1:
        parser.error("need --dt > 0, --time > --window > 0 and --episodes >= 1")
    try:
        base = get_task(args.task)
    except UnknownTaskError as error:
        print(f"steady: error: {error.args[0]}", file=sys.stderr)
        return 2
    horizon = int(round(args.time / args.dt))
    window = int(round(args.window / args.dt))
    # Same task id, so the same held-out starts; only the control period and horizon change.
    task = dataclasses.replace(base, config=dict(base.config, dt=args.dt), horizon=horizon)
    spec = task.spec
    torch.set_num_threads(1)
    print(f"{args.task} at dt = {args.dt}, {args.episodes} starts, {args.time:g} time units, last {args.window:g} measured")
    print("| policy | reached | max radial error | median radial error | max gap error | max rate error |")
    print("|---|---|---|---|---|---|")
    for name in args.policy:
        try:
            trajectory = rollout(task, lambda sim, n=name: make_policy(n, sim), args.episodes, horizon)
        except PolicyLoadError as error:
            print(f"steady: error: {error}", file=sys.stderr)
            return 2
        tail = slice(-window, None)
        steps, starts, agents = trajectory.positions[tail].shape[:3]

        def flat(array: np.ndarray, rows: int = steps * starts) -> np.ndarray:
            return array.reshape((rows,) + array.shape[2:])

        geometry = compute_geometry(flat(trajectory.positions[tail]), flat(trajectory.velocities[tail]),
                                    flat(trajectory.target_positions[tail]), flat(trajectory.target_velocities[tail]))
        radial = np.abs(geometry.distance - spec.R).reshape(steps, starts, agents)
        gap = np.abs(geometry.gap_next - spec.d).reshape(steps, starts, agents)
        rate = np.abs(geometry.angular_rate - spec.omega).reshape(steps, starts, agents)
        last_gaps = geometry.gap_next.reshape(steps, starts, agents)[-1]
        errors = formation_error(formation_errors(trajectory.positions[tail], trajectory.velocities[tail],
                                                  trajectory.target_positions[tail], trajectory.target_velocities[tail],
                                                  spec), spec)
        winding = winding_number(last_gaps)
        reached = (winding == 1) & np.all(errors <= args.tolerance, axis=0)
        if reached.any():
            per_start = radial.max(axis=(0, 2))[reached]
            row = (f"{per_start.max():.3e} | {np.median(per_start):.3e} | {gap.max(axis=(0, 2))[reached].max():.3e} | "
                   f"{rate.max(axis=(0, 2))[reached].max():.3e}")
        else:
            row = "– | – | – | –"
        print(f"| {name} | {int(reached.sum())} / {args.episodes} | {row} |")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    return run_steady(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
