"""A policy network whose feedback on the gaps scales with the desired gaps.

A plain MLP imitating the expert over formations of 3 to 256 agents has to output the
expert's gap feedback with an absolute precision that shrinks with the gaps: in a ring of
200 agents the restoring acceleration between neighbours is about ``R λ1 (gap error)``,
some 0.015, the size of the network's own error, and the ring winds. The paper's law
splits into a part of the agent's own state and a layout part that is exactly
``s · f(relative gap errors)``, ``s = d_i d_{i-} / (d_i + d_{i-})``, with ``f`` the same
for every formation. This network has that shape, with both parts learned:

    action = own(o_own) + s · layout(o_own, e_next, e_prev, r_next, r_prev)

* ``own``: an MLP of the agent's own fields (distance, velocity, target acceleration,
  desired radius and rate, radial error, angular rate), which never sees a neighbour;
* ``layout``: an MLP of the same fields and of the gap errors relative to the desired
  gaps, ``e = (α̂ - d) / d`` and ``r = (dα̂/dt) / d`` (soft-clipped at ±:data:`RELATIVE_CLIP`),
  scaled by ``s``, so its errors shrink with the gaps as the needed feedback does. A ring
  whose desired and measured gaps are all ``k`` times another's, in the same own state,
  gets the same ``own`` part and ``k`` times the layout part.

The network reads normalised observations (the checkpoint's normaliser, stored in the
network too) and undoes the normalisation for the gaps it scales by.

Trained on actions alone, the split is not identifiable: on small rings, where both parts
are of order 1, ``own`` absorbs part of the gap feedback (through the own fields that
correlate with it) and ``layout`` the opposite, which no longer cancels on a large ring.
:func:`formation_marl.controller.expert_own_part` gives ``own`` a target of its own, the
expert's action at the same own state with its layout term off, so that each part learns
its own term (``own_weight`` of ``train bc`` / ``train dagger``).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from baselines.mlp import mlp
from formation_marl import ObservationLayout

__all__ = ["GapScaledNetwork", "OWN_FIELDS", "RELATIVE_CLIP"]

# The fields of the agent's own state: all the expert's non-layout terms depend on.
OWN_FIELDS = (
    "target_distance",
    "target_velocity",
    "target_acceleration",
    "desired_radius",
    "desired_rate",
    "radial_error",
    "angular_rate",
)
# Relative gap errors beyond a few desired gaps (a wound or overtaken neighbour) are clipped
# smoothly: c · tanh(e / c).
RELATIVE_CLIP = 4.0


class GapScaledNetwork(torch.nn.Module):
    """``own(o_own) + s · layout(o_own, relative gap errors)`` on normalised observations.

    Args:
        obs_dim: the Frenet-frame observation size (:class:`ObservationLayout` ``"frenet"``).
        hidden_sizes, activation: of each of the two MLPs.
        obs_mean, obs_divisor: the normaliser's ``(obs_dim,)`` statistics (inputs are
            ``(o - mean) / divisor``).
    """

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int], activation: str, obs_mean: np.ndarray,
                 obs_divisor: np.ndarray):  # fmt: skip
        super().__init__()
        layout = ObservationLayout.for_action_frame("frenet")
        if layout.size != obs_dim:
            raise ValueError(f"GapScaledNetwork: observations of size {layout.size} (Frenet frame), got {obs_dim}")
        own = np.concatenate([np.arange(obs_dim)[layout[name]] for name in OWN_FIELDS])
        self.register_buffer("own_columns", torch.as_tensor(own, dtype=torch.long))
        self.register_buffer("obs_mean", torch.as_tensor(np.asarray(obs_mean, dtype=np.float32)))
        self.register_buffer("obs_divisor", torch.as_tensor(np.asarray(obs_divisor, dtype=np.float32)))
        columns = layout.field_columns
        self.columns = {name: getattr(columns, name) for name in (
            "desired_gap_next", "desired_gap_prev", "gap_next", "gap_prev", "gap_rate_next", "gap_rate_prev")}
        self.own = mlp(len(own), hidden_sizes, activation)
        self.layout = mlp(len(own) + 4, hidden_sizes, activation)

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        raw = rows * self.obs_divisor + self.obs_mean
        column = self.columns
        d_next, d_prev = raw[..., column["desired_gap_next"]], raw[..., column["desired_gap_prev"]]
        relative = torch.stack([
            (raw[..., column["gap_next"]] - d_next) / d_next,
            (raw[..., column["gap_prev"]] - d_prev) / d_prev,
            raw[..., column["gap_rate_next"]] / d_next,
            raw[..., column["gap_rate_prev"]] / d_prev,
        ], dim=-1)  # fmt: skip
        relative = RELATIVE_CLIP * torch.tanh(relative / RELATIVE_CLIP)
        scale = (d_next * d_prev / (d_next + d_prev))[..., None]
        own_rows = rows[..., self.own_columns]
        return self.own(own_rows) + scale * self.layout(torch.cat([own_rows, relative], dim=-1))

