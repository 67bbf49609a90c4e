"""The ``formation-marl eval`` and ``formation-marl tasks`` commands (dispatched by
:mod:`formation_marl_cli.main`).

``formation-marl eval`` with no options scores the bundled baselines (expert, zero, random,
and scaled-expert:0.5, the expert at half gain) on the default suite; ``--policy`` takes a
built-in name or a checkpoint path (repeatable),
``--task`` a task id, a suite name or ``fresh:K[:S]`` (repeatable or comma-separated). Exit codes: 0 on
success, 2 for a usage error (bad flag, unknown task or policy, missing or foreign checkpoint).

The output folder holds one run: ``plots/`` belongs to eval, and the files in it that the run
did not write (an earlier run's plots) are removed once the new report is written.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from typing import Dict, List, Optional, Sequence

DEFAULT_POLICIES = ("expert", "zero", "random", "scaled-expert:0.5")
# Starts per task are simulated as one batch, so memory grows with --episodes; far above any
# useful bootstrap sample, this cap turns a typo (10**12) into a usage error, not a MemoryError.
MAX_EPISODES = 10_000
REFERENCE_POLICIES = ("expert", "zero")


def _eval_parser() -> argparse.ArgumentParser:
    from eval.policies import builtin_policy_names

    parser = argparse.ArgumentParser(
        prog="formation-marl eval",
        description="Score policies against the limit-cycle expert on fixed held-out starts.",
    )
    parser.add_argument(
        "--policy", action="append", metavar="NAME_OR_PATH",
        help=f"a built-in policy ({', '.join(builtin_policy_names())}), a .pt / .zip checkpoint or a "
        f"training output folder (repeatable; default: {', '.join(DEFAULT_POLICIES)})",
    )
    parser.add_argument(
        "--task", action="append", metavar="TASK",
        help="task id (e.g. paper-1-v1), suite (default, paper, moving, random, scale, challenge, all; default = all but challenge) or fresh:K[:S] (K formations outside every suite and family, seed S); repeatable",
    )
    parser.add_argument("--episodes", type=int, default=None, metavar="K", help=f"starts per task, at most {MAX_EPISODES} (default: the task's)")
    parser.add_argument("--horizon", type=int, default=None, metavar="STEPS", help="steps per episode (default: the task's)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seeds the random policy and the bootstrap (>= 0)")
    parser.add_argument(
        "--out", default="results/eval", metavar="DIR",
        help="output folder (default results/eval); a run replaces the previous run's scores and plots there",
    )  # fmt: skip
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (default 2000)")
    parser.add_argument("--no-plots", action="store_true", help="write only scores.json and scores.md")
    parser.add_argument(
        "--plot-workers", type=int, default=None, metavar="P",
        help="processes that draw the plots while the rollouts go on (default: the CPUs available, "
        "at most 8; 0 draws them in this process after each task)",
    )  # fmt: skip
    parser.add_argument("--animate", action="store_true", help="also write a GIF (and MP4 with ffmpeg) per task and policy")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--allow-pickle", action="store_true",
        help="load SB3 .zip models, VecNormalize statistics and RLlib checkpoints with their libraries' own loaders, "
             "which unpickle and so may run code stored in the file: only for your own files (without it, .pt and "
             "SB3 files are read as data and no file runs code)")
    return parser


def _file_label(policy: str) -> str:
    """A file-name-safe label: the checkpoint's base name, or the policy name."""
    is_path = os.sep in policy or policy.endswith((".pt", ".zip"))
    base = os.path.splitext(os.path.basename(policy))[0] if is_path else policy
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", base)


def _unwritable_folder(path: str) -> Optional[str]:
    """Why ``path`` cannot be (or become) an output folder, or ``None`` when it can.

    Checked before any rollout, so a bad ``--out`` fails in a second, not after the run.
    """
    if not path:
        return "must name a folder, got ''"
    existing = os.path.abspath(path)
    while not os.path.exists(existing):
        parent = os.path.dirname(existing)
        if parent == existing:
            break
        existing = parent
    if not os.path.isdir(existing):
        if existing == os.path.abspath(path):
            return f"{path!r} exists and is not a folder"
        return f"cannot create folder {path!r}: {existing!r} is not a folder"
    return None


