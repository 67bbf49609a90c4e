"""``formation-marl dataset`` and ``formation-marl train``.

    formation-marl dataset --task paper-1 --episodes 64 --seed 0 --out data/paper-1
    formation-marl dataset --family general --formations 240 --episodes 16 --seed 0 --out data/general --noise 0.1
    formation-marl dataset --task paper-1 --episodes 8 --seed 0 --out data/paper-1-minari --format minari
    formation-marl dataset --task paper-1 --episodes 16 --seed 0 --quality medium --out data/paper-1-medium
    formation-marl train bc --task paper-1 --out runs/bc-paper-1
    formation-marl train bc --dataset data/paper-1 --out runs/bc-paper-1-file
    formation-marl train dagger --config train/configs/dagger-general.json --out runs/dagger-general
    formation-marl train ppo --config train/configs/paper-1-ppo.json --seed 1 --out runs/paper-1-ppo-s1
    formation-marl train rllib --task paper-1-v1 --iterations 20 --out runs/rllib-paper-1
    formation-marl train offline --algorithm iql --dataset data/paper-1-medium --steps 10000 --seed 0 --out runs/iql
    formation-marl train --resume runs/bc-general

Every trainer runs in the shell of :mod:`train.common.shell`: every config field is a flag
(``formation-marl train TRAINER --help`` lists them with their docs and defaults), flags
override the ``--config`` file, an existing run is never overwritten without ``--force``,
and ``--resume DIR`` continues any trainer's killed run. Exit codes: 0 on success, 2 for a
usage error (bad flag or value, unknown task or family, missing or foreign file, an
existing output).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Optional, Sequence

from train.common.shell import resume_command, run_trainer_command, usage_error
from train.registry import load_trainer, trainer_lines, trainer_names

__all__ = ["TRAIN_USAGE", "run_train", "run_dataset", "main"]

TRAIN_USAGE = f"""usage: formation-marl train {{{','.join(trainer_names())}}} [--help] [FLAGS]
       formation-marl train --resume DIR [--no-progress]

{trainer_lines()}

  --resume DIR   continue the killed run in DIR (any trainer) from its last checkpoint

