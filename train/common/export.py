"""The one ``.pt`` export of every trainer, with one metadata schema.

Every policy a trainer writes (``policy.pt``, snapshots, rounds) is a checkpoint of
:mod:`baselines.checkpoints` whose metadata says, in the same keys for every trainer:

==================  ==============================================================
``trainer``         the ``formation-marl train`` command that made it (``bc``, ``ppo`` ...)
``algorithm``       what it ran (``dagger``, ``residual-ppo``, ``benchmarl-mappo``, ``iql`` ...)
``source``          what it trained on: a task id, ``family-NAME``, or a data set's path
``config``          the run's config, every field (usable again as ``--config``)
``package_version`` the formation-marl version that wrote it
==================  ==============================================================

plus what the trainer adds (``step``, ``train_seconds``, ``round`` ...).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Mapping, Optional, Sequence

from baselines.checkpoints import save_mlp_checkpoint
from baselines.normaliser import ObservationNormaliser
from formation_marl import __version__

__all__ = ["METADATA_KEYS", "policy_metadata", "write_policy"]

METADATA_KEYS = ("trainer", "algorithm", "source", "config", "package_version")


def policy_metadata(trainer: str, algorithm: str, source: str, config: Any, **extra: Any) -> Dict[str, Any]:
    """The metadata of a trainer's policy file: :data:`METADATA_KEYS`, then ``extra``."""
    values = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    return {"trainer": trainer, "algorithm": algorithm, "source": source, "config": values,
            "package_version": __version__, **extra}


def write_policy(path: str, network: Any, obs_dim: int, hidden_sizes: Sequence[int], activation: str,
                  metadata: Mapping[str, Any], normaliser: Optional[ObservationNormaliser] = None,
                  residual: Optional[Dict[str, Any]] = None, architecture: str = "mlp") -> str:
    """Write ``network`` (observations in, Frenet-frame accelerations out) to ``path`` atomically
    with its normaliser and ``metadata`` (from :func:`policy_metadata`); returns ``path``."""
    missing = [key for key in METADATA_KEYS if key not in metadata]
    if missing:
        raise ValueError(f"write_policy: metadata lacks {missing}; build it with policy_metadata()")
    save_mlp_checkpoint(path, network, obs_dim, hidden_sizes, activation,
                        obs_mean=None if normaliser is None else normaliser.mean,
                        obs_std=None if normaliser is None else normaliser.divisor,
                        extra=dict(metadata), residual=residual, architecture=architecture)
    return path
