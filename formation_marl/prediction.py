"""Half-period state prediction for a sampled-data version of the paper's law.

The environment holds each action for a control period ``dt`` (zero-order hold). Holding
``u(x(t))`` for the whole period makes the sampled closed loop differ from the paper's
continuous one at first order in ``dt``: a circling agent's centripetal acceleration,
fixed in a frame that keeps turning, lags by about half a period and leaves a steady
radial error proportional to ``dt``. Evaluating the law at the state predicted half a
period ahead is the midpoint rule for ``∫ u dt`` over the period, so the remaining error
is of second order.

Everything here uses one agent's local observation only (the layout of
:mod:`formation_marl.observation`) and is expressed in that agent's Frenet-Serret frame:

* the agent predicts itself exactly for the double integrator under its own held action
  ``u``: ``p̄' = p̄ + v̄ h + (u - a0) h²/2``, ``v̄' = v̄ + (u - a0) h``;
* the target keeps its current acceleration ``a0`` (the agent sees no jerk);
* each ring neighbour keeps its current polar rates about the target: ``ρ' = ρ + ρ̇ h``,
  ``α' = α + α̇ h``, with unchanged ``ρ̇`` and ``α̇`` (exact on the desired formation).

The predicted observation is :func:`formation_marl.formulas.local_observation` of the
predicted state, the formula the environment observes with, so it has every field.

Arrays have shape ``(..., obs_dim)`` for observations, ``(..., 2)`` for vectors and
``(...)`` for scalars, with any leading batch shape.
"""

from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np

from formation_marl.controller import ExpertGains, expert_action
from formation_marl.formulas import local_observation
from formation_marl.geometry import wrap_gap
from formation_marl.observation import OBSERVATION_FIELDS, ObservationLayout
from formation_marl.validation import is_integer, is_real_number

__all__ = ["EXPERT_LAWS", "DEFAULT_LEAD", "checked_lead", "rotate", "predict_observations", "predictive_expert_action", "law_action"]

# The two forms of the paper's law an agent can run: as written (``expert``), or evaluated at
# the state predicted half a control period ahead (``predictive-expert``).
EXPERT_LAWS = ("expert", "predictive-expert")
# How far ahead the predictive law predicts by default, in control periods: the middle of the
# hold, the sampled-data design of docs/theory.md.
DEFAULT_LEAD = 0.5


def checked_lead(lead: Any) -> float:
    """``lead`` as a float; ``ValueError`` unless it is a finite number of control periods >= 0."""
    if not is_real_number(lead) or not np.isfinite(lead) or lead < 0:
        raise ValueError(f"lead must be a finite number of control periods >= 0, got {lead!r}")
    return float(lead)


