"""The configuration of ``formation-marl train offline`` (:mod:`train.offline.trainer`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, List, Mapping, Optional

from train.common.config import ConfigError, NetworkConfig, choice, integer, integers, number
from train.data.datasets import DatasetError, load_dataset

__all__ = ["OfflineConfig", "ALGORITHMS"]

ALGORITHMS = ("bc", "td3+bc", "iql")


@dataclass
class OfflineConfig(NetworkConfig):
    """One offline run on a data set's transitions. Every field can be set in a ``--config`` JSON file or by its flag."""

    algorithm: str = choice("iql", ALGORITHMS)
    """``bc`` (regress the executed actions), ``td3+bc`` (Fujimoto & Gu 2021) or ``iql`` (Kostrikov et al. 2022)."""
    dataset: Optional[str] = None
    """The native data set (file or folder) to learn from (``formation-marl dataset ... --quality Q``)."""
    steps: int = integer(10_000, minimum=1)
    """Gradient steps (minibatches)."""
    hidden_sizes: List[int] = integers(lambda: [256, 256], minimum=1, non_empty=True)
    activation: str = choice("relu", ("tanh", "relu"))
    batch_size: int = integer(256, minimum=1)
    """Transitions per minibatch."""
    learning_rate: float = number(3e-4, above=0)
    """Adam's learning rate for every network."""
    discount: float = number(0.99, minimum=0.0, maximum=1.0)
    """The discount ``γ`` per control step (0.99 at ``dt = 0.05`` looks about 5 s ahead)."""
    target_update_rate: float = number(0.005, minimum=0.0, maximum=1.0)
    """Polyak rate ``τ`` of the target networks."""
    bc_alpha: float = number(2.5, minimum=0.0)
    """TD3+BC: ``α``; the actor loss is ``-λ Q(s, π(s)) + (π(s) - a)²`` with ``λ = α / mean |Q|``."""
    policy_noise: float = number(0.2, minimum=0.0)
    """TD3+BC: standard deviation of the target policy's smoothing noise, in scaled action units."""
    noise_clip: float = number(0.5, minimum=0.0)
    """TD3+BC: the smoothing noise is clipped to ``[-noise_clip, noise_clip]`` (scaled action units)."""
    policy_delay: int = integer(2, minimum=1)
    """TD3+BC: critic steps per actor step."""
    expectile: float = number(0.7, above=0.0, maximum=1.0)
    """IQL: the expectile ``τ`` of the value loss (0.5: the mean; towards 1: the best in-data action; below 1)."""
    temperature: float = number(3.0, minimum=0.0)
    """IQL: ``β`` of the advantage weights ``exp(β (Q - V))``."""
    max_weight: float = number(100.0, above=0)
    """IQL: the advantage weights are clipped to this."""
    reward_scale: Optional[float] = number(None, minimum=0.0, optional=True)
    """Rewards are multiplied by this before learning; ``None``: ``1 / std`` of the data set's rewards."""
    checkpoint_every_minibatches: int = integer(1_000, minimum=1)
    """Gradient steps between resumable checkpoints (``state.pt``)."""
    log_every_minibatches: int = integer(500, minimum=1)
    """Gradient steps between log rows."""

    RENAMED: ClassVar[Mapping[str, str]] = {"checkpoint_every": "checkpoint_every_minibatches",
                                            "log_every": "log_every_minibatches"}

    def check(self) -> None:
        """The checks across fields."""
        if self.dataset is None:
            raise ConfigError("give dataset (the data set to learn from)")
        if self.expectile >= 1.0:
            raise ConfigError(f"expectile must be in (0, 1), got {self.expectile!r}")
        try:
            load_dataset(self.dataset)
        except DatasetError as error:
            raise ConfigError(str(error)) from None
