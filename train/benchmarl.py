"""BenchMARL's algorithms on the native TorchRL env: ``formation-marl train benchmarl``.

    formation-marl train benchmarl --algorithm mappo --task paper-1-v0 --frames 12000 --seed 0 --out runs/bm-mappo
    formation-marl train benchmarl --config train/configs/benchmarl-masac.json --seed 1 --out runs/bm-masac-s1
    formation-marl train benchmarl --algorithm ippo --overrides experiment.lr=3e-4 algorithm.entropy_coef=0.001 --out runs/bm-ippo
    formation-marl eval --policy runs/bm-mappo --task paper-1-v0

One BenchMARL ``Experiment`` on the task of :mod:`train.benchmarl_task`: ``num_envs``
formations in one :class:`formation_marl.torchrl.FormationTorchRLEnv`, one group
``"agent"`` whose policy parameters are shared (the checkpoint format is one network for
every agent), the centralised ``state`` for the critics. Starts come from the simulator's
generator seeded by ``seed``, never from the evaluation suite.

## BenchMARL's own configs

The experiment, algorithm, actor and critic model configs start from BenchMARL's YAML
defaults (or the YAML files ``experiment_file``, ``algorithm_file``, ``model_file``,
``critic_model_file``); the fields of :class:`BenchMARLConfig` are set on them; then every
``overrides`` entry ``SECTION.FIELD=VALUE`` (SECTION one of ``experiment``, ``algorithm``,
``model``, ``critic_model``; VALUE read as YAML) sets any BenchMARL field, last.

## Outputs (``--out DIR``, a :mod:`train.shell` run folder)

* ``policy.pt`` — the actor's deterministic action (the ``TanhNormal``'s or the tanh
  mapping's, ``max_acceleration · tanh(loc)``) as the MLP checkpoint of
  :mod:`baselines.checkpoints` with the observation normaliser, so ``formation-marl eval
  --policy DIR`` scores it; the export is checked against the actor itself;
* ``benchmarl.marl-eval.json`` — BenchMARL's marl-eval JSON of its in-training evaluations
  (episode returns, on the training env's own starts);
* ``benchmarl/`` — BenchMARL's experiment folder (its CSV logs, ``config.pkl``);
* ``snapshots/step_XXXXXXXXXX.pt`` — the exported policy at every BenchMARL evaluation, for
  ``formation-marl curves`` (``step``: environment frames, ``train_seconds`` in ``extra``);
* ``log.csv`` and ``tensorboard/`` — one row per iteration: ``step`` (frames), ``agent_steps``
  (frames · N), ``charts/mean_reward``, ``charts/episode_reward_mean`` and BenchMARL's losses
  (``losses/loss_objective``, ``losses/loss_critic``, ``losses/loss_actor``, ...).

A killed run is not resumed: BenchMARL's replay buffers and collectors are rebuilt from
scratch, so ``--force`` starts it again.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import List, Optional

from baselines.checkpoints import TRAINING_CHECKPOINT
from baselines.normaliser import OBS_STD_FLOOR
from train.shell import ConfigError, RunFolder, Trainer, check_integers, check_network, check_numbers

__all__ = ["BenchMARLConfig", "BENCHMARL_TRAINER", "ALGORITHMS", "OVERRIDE_SECTIONS", "OUTPUTS",
           "BENCHMARL_EXTRA_MESSAGE"]

# Continuous-action algorithms of BenchMARL and their config classes in benchmarl.algorithms.
ALGORITHMS = {"mappo": "MappoConfig", "ippo": "IppoConfig", "masac": "MasacConfig", "isac": "IsacConfig",
              "maddpg": "MaddpgConfig", "iddpg": "IddpgConfig"}
OVERRIDE_SECTIONS = ("experiment", "algorithm", "model", "critic_model")
BENCHMARL_EXTRA_MESSAGE = ("the benchmarl trainer needs BenchMARL, which pins torchrl<0.12: install it in a venv of its "
                           "own (pip install torch==2.13.0 && pip install -e '.[benchmarl]')")


@dataclass
class BenchMARLConfig:
    """One BenchMARL run. Every field can be set in a ``--config`` JSON file or by its flag."""

    algorithm: str = "mappo"
    """A continuous-action BenchMARL algorithm: mappo, ippo, masac, isac, maddpg, iddpg."""
    task: str = "paper-1-v0"
    """A training task: ``paper-K-v0`` or a suite moving-target task ``paper-K-TARGET-v0``."""
    frames: int = 1_200_000
    """Environment frames in total (BenchMARL's ``max_n_frames``: one frame is one step of a formation)."""
    seed: int = 0
    """Seeds BenchMARL (torch, the networks) and the simulator's starts."""
    horizon: int = 200
    """Steps per training episode (truncated, bootstrapped); BenchMARL also evaluates this long."""
    num_envs: int = 60
    """Formations simulated in one env (BenchMARL's ``n_envs_per_worker``)."""
    frames_per_batch: int = 6_000
    """Frames collected per iteration (a multiple of ``num_envs``)."""
    hidden_sizes: List[int] = field(default_factory=lambda: [256, 256])
    """Hidden widths of the actor and the critic (BenchMARL's ``MlpConfig.num_cells``)."""
    activation: str = "tanh"
    """``tanh`` or ``relu``: the hidden activation of the actor and the critic."""
    learning_rate: Optional[float] = None
    """Adam's learning rate; None: BenchMARL's experiment default (5e-5)."""
    evaluation_every: int = 120_000
    """Frames between BenchMARL's evaluations, each also a policy snapshot (a multiple of ``frames_per_batch``)."""
    evaluation_episodes: int = 8
    """Episodes of each BenchMARL evaluation (formations stepped together)."""
    obs_std_floor: float = OBS_STD_FLOOR
    """The normaliser never divides an observation by less than this."""
    normaliser_episodes: int = 16
    """Expert episodes of ``horizon`` steps whose observations fit the normaliser (0: no normaliser)."""
    backend: str = "numpy"
    """The simulator's backend: ``numpy`` (its threads do not contend with torch's), ``numba`` or ``auto``."""
    threads: int = 1
    """torch CPU threads."""
    experiment_file: Optional[str] = None
    """A BenchMARL experiment YAML file to start from instead of BenchMARL's default."""
    algorithm_file: Optional[str] = None
    """A BenchMARL algorithm YAML file to start from instead of the algorithm's default."""
    model_file: Optional[str] = None
    """A BenchMARL MLP model YAML file for the actor instead of BenchMARL's default."""
    critic_model_file: Optional[str] = None
    """A BenchMARL MLP model YAML file for the critic instead of BenchMARL's default."""
    overrides: List[str] = field(default_factory=list)
    """``SECTION.FIELD=VALUE`` entries applied last (SECTION: experiment, algorithm, model, critic_model; VALUE: YAML)."""

    def validate(self) -> BenchMARLConfig:
        """Check every field; :class:`ConfigError` naming the first bad one."""
        from train.rllib_config import training_task_scenario

        if self.algorithm not in ALGORITHMS:
            raise ConfigError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        try:
            training_task_scenario(self.task)
        except ValueError as error:
            raise ConfigError(f"task: {error}") from None
        check_integers(self, ("frames", "horizon", "num_envs", "frames_per_batch", "evaluation_every",
                              "evaluation_episodes", "threads"), 1)
        check_integers(self, ("seed", "normaliser_episodes"), 0)
        check_numbers(self, (("obs_std_floor", 0.0, math.inf),))
        if self.learning_rate is not None:
            check_numbers(self, (("learning_rate", 1e-12, math.inf),))
        if self.frames_per_batch % self.num_envs:
            raise ConfigError(f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs ({self.num_envs})")
        if self.evaluation_every % self.frames_per_batch:
            raise ConfigError(f"evaluation_every ({self.evaluation_every}) must be a multiple of frames_per_batch "
                              f"({self.frames_per_batch})")
        if self.backend not in ("numpy", "numba", "auto"):
            raise ConfigError(f"backend must be 'numpy', 'numba' or 'auto', got {self.backend!r}")
        check_network(self)
        for name in ("experiment_file", "algorithm_file", "model_file", "critic_model_file"):
            path = getattr(self, name)
            if path is not None and not os.path.isfile(path):
                raise ConfigError(f"{name}: file not found: {path}")
        for entry in self.overrides:
            section, _, rest = str(entry).partition(".")
            if section not in OVERRIDE_SECTIONS or "=" not in rest or not rest.partition("=")[0]:
                raise ConfigError(f"overrides: {entry!r} is not SECTION.FIELD=VALUE with SECTION one of "
                                  f"{', '.join(OVERRIDE_SECTIONS)}")
        return self


def _preflight(config: BenchMARLConfig) -> None:
    try:
        import benchmarl  # noqa: F401
    except ImportError:
        raise ConfigError(BENCHMARL_EXTRA_MESSAGE) from None


def _run(config: BenchMARLConfig, folder: RunFolder, resume: bool, show_progress: bool) -> str:
    if resume:
        raise ConfigError(f"cannot resume {folder.path}: a BenchMARL run starts again (formation-marl train benchmarl "
                          f"--config {folder.file('config.json')} --out {folder.path} --force)")
    from train.benchmarl_run import train_benchmarl

    return train_benchmarl(config, folder, show_progress)


OUTPUTS = (TRAINING_CHECKPOINT, "benchmarl", "benchmarl.marl-eval.json", "snapshots")
BENCHMARL_TRAINER = Trainer(
    "benchmarl", BenchMARLConfig,
    "BenchMARL (MAPPO, IPPO, MASAC, ISAC, MADDPG, IDDPG) on the native TorchRL env; the [benchmarl] extra.",
    _run, OUTPUTS, preflight=_preflight,
)
