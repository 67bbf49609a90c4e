"""The per-step formulas of the environment, per element: dynamics, the paper's law, error
components, the local observation and the rewards, with their constants.

This module sits just above :mod:`formation_marl.geometry` (the Frenet rotation) and below
everything else: the simulator, both backends and the controller import it. Every function
here is arithmetic on floats or same-shaped arrays (elementwise), so the numpy path of the
simulator calls it on arrays and :mod:`formation_marl.fused` compiles the very same
function objects with numba: one implementation of each formula for both backends. The
two that meet an observation, :func:`local_observation` (writes it) and
:func:`observed_limit_cycle` (reads it), index it by column only, ``out[columns.<field>]``
with the layout's :class:`~formation_marl.observation.FieldColumns`: that is one row in
the compiled path and the ``(obs_dim, ...)`` planes of an array on the numpy path, and
in the kernels the columns are compile-time constants.

Ring neighbours are inputs here (the successor's and predecessor's values), never
indexing: the numpy path shifts arrays with ``np.roll``, the compiled path indexes
``(i ± 1) mod N``.
"""

from __future__ import annotations

import numpy as np

from formation_marl.geometry import (
    angular_rate_of,
    frenet_components,
    frenet_heading,
    vector_norm,
    wrap_angle_difference,
)

__all__ = [
    "ERROR_NAMES",
    "MIN_REWARD",
    "REWARD_CODES",
    "LOCAL_REWARD",
    "TEAM_REWARD",
    "IMITATION_REWARD",
    "zero_order_hold",
    "holding_acceleration",
    "excess_effort",
    "imitation_error",
    "local_reward",
    "floor_reward",
    "log_reward",
    "clip_acceleration",
    "error_components",
    "local_observation",
    "measured_observation",
    "measured_observation_of_angles",
    "limit_cycle_components",
    "observed_limit_cycle",
]

# Names of the per-agent error components, in the order :func:`error_components` returns them.
ERROR_NAMES = ("radial_error", "gap_error", "prev_gap_error", "rate_error", "speed_error")

# Non-finite values never leave the simulator. A step that makes an env's state,
# observations or error components non-finite (overflow from a huge dt, huge actions or an
# extreme start) terminates that env with ``infos["non_finite"]``; its returned observation
# and error components are the last finite ones (those the action was chosen from), and each
# of its agents gets MIN_REWARD (under the env's reward transform, which is monotone). Every reward is floored at MIN_REWARD, which is finite in
# float32 (SB3 casts rewards to float32), so the worst outcome is never better than a blow-up.
# A power of two (about -1.27e30), so that it is the same number in float32 and float64.
MIN_REWARD = -(2.0**100)

# Reward modes as integers, for the compiled kernel (module constants are compile-time
# constants there).
REWARD_CODES = {"local": 0, "team": 1, "imitation": 2}
LOCAL_REWARD = REWARD_CODES["local"]
TEAM_REWARD = REWARD_CODES["team"]
IMITATION_REWARD = REWARD_CODES["imitation"]


def zero_order_hold(position, velocity, acceleration, dt):
    """Exact double-integrator update over ``dt`` with ``acceleration`` held (floats or arrays):
    ``(p + v dt + u dt²/2, v + u dt)``."""
    return position + (velocity * dt + acceleration * (0.5 * dt * dt)), velocity + acceleration * dt


def holding_acceleration(target_acceleration, omega, relative_position):
    """One component of the acceleration that holds the desired formation, ``a0 - Ω² p̄``
    (target acceleration plus the centripetal term), against which effort is measured."""
    return target_acceleration - omega * omega * relative_position


def excess_effort(acceleration_x, acceleration_y, holding_x, holding_y):
    """``|u - u_hold|²`` from world-frame components (floats or arrays)."""
    return (acceleration_x - holding_x) ** 2 + (acceleration_y - holding_y) ** 2


def imitation_error(radial, tangential, expert_radial, expert_tangential):
    """``|u - u_expert|²`` from Frenet-frame components (floats or arrays); the imitation
    reward is its negative."""
    return (radial - expert_radial) ** 2 + (tangential - expert_tangential) ** 2


def local_reward(
    radial_error, gap_error, prev_gap_error, rate_error, effort, radial_weight, gap_weight, rate_weight, effort_weight
):
    """An agent's local reward: minus the weighted squared errors and excess effort (floats or arrays)."""
    return -(
        radial_weight * radial_error**2
        + gap_weight * 0.5 * (gap_error**2 + prev_gap_error**2)
        + rate_weight * rate_error**2
        + effort_weight * effort
    )


def floor_reward(reward):
    """``reward`` floored at :data:`MIN_REWARD` (``fmax``: a NaN becomes ``MIN_REWARD`` too)."""
    return np.fmax(reward, MIN_REWARD)


def log_reward(reward, floor_squared):
    """The log reward of a reward ``-c`` (floats or arrays): ``-log(1 + max(c, 0) / floor²)``,
    close to ``-c / floor²`` near the formation and logarithmic in the cost far from it."""
    return -np.log1p(np.maximum(-reward, 0.0) / floor_squared)


