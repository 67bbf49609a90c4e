"""Theory tools: the paper's closed-form stability results as code, checked numerically.

Closed forms and linearisations (no simulation):

* :mod:`~formation_marl.theory.laplacian` — :func:`ring_laplacian`, the paper's ``L(d)``
  (eq. Laplacian); :func:`layout_matrix`, :func:`layout_eigenvalues`,
  :func:`layout_decay_rate` — the reduced gap dynamics
  ``d/dt [α̂; dα̂/dt] = Φ(d) [α̂; dα̂/dt]`` and its slowest decay rate.
* :mod:`~formation_marl.theory.polynomial` — :func:`single_agent_characteristic_polynomial`
  at the single-agent circling equilibrium and :func:`routh_hurwitz`.
* :mod:`~formation_marl.theory.linearisation` — :func:`single_agent_jacobian` (numerical
  linearisation of :func:`formation_marl.controller.limit_cycle_frenet_acceleration`),
  :func:`formation_jacobian` (the whole ``N``-agent closed loop about the desired formation,
  in a frame co-rotating at ``Ω``, through the environment's own geometry, observation and
  controller code), :func:`decay_rate` and :func:`linear_convergence_time`.
* :mod:`~formation_marl.theory.equilibria` — the equilibrium classes of the paper's
  propositions as predicates on a state (:class:`FormationState`):
  :func:`is_desired_formation` (Case I), :func:`is_rest_at_target` (Case II),
  :func:`is_partial_collapse` (Case III), and :func:`is_wound_formation`, the circling
  equilibrium whose gaps sum to ``2πk``, ``k > 1``; :func:`state_winding_number` and
  :func:`rest_radius`.
* :mod:`~formation_marl.theory.tuning` — :func:`tune_layout_gains`: ``λ1, λ2`` maximising
  the decay rate of ``Φ(d)``.

Measured in simulation (:mod:`~formation_marl.theory.measurements`):
:func:`steady_radial_error`, :func:`measured_decay_rate` and :func:`formation_start`.

``formation-marl analyze --formation F`` prints all of it for one formation.

The sign convention for rates: a *decay rate* is ``-max Re(eigenvalue)`` over the
eigenvalues that describe errors (the zero ones, which describe the free phase of the
formation, are left out); errors shrink like ``exp(-rate t)``, so shrinking them by a
factor ``F`` takes about ``ln(F) / rate``.
"""

from __future__ import annotations

from formation_marl.theory.equilibria import (
    FormationState,
    is_desired_formation,
    is_partial_collapse,
    is_rest_at_target,
    is_wound_formation,
    rest_radius,
    state_winding_number,
)
from formation_marl.theory.laplacian import (
    laplacian_eigenvalues,
    layout_decay_rate,
    layout_eigenvalues,
    layout_eigenvalues_closed_form,
    layout_matrix,
    ring_laplacian,
)
from formation_marl.theory.linearisation import (
    decay_rate,
    formation_jacobian,
    linear_convergence_time,
    single_agent_jacobian,
)
from formation_marl.theory.measurements import (
    SteadyErrorResult,
    formation_start,
    measured_decay_rate,
    steady_radial_error,
)
from formation_marl.theory.polynomial import RouthHurwitz, routh_hurwitz, single_agent_characteristic_polynomial
from formation_marl.theory.tuning import TunedLayoutGains, tune_layout_gains

__all__ = [
    "ring_laplacian",
    "laplacian_eigenvalues",
    "layout_matrix",
    "layout_eigenvalues",
    "layout_eigenvalues_closed_form",
    "layout_decay_rate",
    "single_agent_characteristic_polynomial",
    "routh_hurwitz",
    "RouthHurwitz",
    "single_agent_jacobian",
    "formation_jacobian",
    "decay_rate",
    "linear_convergence_time",
    "FormationState",
    "is_desired_formation",
    "is_wound_formation",
    "is_rest_at_target",
    "is_partial_collapse",
    "rest_radius",
    "state_winding_number",
    "TunedLayoutGains",
    "tune_layout_gains",
    "SteadyErrorResult",
    "formation_start",
    "steady_radial_error",
    "measured_decay_rate",
]
