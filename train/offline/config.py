"""The configuration of ``formation-marl train offline`` (:mod:`train.offline.trainer`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional

from baselines.normaliser import OBS_STD_FLOOR
from train.common.shell import ConfigError, check_integers, check_network, check_numbers
from train.data.datasets import DatasetError, load_dataset

__all__ = ["OfflineConfig", "ALGORITHMS"]

ALGORITHMS = ("bc", "td3+bc", "iql")


@dataclass
class OfflineConfig:
    """One offline run on a data set's transitions. Every field can be set in a ``--config`` JSON file or by its flag."""

    algorithm: str = "iql"
    """``bc`` (regress the executed actions), ``td3+bc`` (Fujimoto & Gu 2021) or ``iql`` (Kostrikov et al. 2022)."""
    dataset: Optional[str] = None
    """The native data set (file or folder) to learn from (``formation-marl dataset ... --quality Q``)."""
    steps: int = 10_000
    """Gradient steps (minibatches)."""
    seed: int = 0
    """Seeds the initial weights, the minibatches and TD3+BC's target-policy noise."""
    hidden_sizes: List[int] = field(default_factory=lambda: [256, 256])
    """Widths of the hidden layers of the policy and of every critic."""
    activation: str = "relu"
    """The policy's activation, ``tanh`` or ``relu`` (critics use ReLU)."""
    batch_size: int = 256
    """Transitions per minibatch."""
    learning_rate: float = 3e-4
    """Adam's learning rate for every network."""
    discount: float = 0.99
    """The discount ``γ`` per control step (0.99 at ``dt = 0.05`` looks about 5 s ahead)."""
    target_update_rate: float = 0.005
    """Polyak rate ``τ`` of the target networks."""
    bc_alpha: float = 2.5
    """TD3+BC: ``α``; the actor loss is ``-λ Q(s, π(s)) + (π(s) - a)²`` with ``λ = α / mean |Q|``."""
    policy_noise: float = 0.2
    """TD3+BC: standard deviation of the target policy's smoothing noise, in scaled action units."""
    noise_clip: float = 0.5
    """TD3+BC: the smoothing noise is clipped to ``[-noise_clip, noise_clip]`` (scaled action units)."""
    policy_delay: int = 2
    """TD3+BC: critic steps per actor step."""
    expectile: float = 0.7
    """IQL: the expectile ``τ`` of the value loss (0.5: the mean; towards 1: the best in-data action)."""
    temperature: float = 3.0
    """IQL: ``β`` of the advantage weights ``exp(β (Q - V))``."""
    max_weight: float = 100.0
    """IQL: the advantage weights are clipped to this."""
    reward_scale: Optional[float] = None
    """Rewards are multiplied by this before learning; ``None``: ``1 / std`` of the data set's rewards."""
    obs_std_floor: float = OBS_STD_FLOOR
    """The normaliser's floor: it divides each observation component by ``sqrt(var + floor²)``."""
    checkpoint_every: int = 1_000
    """Steps between resumable checkpoints (``state.pt``)."""
    log_every: int = 500
    """Steps between log rows."""
    threads: int = 1
    """torch CPU threads (on a shared 2-core machine one thread is several times faster than two)."""

    def validate(self) -> OfflineConfig:
        """Check every field; :class:`ConfigError` naming the first bad one."""
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(f"algorithm must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        if self.dataset is None:
            raise ConfigError("give dataset (the data set to learn from)")
        check_integers(self, ("steps", "batch_size", "policy_delay", "checkpoint_every", "log_every", "threads"), 1)
        check_integers(self, ("seed",), 0)
        check_numbers(self, (("learning_rate", 0.0, math.inf), ("discount", 0.0, 1.0), ("target_update_rate", 0.0, 1.0),
                             ("bc_alpha", 0.0, math.inf), ("policy_noise", 0.0, math.inf), ("noise_clip", 0.0, math.inf),
                             ("expectile", 0.0, 1.0), ("temperature", 0.0, math.inf), ("max_weight", 0.0, math.inf),
                             ("obs_std_floor", 0.0, math.inf)))
        for name in ("learning_rate", "max_weight"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 < self.expectile < 1.0:
            raise ConfigError(f"expectile must be in (0, 1), got {self.expectile!r}")
        if self.reward_scale is not None:
            check_numbers(self, (("reward_scale", 0.0, math.inf),))
        check_network(self)
        try:
            load_dataset(self.dataset)
        except DatasetError as error:
            raise ConfigError(str(error)) from None
        return self