def clip_acceleration(value, limit):
    """Component-wise clip to ``[-limit, limit]`` (the documented action clipping)."""
    return np.minimum(np.maximum(value, -limit), limit)


def error_components(distance, radius, gap_next, gap, gap_prev, previous_gap, angular_rate, omega, speed):
    """An agent's error components, in the order of :data:`ERROR_NAMES`: ``ρ - R``,
    ``α̂_i - d_i``, ``α̂_{i-} - d_{i-}``, ``dα/dt - Ω`` and ``|v̄| - |R Ω|``. Arithmetic and the
    builtin ``abs`` only, so that torch tensors go through it too (a differentiable rollout)."""
    return (
        distance - radius,
        gap_next - gap,
        gap_prev - previous_gap,
        angular_rate - omega,
        speed - abs(radius * omega),
    )


def local_observation(
    out,
    columns,
    cos,
    sin,
    distance,
    velocity_x,
    velocity_y,
    target_acceleration_x,
    target_acceleration_y,
    next_offset_x,
    next_offset_y,
    next_velocity_x,
    next_velocity_y,
    prev_offset_x,
    prev_offset_y,
    prev_velocity_x,
    prev_velocity_y,
    radius,
    gap,
    previous_gap,
    omega,
    gap_next,
    gap_prev,
    gap_rate_next,
    gap_rate_prev,
    angular_rate,
):
    """Write an agent's local observation into ``out``, each field of
    :data:`formation_marl.observation.OBSERVATION_FIELDS` from its first column
    ``columns.<field>`` on (an :class:`formation_marl.observation.FieldColumns`).

    ``out`` is indexed by column only: one observation row in the compiled path, the
    ``(obs_dim, B, N)`` planes of an observation array on the numpy path. ``(cos, sin)``
    is the agent's Frenet heading and ``distance`` its ρ; ``velocity`` is ``v̄``, the
    ``next_*`` / ``prev_*`` offsets and velocities are the successor's and predecessor's
    relative to the agent, all world-frame components; ``radius``, ``gap`` and
    ``previous_gap`` are ``R_i``, ``d_i``, ``d_{i-}``.
    """
    out[columns.target_distance] = distance
    out[columns.target_velocity], out[columns.target_velocity + 1] = frenet_components(cos, sin, velocity_x, velocity_y)
    out[columns.target_acceleration], out[columns.target_acceleration + 1] = frenet_components(
        cos, sin, target_acceleration_x, target_acceleration_y
    )
    out[columns.next_position], out[columns.next_position + 1] = frenet_components(
        cos, sin, next_offset_x, next_offset_y
    )
    out[columns.next_velocity], out[columns.next_velocity + 1] = frenet_components(
        cos, sin, next_velocity_x, next_velocity_y
    )
    out[columns.prev_position], out[columns.prev_position + 1] = frenet_components(
        cos, sin, prev_offset_x, prev_offset_y
    )
    out[columns.prev_velocity], out[columns.prev_velocity + 1] = frenet_components(
        cos, sin, prev_velocity_x, prev_velocity_y
    )
    out[columns.desired_radius] = radius
    out[columns.desired_gap_next] = gap
    out[columns.desired_gap_prev] = previous_gap
    out[columns.desired_rate] = omega
    out[columns.gap_next] = gap_next
    out[columns.gap_prev] = gap_prev
    out[columns.gap_rate_next] = gap_rate_next
    out[columns.gap_rate_prev] = gap_rate_prev
    out[columns.radial_error] = distance - radius
    out[columns.angular_rate] = angular_rate


def measured_observation(
    out,
    columns,
    position_x,
    position_y,
    velocity_x,
    velocity_y,
    next_position_x,
    next_position_y,
    next_velocity_x,
    next_velocity_y,
    prev_position_x,
    prev_position_y,
    prev_velocity_x,
    prev_velocity_y,
    target_acceleration_x,
    target_acceleration_y,
    radius,
    gap,
    previous_gap,
    omega,
):
    """Write into ``out`` the local observation (:func:`local_observation`) that follows from
    what the agent measures: its own, its successor's and its predecessor's position and
    velocity relative to the target (world-frame components, e.g. with sensing noise).
    Every derived field (distance, heading, gaps, rates) comes from those measurements.

    Returns the measured Frenet heading ``(cos, sin)``. The three polar angles go through
    :func:`measured_observation_of_angles`, which the compiled path calls with angles from
    the same vectorised ``np.arctan2``."""
    return measured_observation_of_angles(
        out, columns, position_x, position_y, velocity_x, velocity_y, next_position_x, next_position_y,
        next_velocity_x, next_velocity_y, prev_position_x, prev_position_y, prev_velocity_x, prev_velocity_y,
        target_acceleration_x, target_acceleration_y, radius, gap, previous_gap, omega,
        np.arctan2(position_y, position_x), np.arctan2(next_position_y, next_position_x),
        np.arctan2(prev_position_y, prev_position_x),
    )  # fmt: skip


