"""``formation-marl dataset`` and ``formation-marl train bc|dagger``.

    formation-marl dataset --task paper-1 --episodes 64 --seed 0 --out data/paper-1
    formation-marl dataset --family general --formations 240 --episodes 16 --seed 0 --out data/general --noise 0.1
    formation-marl dataset --task paper-1 --episodes 8 --seed 0 --out data/paper-1-minari --format minari
    formation-marl train bc --task paper-1 --out runs/bc-paper-1
    formation-marl train bc --dataset data/paper-1 --out runs/bc-paper-1-file
    formation-marl train bc --config train/configs/bc-general.json --out runs/bc-general
    formation-marl train dagger --config train/configs/dagger-general.json --out runs/dagger-general
    formation-marl train --resume runs/bc-general

Every field of :class:`train.imitation.TrainConfig` has a flag (``--hidden-sizes 256,256``);
flags override the ``--config`` file. An existing output is never overwritten without
``--force``. Exit codes: 0 on success, 2 for a usage error (bad flag or value, unknown
task or family, missing or foreign file, an existing output).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
from typing import Any, Dict, Optional, Sequence

from train.config_files import field_docs, flag_type

__all__ = ["run_train", "run_dataset", "main"]

RUN_FILES = ("policy.pt", "state.pt", "config.json", "log.csv")


def _error(command: str, message: str) -> int:
    print(f"formation-marl {command}: error: {message}", file=sys.stderr)
    return 2


def _train_parser() -> argparse.ArgumentParser:
    from train.imitation import TrainConfig

    parser = argparse.ArgumentParser(
        prog="formation-marl train",
        description="Imitation learning of the limit-cycle expert: behaviour cloning or DAgger.",
    )
    parser.add_argument("algorithm", nargs="?", choices=("bc", "dagger"), help="bc or dagger (omit with --resume)")
    parser.add_argument("--config", metavar="FILE", help="a JSON file of TrainConfig fields (flags override it)")
    parser.add_argument("--out", metavar="DIR", help="output folder (policy.pt, config.json, log.csv, state.pt)")
    parser.add_argument("--resume", metavar="DIR", help="continue the killed run in DIR with its saved config")
    parser.add_argument("--force", action="store_true", help="overwrite an existing run in --out")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    docs = field_docs(TrainConfig)
    group = parser.add_argument_group("training configuration (train.imitation.TrainConfig)")
    for field in dataclasses.fields(TrainConfig):
        if field.name == "algorithm":
            continue
        group.add_argument(f"--{field.name.replace('_', '-')}", dest=field.name, type=flag_type(field, {"round_formations": int}),
                           default=None, help=docs.get(field.name, ""))
    return parser


def _existing_run(folder: str) -> bool:
    return os.path.isdir(folder) and any(os.path.exists(os.path.join(folder, name)) for name in RUN_FILES)


def _clear_run(folder: str) -> None:
    for name in os.listdir(folder):
        path = os.path.join(folder, name)
        if name in RUN_FILES or (name.startswith("round_") and name.endswith(".pt")):
            os.remove(path)
        elif name == "data" and os.path.isdir(path):
            shutil.rmtree(path)


def run_train(argv: Sequence[str]) -> int:
    """``formation-marl train``; returns the exit code (``train ppo ...`` goes to :func:`train.ppo.run_ppo`)."""
    if list(argv)[:1] == ["ppo"]:
        from train.ppo import run_ppo

        return run_ppo(list(argv)[1:])
    if list(argv)[:1] == ["rllib"]:
        from train.rllib import run_rllib

        return run_rllib(list(argv)[1:])
    from train.imitation import CONFIG_FILE, STATE_FILE, ConfigError, TrainConfig, load_config, train

    parser = _train_parser()
    args = parser.parse_args(list(argv))
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
                 if f.name != "algorithm" and getattr(args, f.name) is not None}
    if args.resume is not None:
        if args.algorithm is not None or args.config is not None or args.out is not None or overrides or args.force:
            parser.error("argument --resume: continues a run with its saved config; give no other option but --no-progress")
        folder = args.resume
        if not os.path.isdir(folder):
            return _error("train", f"cannot resume: {folder} is not a folder")
        state = os.path.join(folder, STATE_FILE)
        if not os.path.isfile(state) or not os.path.isfile(os.path.join(folder, CONFIG_FILE)):
            return _error("train", f"cannot resume: {folder} holds no {STATE_FILE} and {CONFIG_FILE} of a training run")
        try:
            values = load_config(os.path.join(folder, CONFIG_FILE))
            config = TrainConfig(**values).validate()
        except (ConfigError, TypeError) as error:
            return _error("train", str(error))
        try:
            path = train(config, folder, resume=True, show_progress=not args.no_progress)
        except Exception as error:  # a damaged state.pt: torch raises many types
            if isinstance(error, KeyboardInterrupt):
                raise
            return _error("train", f"cannot resume from {state}: {type(error).__name__}: {error}")
        print(f"wrote {path}")
        return 0
    if args.algorithm is None:
        parser.error("the algorithm (bc or dagger) is required unless --resume is given")
    if args.out is None:
        parser.error("the following arguments are required: --out")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"argument --out: {args.out!r} exists and is not a folder")
    values: Dict[str, Any] = {}
    try:
        if args.config is not None:
            values = load_config(args.config)
        values.update(overrides)
        values["algorithm"] = args.algorithm
        config = TrainConfig(**values).validate()
    except (ConfigError, TypeError) as error:
        return _error("train", str(error))
    if config.dataset is not None and config.algorithm == "bc":
        from train.datasets import DatasetError, load_native

        try:
            load_native(config.dataset)
        except DatasetError as error:
            return _error("train", str(error))
    if _existing_run(args.out):
        if not args.force:
            return _error("train", f"{args.out} already holds a training run; pass --force to overwrite it "
                                   f"or --resume {args.out} to continue it")
        _clear_run(args.out)
    path = train(config, args.out, show_progress=not args.no_progress)
    print(f"wrote {path}")
    return 0


# ---------------------------------------------------------------------------- dataset
def _dataset_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="formation-marl dataset",
        description="Collect expert episodes into a data set (native HDF5, or Minari).",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--task", help="a paper task: paper-1, paper-2, paper-3 (or the -v0 id)")
    source.add_argument("--family", help="a training family of random formations: general, small")
    parser.add_argument("--formations", type=int, default=240, metavar="M", help="formations of the family (default 240)")
    parser.add_argument("--episodes", type=int, required=True, metavar="K", help="starts per formation")
    parser.add_argument("--near-ring-episodes", type=int, default=2, metavar="K",
                        help="starts per large-N family formation (default 2)")
    parser.add_argument("--horizon", type=int, default=600, metavar="STEPS", help="steps per episode (default 600)")
    parser.add_argument("--seed", type=int, required=True, metavar="S", help="seeds the starts and the noise (>= 0)")
    parser.add_argument("--noise", type=float, default=0.0, metavar="SIGMA",
                        help="DART: executed action = expert + N(0, SIGMA²); the stored label stays the expert's")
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
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        parser.error(f"argument --out: {args.out!r} exists and is not a folder")
    from train.datasets import NATIVE_FILE, DatasetError, collect_dataset, dataset_id, write_minari, write_native
    from train.family import family_scenarios, resolve_task_name, task_scenario

    try:
        if args.task is not None:
            name = resolve_task_name(args.task)
            scenarios = [task_scenario(name)]
        else:
            scenarios = family_scenarios(args.family, args.formations)
            name = f"family-{args.family}"
    except ValueError as error:
        return _error("dataset", str(error))
    if args.format == "native":
        destination = os.path.join(args.out, NATIVE_FILE)
    else:
        destination = os.path.join(args.out, *dataset_id(name).split("/"))
        try:
            import minari  # noqa: F401
        except ImportError:
            from train.datasets import MINARI_EXTRA_MESSAGE

            return _error("dataset", MINARI_EXTRA_MESSAGE)
    if os.path.exists(destination) and not args.force:
        return _error("dataset", f"{destination} already exists; pass --force to overwrite it")
    from tqdm import tqdm

    with tqdm(total=len(scenarios), desc="collect", unit="formation", disable=args.no_progress) as bar:
        dataset = collect_dataset(name, scenarios, args.episodes, args.seed, args.horizon, noise=args.noise,
                                  progress=bar, near_ring_episodes=args.near_ring_episodes)
    try:
        written = write_native(destination, dataset) if args.format == "native" else write_minari(args.out, dataset)
    except DatasetError as error:
        return _error("dataset", str(error))
    print(f"wrote {written}: {dataset.metadata['num_episodes']} episodes, "
          f"{dataset.metadata['num_agent_steps']} agent-steps, ref_min_score {dataset.metadata['ref_min_score']:.4g}, "
          f"ref_max_score {dataset.metadata['ref_max_score']:.4g}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m train.cli dataset|train ...``."""
    arguments = list(sys.argv[1:] if argv is None else argv)
    if not arguments or arguments[0] not in ("dataset", "train"):
        print("usage: python -m train.cli {dataset,train} [options]", file=sys.stderr)
        return 2
    return run_dataset(arguments[1:]) if arguments[0] == "dataset" else run_train(arguments[1:])


if __name__ == "__main__":
    sys.exit(main())