def _error(message: str) -> int:
    print(f"formation-marl eval: error: {message}", file=sys.stderr)
    return 2


def run_eval(argv: Sequence[str]) -> int:
    """``formation-marl eval``; returns the exit code."""
    from eval.policies import PolicyLoadError, make_policy
    from eval.suite import UnknownTaskError, resolve_tasks

    parser = _eval_parser()
    args = parser.parse_args(list(argv))
    for name in ("episodes", "horizon", "resamples"):
        value = getattr(args, name)
        if value is not None and value < 1:
            parser.error(f"argument --{name}: must be >= 1, got {value}")
    if args.episodes is not None and args.episodes > MAX_EPISODES:
        parser.error(f"argument --episodes: must be <= {MAX_EPISODES}, got {args.episodes}")
    if args.seed < 0:
        parser.error(f"argument --seed: must be >= 0, got {args.seed}")
    if args.plot_workers is not None and args.plot_workers < 0:
        parser.error(f"argument --plot-workers: must be >= 0, got {args.plot_workers}")
    out_problem = _unwritable_folder(args.out)
    if out_problem:
        parser.error(f"argument --out: {out_problem}")
    try:
        tasks = resolve_tasks(args.task or ["default"])
    except UnknownTaskError as error:
        return _error(str(error))
    requested = list(dict.fromkeys(args.policy or DEFAULT_POLICIES))
    report_policies = requested + [name for name in REFERENCE_POLICIES if name not in requested]
    labels: Dict[str, str] = {}
    for name in report_policies:
        label = _file_label(name)
        # Two checkpoints named policy.pt in different folders must not overwrite each other's plots.
        labels[name] = label if label not in labels.values() else f"{label}-{len(labels)}"
    # Load every policy once on a small simulator first, so a bad path fails before any rollout.
    try:
        for name in requested:
            make_policy(name, tasks[0].make_simulator(1), seed=args.seed, allow_pickle=args.allow_pickle)
    except PolicyLoadError as error:
        return _error(str(error))

    from tqdm import tqdm

    from eval.report_files import aggregate_table, write_report
    from eval.scores import build_report, evaluate_policy

    plot_dir = os.path.join(args.out, "plots")
    drawer = None
    if not args.no_plots:
        from eval import plot_jobs
        from eval import plots as plotting

        workers = plot_jobs.default_plot_workers() if args.plot_workers is None else args.plot_workers
        # Started before the rollouts, so the workers draw one task's plots while the next task runs.
        drawer = plot_jobs.PlotDrawer(workers)
        # One style per policy for the whole run: a policy has the same colour in every plot.
        styles = plotting.policy_styles(report_policies)
    plots: List[str] = []
    plot_error = None
    try:
        started = time.perf_counter()
        total_steps = sum(len(report_policies) * (args.horizon or task.horizon) for task in tasks)
        results: Dict[str, Dict[str, object]] = {}
        with tqdm(total=total_steps, desc="eval", unit="step", disable=args.no_progress, leave=False) as bar:
            for task in tasks:
                results[task.task_id] = {}
                for name in report_policies:
                    bar.set_postfix_str(f"{task.task_id} {labels[name]}", refresh=False)
                    last = [0]

                    def advance(done: int, last: List[int] = last) -> None:
                        bar.update(done - last[0])
                        last[0] = done

                    def factory(simulator, name: str = name):
                        return make_policy(name, simulator, seed=args.seed, allow_pickle=args.allow_pickle)

                    try:
                        results[task.task_id][name] = evaluate_policy(
                            task, name, factory, args.episodes, args.horizon, progress=advance
                        )
                    except PolicyLoadError as error:  # e.g. a checkpoint whose obs size fits only some tasks
                        return _error(str(error))
                if drawer is not None:
                    for job in _plot_jobs(task, results[task.task_id], labels, styles, plot_dir, args.seed,
                                          animated=requested if args.animate else ()):  # fmt: skip
                        drawer.submit(job)
        rollout_seconds = time.perf_counter() - started
        if drawer is not None:
            with tqdm(total=drawer.pending, desc="plots", unit="file", disable=args.no_progress, leave=False) as bar:
                try:
                    plots = drawer.finish(progress=lambda done: bar.update(done - bar.n))
                except plot_jobs.PlotError as error:  # the scores are kept; the run fails after writing them
                    plots, plot_error = error.written, error
    finally:
        if drawer is not None:
            drawer.close(cancel=True)
    extra = {
        "command": ["formation-marl", "eval", *argv],
        "rollout_seconds": round(rollout_seconds, 2),
        "total_seconds": round(time.perf_counter() - started, 2),
        "plots": [os.path.relpath(path, args.out) for path in plots],
    }
    replaced = os.path.isfile(os.path.join(args.out, "scores.json"))
    report = build_report(results, report_policies, seed=args.seed, resamples=args.resamples, extra=extra)
    write_report(report, args.out)
    removed = _remove_stale_plots(plot_dir, plots)
    print(aggregate_table(report))
    closing = f"wrote scores.json, scores.md and {len(plots)} plot file(s) to {args.out} in {extra['total_seconds']:.1f} s"
    if replaced:
        closing += " (replaced the previous run's results" + (f"; removed {removed} of its plot file(s)" if removed else "") + ")"
    elif removed:
        closing += f" (removed {removed} earlier plot file(s) from {plot_dir})"
    print(f"\n{closing}")
    if plot_error is not None:
        print(f"formation-marl eval: error: {plot_error}", file=sys.stderr)
        return 1
    return 0