def measured_observation_of_angles(
    out,
    columns,
    position_x,
    position_y,
    velocity_x,
    velocity_y,
    next_position_x,
    next_position_y,
    next_velocity_x,
    next_velocity_y,
    prev_position_x,
    prev_position_y,
    prev_velocity_x,
    prev_velocity_y,
    target_acceleration_x,
    target_acceleration_y,
    radius,
    gap,
    previous_gap,
    omega,
    angle,
    next_angle,
    prev_angle,
):
    """:func:`measured_observation` given the polar angles ``arctan2(y, x)`` of the three
    measured positions (own, successor's, predecessor's)."""
    distance = vector_norm(position_x, position_y)
    cos, sin, safe_distance = frenet_heading(position_x, position_y, distance)
    rate = angular_rate_of(position_x, position_y, velocity_x, velocity_y, safe_distance)
    next_safe = frenet_heading(next_position_x, next_position_y, vector_norm(next_position_x, next_position_y))[2]
    next_rate = angular_rate_of(next_position_x, next_position_y, next_velocity_x, next_velocity_y, next_safe)
    prev_safe = frenet_heading(prev_position_x, prev_position_y, vector_norm(prev_position_x, prev_position_y))[2]
    prev_rate = angular_rate_of(prev_position_x, prev_position_y, prev_velocity_x, prev_velocity_y, prev_safe)
    local_observation(
        out,
        columns,
        cos=cos,
        sin=sin,
        distance=distance,
        velocity_x=velocity_x,
        velocity_y=velocity_y,
        target_acceleration_x=target_acceleration_x,
        target_acceleration_y=target_acceleration_y,
        next_offset_x=next_position_x - position_x,
        next_offset_y=next_position_y - position_y,
        next_velocity_x=next_velocity_x - velocity_x,
        next_velocity_y=next_velocity_y - velocity_y,
        prev_offset_x=prev_position_x - position_x,
        prev_offset_y=prev_position_y - position_y,
        prev_velocity_x=prev_velocity_x - velocity_x,
        prev_velocity_y=prev_velocity_y - velocity_y,
        radius=radius,
        gap=gap,
        previous_gap=previous_gap,
        omega=omega,
        gap_next=wrap_angle_difference(next_angle - angle),
        gap_prev=wrap_angle_difference(angle - prev_angle),
        gap_rate_next=next_rate - rate,
        gap_rate_prev=rate - prev_rate,
        angular_rate=rate,
    )
    return cos, sin


def limit_cycle_components(
    distance,
    radial_velocity,
    tangential_velocity,
    target_acceleration_radial,
    target_acceleration_tangential,
    desired_radius,
    desired_gap_next,
    desired_gap_prev,
    desired_rate,
    gap_next,
    gap_prev,
    gap_rate_next,
    gap_rate_prev,
    lam1,
    lam2,
    mu,
    sigma,
):
    """The paper's law (see :mod:`formation_marl.controller`): the Frenet-frame acceleration
    ``(radial, tangential)`` from scalars or same-shaped arrays (elementwise). ``E ρ`` is
    evaluated as ``-μ (ρ - R) ρ^(σ+1) - Ω(Ω-1) ρ``, which stays finite at ``ρ = 0`` for
    ``σ >= -1``."""
    omega = desired_rate
    weight_sum = desired_gap_next + desired_gap_prev
    layout_term = (
        desired_gap_prev * (lam1 * gap_next + lam2 * gap_rate_next)
        - desired_gap_next * (lam1 * gap_prev + lam2 * gap_rate_prev)
    ) / weight_sum
    gamma = omega + layout_term
    e_times_rho = -mu * (distance - desired_radius) * distance ** (sigma + 1.0) - omega * (omega - 1.0) * distance
    radial = e_times_rho - radial_velocity - tangential_velocity + target_acceleration_radial
    tangential = gamma * distance + radial_velocity - tangential_velocity + target_acceleration_tangential
    return radial, tangential


def observed_limit_cycle(observation, columns, lam1, lam2, mu, sigma):
    """The paper's law (:func:`limit_cycle_components`) on an observation, each input read
    from its field's column ``columns.<field>`` (an
    :class:`formation_marl.observation.FieldColumns`): ``observation`` is one row in the
    compiled path, the ``(obs_dim, ...)`` planes of an observation array on the numpy path.
    The law needs nothing else of an observation."""
    return limit_cycle_components(
        distance=observation[columns.target_distance],
        radial_velocity=observation[columns.target_velocity],
        tangential_velocity=observation[columns.target_velocity + 1],
        target_acceleration_radial=observation[columns.target_acceleration],
        target_acceleration_tangential=observation[columns.target_acceleration + 1],
        desired_radius=observation[columns.desired_radius],
        desired_gap_next=observation[columns.desired_gap_next],
        desired_gap_prev=observation[columns.desired_gap_prev],
        desired_rate=observation[columns.desired_rate],
        gap_next=observation[columns.gap_next],
        gap_prev=observation[columns.gap_prev],
        gap_rate_next=observation[columns.gap_rate_next],
        gap_rate_prev=observation[columns.gap_rate_prev],
        lam1=lam1,
        lam2=lam2,
        mu=mu,
        sigma=sigma,
    )
