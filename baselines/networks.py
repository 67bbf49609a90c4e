"""The policy networks of ``.pt`` checkpoints: an MLP, or the gap-scaled network.

torch is imported only where a network is built, so that the rest of :mod:`baselines` runs
without it.
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np

from baselines.checkpoints import ACTIVATIONS, ARCHITECTURES, PolicyLoadError

__all__ = ["build_mlp", "build_network"]


def build_mlp(obs_dim: int, hidden_sizes: Sequence[int], activation: str = "tanh") -> Any:
    """A torch MLP ``obs_dim → hidden_sizes → 2`` (the ``.pt`` checkpoint's network)."""
    if activation not in ACTIVATIONS:
        raise PolicyLoadError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
    # torch is imported only where a torch policy is built (the package runs without it).
    from baselines.mlp import mlp

    return mlp(obs_dim, hidden_sizes, activation)


def build_network(obs_dim: int, hidden_sizes: Sequence[int], activation: str = "tanh", architecture: str = "mlp",
                  obs_mean: Optional[np.ndarray] = None, obs_divisor: Optional[np.ndarray] = None) -> Any:  # fmt: skip
    """The policy network of ``architecture``: :func:`build_mlp`, or a
    :class:`~baselines.gap_scaled.GapScaledNetwork` (which needs the normaliser's statistics)."""
    if architecture not in ARCHITECTURES:
        raise PolicyLoadError(f"architecture must be one of {list(ARCHITECTURES)}, got {architecture!r}")
    if architecture == "mlp":
        return build_mlp(obs_dim, hidden_sizes, activation)
    if activation not in ACTIVATIONS:
        raise PolicyLoadError(f"activation must be one of {list(ACTIVATIONS)}, got {activation!r}")
    if obs_mean is None or obs_divisor is None:
        raise PolicyLoadError("a gap-scaled network needs the observation normaliser (obs_mean and obs_std)")
    # torch is imported only where a torch policy is built (the package runs without it).
    from baselines.gap_scaled import GapScaledNetwork

    try:
        return GapScaledNetwork(obs_dim, hidden_sizes, activation, obs_mean, obs_divisor)
    except ValueError as error:
        raise PolicyLoadError(str(error)) from None
