"""BenchMARL's algorithms on the native TorchRL env: ``formation-marl train benchmarl``.

    formation-marl train benchmarl --algorithm mappo --task paper-1-v1 --frames 12000 --seed 0 --out runs/bm-mappo
    formation-marl train benchmarl --config train/configs/benchmarl-paper-1.json --algorithm masac --seed 1 --out runs/bm-masac-s1
    formation-marl train benchmarl --algorithm ippo --overrides experiment.lr=3e-4 algorithm.entropy_coef=0.001 --out runs/bm-ippo
    formation-marl eval --policy runs/bm-mappo --task paper-1-v1

One BenchMARL ``Experiment`` on the task of :mod:`train.benchmarl.task`: ``num_envs``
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

## Outputs (``--out DIR``, a :mod:`train.common.shell` run folder)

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

## Resume

Every ``checkpoint_every_frames`` frames BenchMARL checkpoints the whole experiment
(``benchmarl/*/checkpoints/checkpoint_FRAMES.pt``, the last two kept: weights, optimisers,
replay buffers, counters), and the run adds what BenchMARL leaves out: the training and
evaluation envs' simulators, the collector's current step, torch's generator and the
training clock. ``formation-marl train --resume DIR`` continues a killed run from its newest
complete checkpoint with BenchMARL's own restore (``restore_file``), which unpickles it: a
checkpoint is the user's own file. The resumed run ends with the uninterrupted run's weights
(``tests/test_benchmarl.py``, the chaos test).
"""

from __future__ import annotations

from baselines.checkpoints import TRAINING_CHECKPOINT
from train.benchmarl.config import ALGORITHMS, BENCHMARL_EXTRA_MESSAGE, OVERRIDE_SECTIONS, BenchMARLConfig
from train.common.shell import ConfigError, RunFolder, Trainer

__all__ = ["BenchMARLConfig", "BENCHMARL_TRAINER", "ALGORITHMS", "OVERRIDE_SECTIONS", "OUTPUTS",
           "BENCHMARL_EXTRA_MESSAGE"]


def _preflight(config: BenchMARLConfig) -> None:
    try:
        import benchmarl  # noqa: F401
    except ImportError:
        raise ConfigError(BENCHMARL_EXTRA_MESSAGE) from None


def _run(config: BenchMARLConfig, folder: RunFolder, resume: bool, show_progress: bool) -> str:
    from train.benchmarl.run import train_benchmarl

    return train_benchmarl(config, folder, show_progress, resume)


OUTPUTS = (TRAINING_CHECKPOINT, "benchmarl", "benchmarl.marl-eval.json", "snapshots")
BENCHMARL_TRAINER = Trainer(
    "benchmarl", BenchMARLConfig,
    "BenchMARL (MAPPO, IPPO, MASAC, ISAC, MADDPG, IDDPG) on the native TorchRL env; the [benchmarl] extra.",
    _run, OUTPUTS, preflight=_preflight,
)
