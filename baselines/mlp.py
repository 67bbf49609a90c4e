"""The torch MLP every ``.pt`` policy network is built of (torch imported here, so that the
rest of :mod:`baselines` runs without it)."""

from __future__ import annotations

from typing import Sequence

import torch

__all__ = ["mlp"]


def mlp(inputs: int, hidden_sizes: Sequence[int], activation: str) -> torch.nn.Sequential:
    """``inputs → hidden_sizes → 2``, ``tanh`` or ``relu`` between the linear layers."""
    layers = []
    width = int(inputs)
    for size in hidden_sizes:
        layers += [torch.nn.Linear(width, int(size)), torch.nn.Tanh() if activation == "tanh" else torch.nn.ReLU()]
        width = int(size)
    layers.append(torch.nn.Linear(width, 2))
    return torch.nn.Sequential(*layers)
