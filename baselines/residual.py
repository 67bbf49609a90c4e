"""The residual policy on the expert: the paper's law plus a learned correction, gated to vanish
at the agent's desired state. The law is the expert's (:mod:`formation_marl.prediction`), the
correction a ``.pt`` network of :class:`baselines.learned.TorchMLPPolicy`; the file format is
``formation-marl-residual-v2`` of :mod:`baselines.checkpoints`.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from baselines.checkpoints import (
    RESIDUAL_FORMAT,
    RESIDUAL_FORMATS,
    PolicyLoadError,
    read_mlp_checkpoint,
    residual_law_problem,
)
from baselines.learned import TorchMLPPolicy
from formation_marl import ObservationLayout
from formation_marl.controller import ExpertGains
from formation_marl.prediction import DEFAULT_LEAD, law_action

__all__ = ["correction_gate", "residual_action", "ResidualPolicy", "load_torch_policy"]


def correction_gate(observations: np.ndarray, layout: ObservationLayout, scale: float, xp: Any = np) -> np.ndarray:
    """``tanh(e / scale)`` per agent ``(...,)``, ``e`` the norm of the agent's own formation
    errors read from its observation (radial error, both gap errors, angular-rate error):
    0 at the agent's desired state, so a gated correction keeps the expert's equilibrium.
    ``xp`` is the array namespace of ``observations`` (numpy, or ``torch`` for tensors)."""
    radial = layout.get(observations, "radial_error")
    gap_next = layout.get(observations, "gap_next") - layout.get(observations, "desired_gap_next")
    gap_prev = layout.get(observations, "gap_prev") - layout.get(observations, "desired_gap_prev")
    rate = layout.get(observations, "angular_rate") - layout.get(observations, "desired_rate")
    return xp.tanh(xp.sqrt(radial ** 2 + gap_next ** 2 + gap_prev ** 2 + rate ** 2) / scale)


def residual_action(observations: np.ndarray, layout: ObservationLayout, gains: ExpertGains, law: str,
                    dt: Optional[float], gate_scale: float, correction: np.ndarray,
                    lead: float = DEFAULT_LEAD) -> np.ndarray:
    """The executed Frenet-frame action ``(..., 2)`` of a residual policy: the law's action
    (:func:`formation_marl.prediction.law_action`) plus ``correction`` ``(..., 2)`` times
    :func:`correction_gate`."""
    gate = correction_gate(observations, layout, gate_scale)
    return law_action(observations, layout, gains, law, dt, lead) + gate[..., None] * correction


class ResidualPolicy(TorchMLPPolicy):
    """A residual policy on the expert (:data:`RESIDUAL_FORMATS`): the expert's law (its gains,
    plain or predictive) from each agent's observation plus the network's correction times
    :func:`correction_gate`. Frenet-frame actions; the env clips them to its action box as it
    clips any policy's."""

    def __init__(self, path: str, obs_dim: int):
        super().__init__(path, obs_dim)
        residual = self.config.get("residual")
        try:
            self.gate_scale = float(residual["gate_scale"])
            self.gains = ExpertGains(**{name: float(residual["expert_gains"][name])
                                        for name in ("lam1", "lam2", "mu", "sigma")})
        except (TypeError, KeyError, ValueError):
            raise PolicyLoadError(f"cannot load policy from {path}: config residual must hold gate_scale and "
                                  f"expert_gains (lam1, lam2, mu, sigma), got {residual!r:.200}") from None
        if not self.gate_scale > 0:
            raise PolicyLoadError(f"cannot load policy from {path}: residual gate_scale must be > 0, got {self.gate_scale}")
        # A v1 file predates the law and dt: it is the plain law.
        self.law = residual.get("law") if self.format == RESIDUAL_FORMAT else "expert"
        self.dt = residual.get("dt") if self.format == RESIDUAL_FORMAT else None
        self.lead = residual.get("lead", DEFAULT_LEAD) if self.format == RESIDUAL_FORMAT else DEFAULT_LEAD
        problem = residual_law_problem(self.law, self.dt, self.lead)
        if problem is not None:
            raise PolicyLoadError(f"cannot load policy from {path}: {problem}")
        self.layout = ObservationLayout.for_action_frame("frenet")
        if self.layout.size != obs_dim:
            raise PolicyLoadError(f"cannot load policy from {path}: a residual policy acts in the Frenet frame "
                                  f"(observations of size {self.layout.size}), the task has {obs_dim}")

    def act(self, observations: np.ndarray) -> np.ndarray:
        observations = np.asarray(observations, dtype=np.float64)
        return residual_action(observations, self.layout, self.gains, self.law, self.dt, self.gate_scale,
                               super().act(observations), self.lead)


def load_torch_policy(path: str, obs_dim: int) -> TorchMLPPolicy:
    """The policy of a ``.pt`` checkpoint: :class:`ResidualPolicy` or :class:`TorchMLPPolicy` by its format."""
    if read_mlp_checkpoint(path)["format"] in RESIDUAL_FORMATS:
        return ResidualPolicy(path, obs_dim)
    return TorchMLPPolicy(path, obs_dim)
