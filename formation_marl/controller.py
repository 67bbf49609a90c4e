"""The paper's limit-cycle controller, evaluated from local observations only.

World frame (paper eq. control:part1, sys:Polar_para1)::

    u_i = [[E_i, -Γ_i], [Γ_i, E_i]] p̄_i + [[-1, -1], [1, -1]] v̄_i + a0
    E_i = -μ (ρ_i - R_i) ρ_i^σ - Ω (Ω - 1)
    Γ_i = Ω + f_i
    f_i = d_{i-}/(d_i + d_{i-}) (λ1 α̂_i + λ2 dα̂_i/dt) - d_i/(d_i + d_{i-}) (λ1 α̂_{i-} + λ2 dα̂_{i-}/dt)

Both matrices are of the form ``a I + b J`` (J the 90° rotation) and so commute with
rotations: in agent i's Frenet-Serret frame, where ``p̄_i = (ρ_i, 0)`` and
``v̄_i = (v_r, v_t)``, the law reads::

    u_r = E_i ρ_i - v_r - v_t + a0_r
    u_t = Γ_i ρ_i + v_r - v_t + a0_t

The formula itself is written once, per element, as
:func:`formation_marl.formulas.limit_cycle_components` (arithmetic only: the numpy path
calls it on arrays and :mod:`formation_marl.fused` compiles the same function object with
numba); this module holds the gains and the law on observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formation_marl.backend import numba_enabled
from formation_marl.formulas import limit_cycle_components, observed_limit_cycle
from formation_marl.fused import compiled_expert_action
from formation_marl.observation import ObservationLayout
from formation_marl.validation import is_real_number

__all__ = ["ExpertGains", "limit_cycle_components", "limit_cycle_frenet_acceleration", "expert_action", "expert_own_part"]


@dataclass(frozen=True)
class ExpertGains:
    """Controller constants; the paper requires λ1, λ2, μ > 0 and any real σ.

    The paper's simulations use λ1 = λ2 = μ = 1, σ = -1.
    """

    lam1: float = 1.0
    lam2: float = 1.0
    mu: float = 1.0
    sigma: float = -1.0

    def __post_init__(self) -> None:
        for name in ("lam1", "lam2", "mu", "sigma"):
            value = getattr(self, name)
            if not is_real_number(value):
                raise TypeError(f"expert gain {name} must be a number, got {value!r}")
            if not np.isfinite(value):
                raise ValueError(f"expert gain {name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("lam1", "lam2", "mu"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"expert gain {name} must be > 0, got {getattr(self, name)!r}")


def limit_cycle_frenet_acceleration(
    distance: np.ndarray,
    relative_velocity: np.ndarray,
    target_acceleration: np.ndarray,
    desired_radius: np.ndarray,
    desired_gap_next: np.ndarray,
    desired_gap_prev: np.ndarray,
    desired_rate: np.ndarray,
    gap_next: np.ndarray,
    gap_prev: np.ndarray,
    gap_rate_next: np.ndarray,
    gap_rate_prev: np.ndarray,
    gains: ExpertGains,
) -> np.ndarray:
    """The paper's acceleration in each agent's Frenet frame, shape ``(..., 2)``.

    Scalars are shape ``(...)``; ``relative_velocity`` and ``target_acceleration`` are
    Frenet-frame vectors ``(..., 2)``. See :func:`limit_cycle_components`.
    """
    radial, tangential = limit_cycle_components(
        distance,
        relative_velocity[..., 0],
        relative_velocity[..., 1],
        target_acceleration[..., 0],
        target_acceleration[..., 1],
        desired_radius,
        desired_gap_next,
        desired_gap_prev,
        desired_rate,
        gap_next,
        gap_prev,
        gap_rate_next,
        gap_rate_prev,
        gains.lam1,
        gains.lam2,
        gains.mu,
        gains.sigma,
    )
    return np.stack([radial, tangential], axis=-1)


def expert_action(observations: np.ndarray, layout: ObservationLayout, gains: ExpertGains) -> np.ndarray:
    """The paper's law from observations ``(..., layout.size)``: Frenet accelerations ``(..., 2)``.

    With numba (the ``fast`` extra, unless ``FORMATION_MARL_BACKEND=numpy``), a float array
    goes through a compiled loop over the same :func:`limit_cycle_components`; otherwise
    the numpy path below runs. Both are :func:`formation_marl.formulas.observed_limit_cycle`,
    which reads its inputs by field name from ``layout``.
    """
    if numba_enabled():
        compiled = compiled_expert_action(
            observations, layout, np.array([gains.lam1, gains.lam2, gains.mu, gains.sigma])
        )
        if compiled is not None:
            return compiled
    radial, tangential = observed_limit_cycle(
        np.moveaxis(observations, -1, 0), layout.field_columns, gains.lam1, gains.lam2, gains.mu, gains.sigma
    )
    return np.stack([radial, tangential], axis=-1)


def expert_own_part(observations: np.ndarray, layout: ObservationLayout, gains: ExpertGains) -> np.ndarray:
    """The paper's law with its layout term off: :func:`expert_action` at each row's own
    state with both gaps at their desired values and no gap rate, ``(..., 2)``. The layout
    term is the law's only use of the neighbours, so the rest is this."""
    settled = np.array(observations, dtype=np.float64, copy=True)
    settled[..., layout["gap_next"]] = settled[..., layout["desired_gap_next"]]
    settled[..., layout["gap_prev"]] = settled[..., layout["desired_gap_prev"]]
    settled[..., layout["gap_rate_next"]] = 0.0
    settled[..., layout["gap_rate_prev"]] = 0.0
    return expert_action(settled, layout, gains)