def _plot_jobs(task, by_policy, labels, styles, plot_dir, seed, animated) -> List[object]:
    """The plot files of one task: the error curves of the policies of ``labels`` (name → file
    label, in report order), then each policy's first episode, and its animation for the
    policies in ``animated``."""
    from eval.plot_jobs import animation_job, episode_job, error_curves_job

    jobs = [
        error_curves_job(
            {name: by_policy[name].step_errors for name in labels},
            task.env_config().dt,
            os.path.join(plot_dir, f"{task.task_id}_errors.png"),
            title=f"{task.task_id}: formation error over time\n{task.description}",
            tolerance=task.tolerance,
            seed=seed,
            styles=styles,
        )
    ]
    for name, label in labels.items():
        trajectory = by_policy[name].trajectory
        jobs.append(
            episode_job(
                trajectory, task.spec, os.path.join(plot_dir, f"{task.task_id}_{label}_episode0.png"),
                title=f"{task.task_id}, policy {name}, start 0", safety_radius=task.safety_radius,
            )  # fmt: skip
        )
        if name in animated:
            jobs.append(animation_job(trajectory, task.spec, os.path.join(plot_dir, f"{task.task_id}_{label}_episode0.gif")))
    return jobs


def _remove_stale_plots(plot_dir: str, written: Sequence[str]) -> int:
    """Remove the files in ``plot_dir`` other than ``written`` (an earlier run's plots); returns how many.

    ``plots/`` is eval's own folder: only plain files are removed (and links), never a subfolder.
    """
    if not os.path.isdir(plot_dir):
        return 0
    keep = {os.path.abspath(path) for path in written}
    removed = 0
    for entry in os.scandir(plot_dir):
        if os.path.abspath(entry.path) in keep or entry.is_dir(follow_symlinks=False):
            continue
        os.remove(entry.path)
        removed += 1
    if removed and not keep:
        try:
            os.rmdir(plot_dir)
        except OSError:  # a subfolder someone put there
            pass
    return removed


def run_tasks(argv: Sequence[str]) -> int:
    """``formation-marl tasks``: the suite as a Markdown table."""
    from eval.suite import SUITES, TASKS

    argparse.ArgumentParser(prog="formation-marl tasks", description="List the evaluation tasks.").parse_args(list(argv))
    print("| task | family | N | horizon | starts | description |\n|---|---|---|---|---|---|")
    for task in TASKS.values():
        print(f"| {task.task_id} | {task.family} | {task.num_agents} | {task.horizon} | {task.episodes} | {task.description} |")
    print("\nsuites: " + "; ".join(f"{name} ({len(ids)} tasks)" for name, ids in SUITES.items()))
    return 0