Run `formation-marl train TRAINER --help` for every flag of a trainer, with its doc and default."""


def run_train(argv: Sequence[str]) -> int:
    """``formation-marl train``; returns the exit code."""
    arguments = list(argv)
    if not arguments or arguments[0] in ("-h", "--help"):
        print(TRAIN_USAGE)
        return 0 if arguments else 2
    if arguments[0] == "--resume":
        rest = arguments[2:]
        if len(arguments) < 2 or any(option != "--no-progress" for option in rest):
            print("formation-marl train: error: --resume DIR continues a run with its saved config; "
                  "give no other option but --no-progress", file=sys.stderr)
            return 2
        return resume_command(load_trainer, trainer_names(), arguments[1],
                              show_progress="--no-progress" not in rest)
    if arguments[0] not in trainer_names():
        print(f"formation-marl train: error: unknown trainer {arguments[0]!r}\n\n{TRAIN_USAGE}", file=sys.stderr)
        return 2
    return run_trainer_command(load_trainer(arguments[0]), arguments[1:])


# ---------------------------------------------------------------------------- dataset
def _dataset_parser() -> argparse.ArgumentParser:
    from train.data.tiers import QUALITIES

    parser = argparse.ArgumentParser(
        prog="formation-marl dataset",
        description="Collect episodes of a behaviour policy (a quality tier) into a data set (native HDF5, or Minari).",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", help="a paper task: paper-1, paper-2, paper-3 (or the -v1 id)")
    source.add_argument("--family", help="a training family of random formations: general, small")
    parser.add_argument("--formations", type=int, default=240, metavar="M", help="formations of the family (default 240)")
    parser.add_argument("--episodes", type=int, required=True, metavar="K", help="starts per formation")
    parser.add_argument("--near-ring-episodes", type=int, default=2, metavar="K",
                        help="starts per large-N family formation (default 2)")
    parser.add_argument("--horizon", type=int, default=600, metavar="STEPS", help="steps per episode (default 600)")
    parser.add_argument("--seed", type=int, required=True, metavar="S", help="seeds the starts and the noise (>= 0)")
    parser.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                        help="DART: executed action = expert + N(0, SIGMA²); the stored label stays the expert's")
    parser.add_argument("--quality", choices=QUALITIES, default="expert",
                        help="the behaviour policy: expert (default), medium (0.6 expert + noise), mixed (medium and "
                             "expert episodes), random (uniform actions), replay (a DAgger run's rollouts); docs/datasets.md")
    parser.add_argument("--format", choices=("native", "minari"), default="native", help="native (HDF5, default) or minari")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--force", action="store_true", help="overwrite an existing data set in DIR")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def run_dataset(argv: Sequence[str]) -> int:
    """``formation-marl dataset``; returns the exit code."""
    import math

    parser = _dataset_parser()
    args = parser.parse_args(list(argv))
    for name in ("formations", "episodes", "near_ring_episodes", "horizon"):
        if getattr(args, name) < 1:
            parser.error(f"argument --{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    if args.seed < 0:
        parser.error(f"argument --seed: must be >= 0, got {args.seed}")
    if not math.isfinite(args.noise) or args.noise < 0:
        parser.error(f"argument --noise: must be a finite number >= 0, got {args.noise}")
    if args.noise > 0 and args.quality != "expert":
        parser.error(f"argument --noise: DART noise is for --quality expert; the {args.quality} tier sets its own behaviour")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"argument --out: {args.out!r} exists and is not a folder")
    from train.data.datasets import NATIVE_FILE, DatasetError, collect_dataset, dataset_id, write_minari, write_native
    from train.data.family import family_scenarios, resolve_task_name, task_scenario

    try:
        if args.task is not None:
            name = resolve_task_name(args.task)
            scenarios = [task_scenario(name)]
        else:
            scenarios = family_scenarios(args.family, args.formations)
            name = f"family-{args.family}"
    except ValueError as error:
        return usage_error("dataset", str(error))
    if args.format == "native":
        destination = os.path.join(args.out, NATIVE_FILE)
    else:
        destination = os.path.join(args.out, *dataset_id(name, args.quality).split("/"))
        try:
            import minari  # noqa: F401
        except ImportError:
            from train.data.datasets import MINARI_EXTRA_MESSAGE

            return usage_error("dataset", MINARI_EXTRA_MESSAGE)
    if os.path.exists(destination) and not args.force:
        return usage_error("dataset", f"{destination} already exists; pass --force to overwrite it")
    from tqdm import tqdm

    from train.data.tiers import REPLAY_ROUNDS

    total = len(scenarios) * (REPLAY_ROUNDS if args.quality == "replay" else 1)
    with tqdm(total=total, desc=f"collect {args.quality}", unit="formation", disable=args.no_progress) as bar:
        dataset = collect_dataset(name, scenarios, args.episodes, args.seed, args.horizon, noise=args.noise,
                                  progress=bar, near_ring_episodes=args.near_ring_episodes, quality=args.quality)
    try:
        written = write_native(destination, dataset) if args.format == "native" else write_minari(args.out, dataset)
    except DatasetError as error:
        return usage_error("dataset", str(error))
    print(f"wrote {written}: {dataset.metadata['num_episodes']} episodes, "
          f"{dataset.metadata['num_agent_steps']} agent-steps, behaviour_score {_number(dataset.metadata['behaviour_score'])}, "
          f"ref_min_score {dataset.metadata['ref_min_score']:.4g}, "
          f"ref_max_score {dataset.metadata['ref_max_score']:.4g}")
    return 0


def _number(value: Optional[float]) -> str:
    return "undefined" if value is None else f"{value:.3f}"


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m train.cli dataset|train ...``."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    if not arguments or arguments[0] not in ("dataset", "train"):
        print("usage: python -m train.cli {dataset,train} [options]", file=sys.stderr)
        return 2
    return run_dataset(arguments[1:]) if arguments[0] == "dataset" else run_train(arguments[1:])


if __name__ == "__main__":
    sys.exit(main())