def rotate(vectors: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate vectors ``(..., 2)`` counter-clockwise by ``angle`` ``(...)`` radians."""
    cos, sin = np.cos(angle), np.sin(angle)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x - sin * y, sin * x + cos * y], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _predict_neighbour(
    own_position: np.ndarray, own_velocity: np.ndarray, offset: np.ndarray, velocity_offset: np.ndarray, horizon: float
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A neighbour continuing its polar motion about the target.

    Args:
        own_position, own_velocity: the observing agent's ``p̄``, ``v̄`` ``(..., 2)`` (current frame).
        offset, velocity_offset: the neighbour relative to the agent, ``(..., 2)``.
        horizon: prediction time ``h``.

    Returns:
        the neighbour's predicted ``p̄`` and ``v̄`` ``(..., 2)`` in the current frame, and its
        (unchanged) angular rate ``(...)``, which is also its angle increment divided by ``h``.
    """
    position = own_position + offset
    velocity = own_velocity + velocity_offset
    distance = np.hypot(position[..., 0], position[..., 1])
    at_target = distance == 0.0
    safe = np.where(at_target, 1.0, distance)
    radial_unit = np.where(at_target[..., None], np.array([1.0, 0.0]), position / safe[..., None])
    radial_speed = _dot(velocity, radial_unit)
    angular_rate = np.where(at_target, 0.0, _cross(position, velocity) / (safe * safe))
    # A neighbour heading into the target within h would get a negative radius; the polar
    # model is meaningless there, so the radius stops at the target.
    new_distance = np.maximum(distance + radial_speed * horizon, 0.0)
    turn = angular_rate * horizon
    new_radial = rotate(radial_unit, turn)
    new_tangential = np.stack([-new_radial[..., 1], new_radial[..., 0]], axis=-1)
    new_position = new_distance[..., None] * new_radial
    new_velocity = radial_speed[..., None] * new_radial + (new_distance * angular_rate)[..., None] * new_tangential
    return new_position, new_velocity, angular_rate


def predict_observations(
    observations: np.ndarray, layout: ObservationLayout, own_acceleration: np.ndarray, horizon: float
) -> Tuple[np.ndarray, np.ndarray]:
    """Each agent's observation predicted ``horizon`` ahead, from that observation alone.

    Args:
        observations: ``(..., layout.size)`` local observations at time ``t``.
        layout: their layout.
        own_acceleration: ``u`` ``(..., 2)``, the agent's acceleration held over the horizon,
            in its Frenet frame at time ``t``.
        horizon: ``h >= 0``.

    Returns:
        ``(predicted, turn)``: the predicted observations ``(..., layout.size)``, expressed in
        the agent's Frenet frame at ``t + h`` like a real observation would be, and ``turn``
        ``(...)``, the angle by which that frame is rotated from the frame at ``t`` (rotate a
        vector by ``turn`` to take it from the predicted frame back to the current one).
    """
    if not np.isfinite(horizon) or horizon < 0.0:
        raise ValueError(f"horizon must be a finite number >= 0, got {horizon!r}")
    missing = [name for name, _, _ in OBSERVATION_FIELDS if name not in layout.slices]
    if missing:
        raise ValueError(f"layout lacks observation field(s) {missing} needed for prediction")
    if observations.shape[-1] != layout.size:
        raise ValueError(f"observations must have last dimension {layout.size}, got shape {observations.shape}")
    if own_acceleration.shape != observations.shape[:-1] + (2,):
        raise ValueError(
            f"own_acceleration must have shape {observations.shape[:-1] + (2,)}, got {own_acceleration.shape}"
        )
    slices = layout.slices  # a property that rebuilds its dict: read it once

    def field(values: np.ndarray, name: str) -> np.ndarray:
        part = values[..., slices[name]]
        return part[..., 0] if part.shape[-1] == 1 else part

    distance = field(observations, "target_distance")
    own_position = np.stack([distance, np.zeros_like(distance)], axis=-1)
    own_velocity = field(observations, "target_velocity")
    target_acceleration = field(observations, "target_acceleration")

    relative_acceleration = own_acceleration - target_acceleration
    new_position = own_position + own_velocity * horizon + relative_acceleration * (0.5 * horizon * horizon)
    new_velocity = own_velocity + relative_acceleration * horizon
    turn = np.arctan2(_cross(own_position, new_position), _dot(own_position, new_position))
    new_distance = np.hypot(new_position[..., 0], new_position[..., 1])
    safe_distance = np.where(new_distance == 0.0, 1.0, new_distance)
    new_rate = np.where(new_distance == 0.0, 0.0, _cross(new_position, new_velocity) / (safe_distance * safe_distance))

    next_position, next_velocity, next_rate = _predict_neighbour(
        own_position, own_velocity, field(observations, "next_position"), field(observations, "next_velocity"), horizon
    )
    prev_position, prev_velocity, prev_rate = _predict_neighbour(
        own_position, own_velocity, field(observations, "prev_position"), field(observations, "prev_velocity"), horizon
    )

    predicted = np.array(observations, dtype=np.result_type(observations.dtype, np.float64), copy=True)
    next_offset, next_velocity_offset = next_position - new_position, next_velocity - new_velocity
    prev_offset, prev_velocity_offset = prev_position - new_position, prev_velocity - new_velocity
    # The observation's own formula on the predicted state, in the current frame's
    # components with the new Frenet heading (cos turn, sin turn): every field is predicted.
    local_observation(
        np.moveaxis(predicted, -1, 0),
        layout.field_columns,
        cos=np.cos(turn),
        sin=np.sin(turn),
        distance=new_distance,
        velocity_x=new_velocity[..., 0],
        velocity_y=new_velocity[..., 1],
        target_acceleration_x=target_acceleration[..., 0],
        target_acceleration_y=target_acceleration[..., 1],
        next_offset_x=next_offset[..., 0],
        next_offset_y=next_offset[..., 1],
        next_velocity_x=next_velocity_offset[..., 0],
        next_velocity_y=next_velocity_offset[..., 1],
        prev_offset_x=prev_offset[..., 0],
        prev_offset_y=prev_offset[..., 1],
        prev_velocity_x=prev_velocity_offset[..., 0],
        prev_velocity_y=prev_velocity_offset[..., 1],
        radius=field(observations, "desired_radius"),
        gap=field(observations, "desired_gap_next"),
        previous_gap=field(observations, "desired_gap_prev"),
        omega=field(observations, "desired_rate"),
        # Gaps advance by the difference of angle increments, not by recomputed angles, so a
        # gap close to 0 or 2π wraps exactly as the environment would wrap it.
        gap_next=wrap_gap(field(observations, "gap_next") + next_rate * horizon - turn),
        gap_prev=wrap_gap(field(observations, "gap_prev") + turn - prev_rate * horizon),
        gap_rate_next=next_rate - new_rate,
        gap_rate_prev=new_rate - prev_rate,
        angular_rate=new_rate,
    )
    if "world_heading" in slices:
        predicted[..., slices["world_heading"]] = rotate(field(observations, "world_heading"), turn)
    return predicted.astype(observations.dtype, copy=False), turn


def predictive_expert_action(
    observations: np.ndarray,
    layout: ObservationLayout,
    gains: ExpertGains,
    dt: float,
    iterations: int = 3,
    lead: float = DEFAULT_LEAD,
) -> np.ndarray:
    """The paper's law evaluated at the state predicted ``lead`` control periods ahead
    (half a period by default).

    The agent's own prediction depends on the action it is choosing, so the action is a
    fixed point, found by iteration: start from the plain law, predict ``lead · dt`` ahead
    under the current guess, evaluate the law there (the one implementation,
    :func:`formation_marl.controller.expert_action`), rotate it back to the current Frenet
    frame, repeat. Each iteration multiplies the fixed-point error by ``O((lead · dt)²)``.

    Half a period (:data:`DEFAULT_LEAD`) is the middle of the hold. An observation ``k`` steps
    old is ``k + 1/2`` periods behind it: a lead that long spans the delay too, as if the
    candidate action had been held over it (a stateless policy does not know the actions it
    took meanwhile), so it overshoots, and a shorter one can do better (docs/challenges.md).

    Args:
        observations: ``(..., layout.size)``.
        layout: their layout.
        gains: controller gains.
        dt: the control period over which the action will be held.
        iterations: fixed-point iterations (>= 1).
        lead: how far ahead to predict, in control periods (finite, >= 0; 0 is the plain law).

    Returns:
        Frenet-frame accelerations at time ``t``, shape ``(..., 2)``.
    """
    if not is_real_number(dt) or not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
    if not is_integer(iterations) or iterations < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    horizon = checked_lead(lead) * float(dt)
    action = expert_action(observations, layout, gains)
    for _ in range(int(iterations)):
        predicted, turn = predict_observations(observations, layout, action, horizon)
        action = rotate(expert_action(predicted, layout, gains), turn)
    return action


def law_action(observations: np.ndarray, layout: ObservationLayout, gains: ExpertGains, law: str,
               dt: Optional[float] = None, lead: float = DEFAULT_LEAD) -> np.ndarray:
    """The Frenet-frame action ``(..., 2)`` of one of :data:`EXPERT_LAWS`, unclipped: the paper's
    law (``expert``) or :func:`predictive_expert_action` for the control period ``dt``, predicting
    ``lead`` control periods ahead.

    Raises:
        ValueError: an unknown ``law``, or ``predictive-expert`` without a valid ``dt``.
    """
    if law not in EXPERT_LAWS:
        raise ValueError(f"law must be one of {list(EXPERT_LAWS)}, got {law!r}")
    if law == "predictive-expert":
        return predictive_expert_action(observations, layout, gains, dt, lead=lead)
    return expert_action(observations, layout, gains)
