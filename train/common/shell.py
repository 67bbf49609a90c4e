"""The trainer shell: config files and flags, run folders, and the ``train`` command.

Every trainer of ``formation-marl train`` is a :class:`Trainer`: a dataclass config whose
fields are documented by the docstring under each, and a ``run`` function that trains into a
:class:`RunFolder`. The shell does the rest once for all of them:

* **Flags.** :func:`parse_trainer_command` turns every field of the config into a flag with
  ``tyro`` (``--hidden-sizes 256 256``; bool fields are switches, ``--x/--no-x``; ``None`` is
  spelled ``None``). ``--config FILE`` reads a JSON object of fields first (unknown keys are
  refused, naming the file and the key) and the flags override it. The config is validated
  once, after both, with the field and the value in the message.
* **Run folder.** ``--out DIR`` is created; a folder that already holds a run is refused
  unless ``--force`` (which removes that run's files, nothing else); ``config.json`` (the
  resolved fields, usable again as ``--config``) and ``run.json`` (which trainer, the command
  line, the package version) are written before training starts; every checkpoint and
  snapshot is written atomically (:func:`formation_marl.io.atomic_write`).
* **Resume.** ``formation-marl train --resume DIR`` reads ``run.json`` and ``config.json``
  and hands the folder back to the same trainer, which continues from its last checkpoint
  and says from where.

Exit codes: 0 on success, 2 for a usage error (bad flag or value, unknown task, a missing or
foreign file, an existing run without ``--force``).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import json
import os
import shutil
import sys
from dataclasses import dataclass
from typing import Any, Callable, Dict, Generic, Mapping, Optional, Sequence, Tuple, TypeVar

import tyro
from typing_extensions import Annotated

from baselines.checkpoints import torch_file_bytes
from formation_marl import __version__
from formation_marl.io import atomic_write, atomic_write_bytes, atomic_write_text
from train.common.config import ConfigError, config_from_values, read_config_file

__all__ = [
    "ConfigError",
    "RUN_FILE",
    "CONFIG_FILE",
    "LOG_FILE",
    "TENSORBOARD_FOLDER",
    "Trainer",
    "RunFolder",
    "parse_trainer_command",
    "run_trainer_command",
    "resume_command",
    "usage_error",
    "python_run_folder",
    "TorchRun",
]

RUN_FILE = "run.json"
CONFIG_FILE = "config.json"
LOG_FILE = "log.csv"
TENSORBOARD_FOLDER = "tensorboard"
PARTIAL_SUFFIX = ".partial"
PREVIOUS_SUFFIX = ".previous"
# Written by every run: the shell's own files; a trainer adds its outputs in Trainer.outputs.
SHELL_OUTPUTS = (RUN_FILE, CONFIG_FILE, LOG_FILE, TENSORBOARD_FOLDER)

ConfigT = TypeVar("ConfigT")


@dataclass(frozen=True)
class Trainer:
    """One ``formation-marl train NAME`` command.

    Attributes:
        name: the command name (``bc``, ``ppo``, ...).
        config_class: its config dataclass; ``validate()`` returns the checked config or
            raises :class:`ConfigError` naming the field and value.
        description: one line for ``--help``.
        run: ``run(config, folder, resume, show_progress) -> path of policy.pt``.
        outputs: the files and folders the trainer writes into its run folder (besides the
            shell's), removed by ``--force``; ``*`` stands for any characters.
        fixed: field values the command sets itself (``algorithm`` for ``bc``/``dagger``).
        preflight: ``preflight(config)`` checks what a config cannot (an optional library, a
            cluster's address) before the run folder is touched; raises :class:`ConfigError`.
    """

    name: str
    config_class: type
    description: str
    run: Callable[[Any, RunFolder, bool, bool], str]
    outputs: Tuple[str, ...]
    fixed: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    preflight: Optional[Callable[[Any], None]] = None


class RunFolder:
    """The output folder of one training run (``--out DIR``).

    Args:
        path: the folder.
        outputs: the trainer's own files and folders in it (see :attr:`Trainer.outputs`).
    """

    def __init__(self, path: str, outputs: Sequence[str] = ()):
        self.path = path
        self.outputs = tuple(SHELL_OUTPUTS) + tuple(outputs)

    def file(self, *parts: str) -> str:
        """The path of ``parts`` inside the folder."""
        return os.path.join(self.path, *parts)

    def _run_files(self) -> list:
        names = os.listdir(self.path) if os.path.isdir(self.path) else []
        return [self.file(name) for name in sorted(names) if any(fnmatch.fnmatchcase(name, p) for p in self.outputs)]

    def holds_run(self) -> bool:
        """Whether the folder already holds files of a run."""
        return os.path.isdir(self.path) and bool(self._run_files())

    def clear(self) -> None:
        """Remove the files and folders a run writes (and nothing else the folder holds)."""
        self.discard(*(os.path.basename(path) for path in self._run_files()))

    def discard(self, *names: str) -> None:
        """Remove these files or folders of the run (a run killed before its first checkpoint
        starts again without its partial log and snapshots)."""
        for name in names:
            path = self.file(name)
            if os.path.isdir(path):
                shutil.rmtree(path)
            elif os.path.exists(path):
                os.remove(path)

    def start(self, trainer: str, config: Any, command: Sequence[str]) -> None:
        """Create the folder and write ``config.json`` and ``run.json`` (atomically)."""
        os.makedirs(self.path, exist_ok=True)
        atomic_write_text(self.file(CONFIG_FILE), json.dumps(dataclasses.asdict(config), indent=2) + "\n")
        run = {"trainer": trainer, "command": ["formation-marl", "train", *command], "package_version": __version__}
        atomic_write_text(self.file(RUN_FILE), json.dumps(run, indent=2) + "\n")

    def trainer_name(self) -> str:
        """The trainer named in ``run.json``; :class:`ConfigError` if the folder holds no run."""
        try:
            with open(self.file(RUN_FILE), encoding="utf-8") as stream:
                run = json.load(stream)
        except FileNotFoundError:
            raise ConfigError(f"cannot resume: {self.path} holds no {RUN_FILE} of a training run") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as reason:
            raise ConfigError(f"cannot resume: cannot read {self.file(RUN_FILE)}: {reason}") from None
        if not isinstance(run, dict) or not isinstance(run.get("trainer"), str):
            raise ConfigError(f"cannot resume: {self.file(RUN_FILE)} names no trainer")
        return run["trainer"]

    def save(self, relative_path: str, write: Callable[[str], Any]) -> str:
        """Write ``relative_path`` atomically with ``write(temporary_path)``; returns the path.
        A run killed while writing leaves the previous file in place."""
        return atomic_write(self.file(relative_path), write)

    def save_folder(self, name: str, write: Callable[[str], Any]) -> str:
        """Replace the folder ``name`` by one that ``write(path)`` fills: written as
        ``name.partial``, then moved into place, the old one kept as ``name.previous`` until
        then, so a kill at any moment leaves a complete folder (:meth:`latest_folder` finds it)."""
        final = self.file(name)
        fresh, previous = final + PARTIAL_SUFFIX, final + PREVIOUS_SUFFIX
        shutil.rmtree(fresh, ignore_errors=True)
        os.makedirs(fresh)
        write(fresh)
        shutil.rmtree(previous, ignore_errors=True)
        if os.path.exists(final):
            os.replace(final, previous)
        os.replace(fresh, final)
        shutil.rmtree(previous, ignore_errors=True)
        return final

    def latest_folder(self, name: str, marker: str) -> Optional[str]:
        """The complete folder of :meth:`save_folder` (the one holding ``marker``), or ``None``."""
        for candidate in (name, name + PREVIOUS_SUFFIX):
            if os.path.isfile(self.file(candidate, marker)):
                return self.file(candidate)
        return None

    def save_json(self, relative_path: str, value: Any) -> str:
        """Write ``value`` as JSON to ``relative_path`` atomically."""
        return atomic_write_text(self.file(relative_path), json.dumps(value, indent=2) + "\n")

    def save_torch(self, relative_path: str, payload: Any) -> str:
        """``torch.save(payload)`` to ``relative_path`` atomically (the same payload, the same bytes)."""
        return atomic_write_bytes(self.file(relative_path), torch_file_bytes(payload))


@dataclass
class _Command(Generic[ConfigT]):
    settings: Annotated[ConfigT, tyro.conf.arg(name="")]
    out: Optional[str] = None
    """The run folder (created; an existing run in it needs --force)."""
    config: Optional[str] = None
    """A JSON file of the fields below; flags given here override it."""
    force: bool = False
    """Replace the run already in --out (its files only)."""
    progress: bool = True
    """Show progress bars."""


def parse_trainer_command(trainer: Trainer, argv: Sequence[str]) -> Tuple[Any, str, bool, bool]:
    """``(config, out, force, show_progress)`` from a trainer's command line; the config is
    validated. ``SystemExit`` (code 2) for a bad flag, :class:`ConfigError` for a bad value."""
    arguments = list(argv)
    config_path = _option_value(arguments, "--config")
    values: Dict[str, Any] = {}
    if config_path is not None:
        values = read_config_file(config_path, trainer.config_class)
    values.update(trainer.fixed)
    try:
        default = trainer.config_class(**values)
    except TypeError as error:
        raise ConfigError(f"config file {config_path}: {error}") from None
    command = tyro.cli(
        _Command[trainer.config_class],  # type: ignore[name-defined]
        args=arguments,
        default=_Command(settings=default),
        prog=f"formation-marl train {trainer.name}",
        description=trainer.description,
    )
    settings = dataclasses.replace(command.settings, **trainer.fixed)
    if command.out is None:
        raise ConfigError("--out DIR is required (the run folder)")
    return settings.validate(), command.out, command.force, command.progress


def _option_value(arguments: Sequence[str], name: str) -> Optional[str]:
    for index, argument in enumerate(arguments):
        if argument == name and index + 1 < len(arguments):
            return arguments[index + 1]
        if argument.startswith(name + "="):
            return argument[len(name) + 1:]
    return None


class TorchRun:
    """What every torch trainer's run starts from: its config and folder, torch's threads, the
    seeded global and minibatch generators (``config.seed``), and a step and a clock at zero."""

    def __init__(self, config: Any, folder: RunFolder):
        import torch  # torch is heavy; the shell parses flags without it

        self.torch = torch
        self.config = config
        self.folder = folder
        torch.set_num_threads(config.threads)
        torch.manual_seed(config.seed)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.step = 0
        self.seconds = 0.0


def python_run_folder(out: str, outputs: Sequence[str], trainer: str, config: Any, resume: bool) -> RunFolder:
    """The run folder of a trainer called from Python (``train(config, out)``): started with the
    config and an empty command line, or, with ``resume``, taken as it is."""
    folder = RunFolder(out, outputs)
    if not resume:
        folder.start(trainer, config, [])
    return folder


def usage_error(command: str, message: str) -> int:
    """Print ``formation-marl COMMAND: error: MESSAGE`` to stderr; returns the exit code 2."""
    print(f"formation-marl {command}: error: {message}", file=sys.stderr)
    return 2


def run_trainer_command(trainer: Trainer, argv: Sequence[str]) -> int:
    """``formation-marl train NAME ...``; returns the exit code."""
    command = f"train {trainer.name}"
    try:
        config, out, force, show_progress = parse_trainer_command(trainer, argv)
        if trainer.preflight is not None:
            trainer.preflight(config)
    except ConfigError as error:
        return usage_error(command, str(error))
    if os.path.exists(out) and not os.path.isdir(out):
        return usage_error(command, f"--out {out!r} exists and is not a folder")
    folder = RunFolder(out, trainer.outputs)
    if folder.holds_run():
        if not force:
            return usage_error(command, f"{out} already holds a training run; pass --force to replace it "
                                   f"or `formation-marl train --resume {out}` to continue it")
        folder.clear()
    folder.start(trainer.name, config, [trainer.name, *argv])
    try:
        path = trainer.run(config, folder, False, show_progress)
    except ConfigError as error:
        return usage_error(command, str(error))
    print(f"wrote {path}")
    return 0


def resume_command(load_trainer: Callable[[str], Trainer], known: Sequence[str], path: str, show_progress: bool) -> int:
    """``formation-marl train --resume DIR``: continue the run in ``DIR`` with its own trainer
    and config; returns the exit code."""
    if not os.path.isdir(path):
        return usage_error("train", f"cannot resume: {path} is not a folder")
    probe = RunFolder(path)
    try:
        name = probe.trainer_name()
        if name not in known:
            raise ConfigError(f"cannot resume: {probe.file(RUN_FILE)} names trainer {name!r}; known: {list(known)}")
        trainer = load_trainer(name)
        config = config_from_values(trainer.config_class, read_config_file(probe.file(CONFIG_FILE), trainer.config_class))
        if trainer.preflight is not None:
            trainer.preflight(config)
        result = trainer.run(config, RunFolder(path, trainer.outputs), True, show_progress)
    except ConfigError as error:
        return usage_error("train", str(error))
    print(f"wrote {result}")
    return 0
