"""The compiled path: one fused numba kernel per step for physics, Frenet features,
observations, errors, rewards and (for the imitation reward) the expert.

No formula is written here. The per-element formulas are the functions of
:mod:`formation_marl.formulas` (:func:`~formation_marl.formulas.local_observation`,
:func:`~formation_marl.formulas.error_components`, :func:`~formation_marl.formulas.local_reward`,
:func:`~formation_marl.formulas.limit_cycle_components`, ...) and
:mod:`formation_marl.geometry` (:func:`~formation_marl.geometry.frenet_heading`, ...),
which the numpy path calls on arrays; this module compiles the *same function objects*
with ``numba.njit`` and only adds the loops over environments and agents and the
ring-neighbour indexing (``(i ± 1) mod N``, which the numpy path writes with ``np.roll``).
The formulas write and read observations by field name, at the layout's
:class:`~formation_marl.observation.FieldColumns` (:data:`FIELD_COLUMNS`, a compile-time
constant here), never at literal offsets: a new observation field needs nothing in this
module. ``tests/test_fast_path.py`` checks that both paths agree to 1e-12 in float64.

The kernels take arrays and return arrays: :class:`FusedKernels` is built from the
configuration and the formation, and each call receives the state arrays it advances
(in place) and returns new output arrays. It knows nothing of the simulator.

numba is optional (the ``fast`` extra). :func:`formation_marl.jit.numba_available` says
whether it imports (:mod:`formation_marl.jit` holds the compiling machinery);
:mod:`formation_marl.backend` decides when this path runs.

Environments are independent, so the loop over them runs in parallel threads
(``numba.prange``) from :data:`PARALLEL_MIN_AGENTS` agents in all up; below that (and at
``B = 1``, where PettingZoo runs) a serial loop avoids waking the thread pool.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from formation_marl.config import EnvConfig
from formation_marl.formulas import (
    ERROR_NAMES,
    IMITATION_REWARD,
    MIN_REWARD,
    REWARD_CODES,
    TEAM_REWARD,
    clip_acceleration,
    error_components,
    excess_effort,
    floor_reward,
    holding_acceleration,
    imitation_error,
    limit_cycle_components,
    local_observation,
    local_reward,
    log_reward,
    measured_observation_of_angles,
    observed_limit_cycle,
    zero_order_hold,
)
from formation_marl.geometry import (
    angular_rate_of,
    frenet_components,
    frenet_heading,
    vector_norm,
    world_components,
    wrap_angle_difference,
)
from formation_marl.jit import (
    NUMBA_IMPORT_ERROR,
    inlined_formula,
    kernel,
    kernel_angles_are_numpys,
    numba,
    numba_available,
)
from formation_marl.normals import fill_normals
from formation_marl.observation import OBSERVATION_FIELDS, WORLD_HEADING_FIELD, FieldColumns, ObservationLayout
from formation_marl.planes import padded_planes

__all__ = [
    "numba_available",
    "FusedKernels",
    "KernelOutputs",
    "compiled_expert_action",
    "kernel_angles_are_numpys",
    "PARALLEL_MIN_AGENTS",
]

# Below this many agents in all (or with one environment) the serial kernel is faster
# than waking the thread pool; threads split the environments, never one environment.
PARALLEL_MIN_AGENTS = 384

# Planes of the refresh's scratch array (WORK_COLUMNS, B, N); with sensing noise NOISY_COLUMNS
# more: the measured positions (own, next, prev) and their angles (arctan2 between passes).
_REL_X, _REL_Y, _VEL_X, _VEL_Y, _DISTANCE, _COS, _SIN, _ANGLE, _RATE = range(9)
WORK_COLUMNS = 9
_MEASURED_X, _MEASURED_Y, _MEASURED_ANGLE = (9, 10, 11), (12, 13, 14), (15, 16, 17)
NOISY_COLUMNS = 9
ERROR_COUNT = len(ERROR_NAMES)

# The layout's columns as module-level constants: numba freezes a global (named) tuple into
# a compile-time constant, so the kernel's stores and loads need no index lookups (columns
# passed as an array cost 10-20% of a step). The kernels refuse a layout whose columns
# differ (see layout_offsets).
_FRENET_LAYOUT = ObservationLayout.for_action_frame("frenet")
FIELD_COLUMNS: FieldColumns = _FRENET_LAYOUT.field_columns
HEADING_COLUMN = ObservationLayout.for_action_frame("world")[WORLD_HEADING_FIELD[0]].start




def layout_offsets(layout: ObservationLayout) -> Tuple[FieldColumns, int]:
    """Where ``layout`` puts what the kernel writes and reads: the first column of each
    field of :data:`~formation_marl.observation.OBSERVATION_FIELDS` and the column of
    ``world_heading`` (-1 when absent). ``ValueError`` when the layout has fields the
    kernel does not write."""
    present = set(layout.slices) - {WORLD_HEADING_FIELD[0]}
    written = {name for name, _, _ in OBSERVATION_FIELDS}
    unknown, missing = sorted(present - written), sorted(written - present)
    if unknown or missing:
        raise ValueError(f"fused kernel: layout fields unknown {unknown}, missing {missing}")
    heading = layout[WORLD_HEADING_FIELD[0]].start if WORLD_HEADING_FIELD[0] in layout.slices else -1
    return layout.field_columns, heading


def _is_kernel_layout(offsets: Tuple[FieldColumns, int]) -> bool:
    columns, heading = offsets
    return columns == FIELD_COLUMNS and heading in (-1, HEADING_COLUMN)


class KernelOutputs(NamedTuple):
    """What one kernel call returns (new arrays each call).

    Attributes:
        observations: ``(B, N, obs_dim)``.
        errors: ``(5, B, N)``, rows in the order of :data:`formation_marl.formulas.ERROR_NAMES`.
        out_of_bounds: ``(B, N)`` bool, ``ρ > bound``.
        non_finite: ``(B,)`` bool, the state or an output is not finite.
        rewards: ``(B, N)``, floored at ``MIN_REWARD``, then log-transformed if so configured (a step only).
        terminated, truncated: ``(B,)`` bool (a step only).
    """

    observations: np.ndarray
    errors: np.ndarray
    out_of_bounds: np.ndarray
    non_finite: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


if numba is not None:


    _frenet_heading = inlined_formula(frenet_heading)
    _angular_rate_of = inlined_formula(angular_rate_of)
    _wrap_angle_difference = inlined_formula(wrap_angle_difference)
    _vector_norm = inlined_formula(vector_norm)
    _frenet_components = inlined_formula(frenet_components)
    _world_components = inlined_formula(world_components)
    _local_observation = inlined_formula(local_observation)
    _measured_observation = inlined_formula(measured_observation_of_angles)
    _error_components = inlined_formula(error_components)
    _limit_cycle_components = inlined_formula(limit_cycle_components)
    _observed_limit_cycle = inlined_formula(observed_limit_cycle)
    _zero_order_hold = inlined_formula(zero_order_hold)
    _holding_acceleration = inlined_formula(holding_acceleration)
    _excess_effort = inlined_formula(excess_effort)
    _imitation_error = inlined_formula(imitation_error)
    _local_reward = inlined_formula(local_reward)
    _clip_acceleration = inlined_formula(clip_acceleration)
    _floor_reward = inlined_formula(floor_reward)
    _log_reward = inlined_formula(log_reward)
    _fill_normals = inlined_formula(fill_normals)

    @kernel
    def _expert_of_row(row, gains):
        """The paper's law on one observation row, its inputs read at :data:`FIELD_COLUMNS`."""
        return _observed_limit_cycle(row, FIELD_COLUMNS, gains[0], gains[1], gains[2], gains[3])

    @kernel
    def _geometry_env(env, positions, velocities, target_position, target_velocity, work, non_finite, with_angles):
        """First pass of a refresh for environment ``env``: relative state, distance, heading
        and angular rate of each agent into the ``work`` planes ``(WORK_COLUMNS, B, N)``, and
        with ``with_angles`` its polar angle (see :func:`kernel_angles_are_numpys`)."""
        finite = True
        for agent in range(positions.shape[1]):
            rel_x = positions[env, agent, 0] - target_position[env, 0]
            rel_y = positions[env, agent, 1] - target_position[env, 1]
            vel_x = velocities[env, agent, 0] - target_velocity[env, 0]
            vel_y = velocities[env, agent, 1] - target_velocity[env, 1]
            finite &= np.isfinite(positions[env, agent, 0]) & np.isfinite(positions[env, agent, 1])
            finite &= np.isfinite(velocities[env, agent, 0]) & np.isfinite(velocities[env, agent, 1])
            distance = _vector_norm(rel_x, rel_y)
            cos, sin, safe_distance = _frenet_heading(rel_x, rel_y, distance)
            work[_REL_X, env, agent] = rel_x
            work[_REL_Y, env, agent] = rel_y
            work[_VEL_X, env, agent] = vel_x
            work[_VEL_Y, env, agent] = vel_y
            work[_DISTANCE, env, agent] = distance
            work[_COS, env, agent] = cos
            work[_SIN, env, agent] = sin
            work[_RATE, env, agent] = _angular_rate_of(rel_x, rel_y, vel_x, vel_y, safe_distance)
            if with_angles:
                work[_ANGLE, env, agent] = np.arctan2(rel_y, rel_x)
        non_finite[env] = not finite

    @kernel
    def _measure_env(env, work, noise, noise_scale, noise_keys, with_angles):
        """With sensing noise, after :func:`_geometry_env`: the standard normal draws of
        ``env`` (:mod:`formation_marl.normals` of ``noise_keys`` ``(key, derived key)``, at
        element ``(env · N + agent) · 12 + column``) into ``noise[env]``, then the positions
        each agent measures (its own, its successor's, its predecessor's, plus
        ``noise_scale · noise[env, agent]`` at columns 0-1, 4-5, 8-9) into the
        ``_MEASURED_*`` planes, and with ``with_angles`` their polar angles."""
        count = work.shape[2]
        columns = noise.shape[2]
        for agent in range(count):
            _fill_normals(noise[env, agent], noise_keys[0], noise_keys[1], np.uint64((env * count + agent) * columns))
        for agent in range(count):
            sources = (agent, (agent + 1) % count, (agent - 1 + count) % count)
            for which in range(3):
                x, y, source = _MEASURED_X[which], _MEASURED_Y[which], sources[which]
                work[x, env, agent] = work[_REL_X, env, source] + noise_scale * noise[env, agent, 4 * which]
                work[y, env, agent] = work[_REL_Y, env, source] + noise_scale * noise[env, agent, 4 * which + 1]
                if with_angles:
                    work[_MEASURED_ANGLE[which], env, agent] = np.arctan2(work[y, env, agent], work[x, env, agent])

    @kernel
    def _features_env(
        env, target_acceleration, radii, gaps, omega, with_heading, bound, gains, limits, with_expert,
        work, observations, errors, expert, out_of_bounds, non_finite, with_noise, noise, noise_scale,
    ):  # fmt: skip
        """Second pass, once the angles are in ``work``: observations ``(N, obs_dim)``, errors
        ``(5, N)``, bounds and (if asked) the clipped expert of environment ``env``; marks
        ``non_finite[env]`` when an output overflowed. With ``with_noise`` the observations
        are those of the measurements ``(p̄, v̄)`` of self, successor and predecessor plus
        ``noise_scale · noise[env, agent]`` ``(12,)`` (the numpy path's order and products)."""
        num_agents = observations.shape[1]
        acceleration_x = target_acceleration[env, 0]
        acceleration_y = target_acceleration[env, 1]
        # Whether every output is finite (a finite state can overflow). A running AND of
        # comparisons, not a floating-point sum, so no long chain of additions.
        finite = True
        for agent in range(num_agents):
            # Ring neighbours without an integer division each (they cost as much as a formula).
            successor = agent + 1 if agent + 1 < num_agents else 0
            predecessor = agent - 1 if agent > 0 else num_agents - 1
            cos, sin, distance = work[_COS, env, agent], work[_SIN, env, agent], work[_DISTANCE, env, agent]
            angle, rate = work[_ANGLE, env, agent], work[_RATE, env, agent]
            rel_x, rel_y = work[_REL_X, env, agent], work[_REL_Y, env, agent]
            vel_x, vel_y = work[_VEL_X, env, agent], work[_VEL_Y, env, agent]
            gap_next = _wrap_angle_difference(work[_ANGLE, env, successor] - angle)
            gap_prev = _wrap_angle_difference(angle - work[_ANGLE, env, predecessor])
            radius, gap, previous_gap = radii[agent], gaps[agent], gaps[predecessor]
            if with_noise:
                x, y, angles, scale = _MEASURED_X, _MEASURED_Y, _MEASURED_ANGLE, noise_scale
                cos, sin = _measured_observation(
                    observations[env, agent], FIELD_COLUMNS,
                    work[x[0], env, agent], work[y[0], env, agent],
                    vel_x + scale * noise[env, agent, 2], vel_y + scale * noise[env, agent, 3],
                    work[x[1], env, agent], work[y[1], env, agent],
                    work[_VEL_X, env, successor] + scale * noise[env, agent, 6],
                    work[_VEL_Y, env, successor] + scale * noise[env, agent, 7],
                    work[x[2], env, agent], work[y[2], env, agent],
                    work[_VEL_X, env, predecessor] + scale * noise[env, agent, 10],
                    work[_VEL_Y, env, predecessor] + scale * noise[env, agent, 11],
                    acceleration_x, acceleration_y, radius, gap, previous_gap, omega,
                    work[angles[0], env, agent], work[angles[1], env, agent], work[angles[2], env, agent],
                )  # fmt: skip
            else:
                _local_observation(
                    observations[env, agent],
                    FIELD_COLUMNS,
                    cos=cos,
                    sin=sin,
                    distance=distance,
                    velocity_x=vel_x,
                    velocity_y=vel_y,
                    target_acceleration_x=acceleration_x,
                    target_acceleration_y=acceleration_y,
                    next_offset_x=work[_REL_X, env, successor] - rel_x,
                    next_offset_y=work[_REL_Y, env, successor] - rel_y,
                    next_velocity_x=work[_VEL_X, env, successor] - vel_x,
                    next_velocity_y=work[_VEL_Y, env, successor] - vel_y,
                    prev_offset_x=work[_REL_X, env, predecessor] - rel_x,
                    prev_offset_y=work[_REL_Y, env, predecessor] - rel_y,
                    prev_velocity_x=work[_VEL_X, env, predecessor] - vel_x,
                    prev_velocity_y=work[_VEL_Y, env, predecessor] - vel_y,
                    radius=radius,
                    gap=gap,
                    previous_gap=previous_gap,
                    omega=omega,
                    gap_next=gap_next,
                    gap_prev=gap_prev,
                    gap_rate_next=work[_RATE, env, successor] - rate,
                    gap_rate_prev=rate - work[_RATE, env, predecessor],
                    angular_rate=rate,
                )
            if with_heading:
                observations[env, agent, HEADING_COLUMN] = cos
                observations[env, agent, HEADING_COLUMN + 1] = sin
            components = _error_components(
                distance, radius, gap_next, gap, gap_prev, previous_gap, rate, omega, _vector_norm(vel_x, vel_y)
            )
            errors[0, env, agent] = components[0]
            errors[1, env, agent] = components[1]
            errors[2, env, agent] = components[2]
            errors[3, env, agent] = components[3]
            errors[4, env, agent] = components[4]
            out_of_bounds[env, agent] = distance > bound
            for column in range(observations.shape[2]):
                finite &= np.isfinite(observations[env, agent, column])
            for row in range(ERROR_COUNT):
                finite &= np.isfinite(errors[row, env, agent])
            if with_expert:
                # From the observation values as stored (their dtype), as the numpy path does.
                radial, tangential = _expert_of_row(observations[env, agent], gains)
                expert[env, agent, 0] = _clip_acceleration(radial, limits[agent])
                expert[env, agent, 1] = _clip_acceleration(tangential, limits[agent])
        if not finite:
            non_finite[env] = True

    @kernel
    def _step_env(
        env, positions, velocities, actions, frenet_actions, limits, dt, old_target_acceleration, omega,
        reward_code, expert, rewards, steps, work, with_disturbance, disturbance,
    ):  # fmt: skip
        """Count the step and apply clipped actions of environment ``env`` over one period
        (exact ZOH); leave the step's effort term (or the imitation error) in ``rewards[env]``
        for :func:`_finish_env`. The heading and relative position of the current state are
        those its refresh left in ``work`` (the numpy path uses its cached geometry alike).
        With ``with_disturbance``, ``disturbance[env, agent]`` (world frame) is added to the
        executed acceleration after the effort term."""
        steps[env] += 1
        for agent in range(positions.shape[1]):
            rel_x, rel_y = work[_REL_X, env, agent], work[_REL_Y, env, agent]
            cos, sin = work[_COS, env, agent], work[_SIN, env, agent]
            first = _clip_acceleration(actions[env, agent, 0], limits[agent])
            second = _clip_acceleration(actions[env, agent, 1], limits[agent])
            if frenet_actions:
                radial, tangential = first, second
                world_x, world_y = _world_components(cos, sin, first, second)
            else:
                world_x, world_y = first, second
                radial, tangential = _frenet_components(cos, sin, first, second)
            if reward_code == IMITATION_REWARD:
                rewards[env, agent] = _imitation_error(radial, tangential, expert[env, agent, 0], expert[env, agent, 1])
            else:
                holding_x = _holding_acceleration(old_target_acceleration[env, 0], omega, rel_x)
                holding_y = _holding_acceleration(old_target_acceleration[env, 1], omega, rel_y)
                rewards[env, agent] = _excess_effort(world_x, world_y, holding_x, holding_y)
            if with_disturbance:
                world_x = world_x + disturbance[env, agent, 0]
                world_y = world_y + disturbance[env, agent, 1]
            position, velocity = _zero_order_hold(positions[env, agent, 0], velocities[env, agent, 0], world_x, dt)
            positions[env, agent, 0] = position
            velocities[env, agent, 0] = velocity
            position, velocity = _zero_order_hold(positions[env, agent, 1], velocities[env, agent, 1], world_y, dt)
            positions[env, agent, 1] = position
            velocities[env, agent, 1] = velocity

    @kernel
    def _finish_env(
        env, reward_code, weights, errors, non_finite, rewards, out_of_bounds, steps, max_steps, terminated, truncated
    ):  # fmt: skip
        """Turn the step's effort term (or imitation error) into the reward of ``env``, floored
        at ``MIN_REWARD`` (all of it where the env is not finite), then through the log
        transform when ``weights[4]`` (its floor squared) is not 0; set its episode-end flags."""
        num_agents = rewards.shape[1]
        ended = non_finite[env]
        for agent in range(num_agents):
            ended = ended or out_of_bounds[env, agent]
        terminated[env] = ended
        truncated[env] = steps[env] >= max_steps and not ended
        if non_finite[env]:
            for agent in range(num_agents):
                rewards[env, agent] = MIN_REWARD
        elif reward_code == IMITATION_REWARD:
            for agent in range(num_agents):
                rewards[env, agent] = _floor_reward(-rewards[env, agent])
        else:
            total = 0.0
            for agent in range(num_agents):
                # Error rows in the order of ERROR_NAMES: radial, gap, prev_gap, rate.
                reward = _local_reward(
                    errors[0, env, agent], errors[1, env, agent], errors[2, env, agent], errors[3, env, agent],
                    rewards[env, agent], weights[0], weights[1], weights[2], weights[3],
                )  # fmt: skip
                rewards[env, agent] = _floor_reward(reward)
                total += reward
            if reward_code == TEAM_REWARD:
                mean = _floor_reward(total / num_agents)
                for agent in range(num_agents):
                    rewards[env, agent] = mean
        if weights[4] != 0.0:
            for agent in range(num_agents):
                rewards[env, agent] = _log_reward(rewards[env, agent], weights[4])

    def _make_loops(parallel: bool):
        loop_range = numba.prange if parallel else range

        def first_pass(
            with_step, positions, velocities, actions, frenet_actions, limits, dt, old_target_acceleration, omega,
            reward_code, expert, rewards, steps, target_position, target_velocity, work, non_finite, envs,
            with_disturbance, disturbance, with_noise, noise, noise_scale, noise_keys, with_angles,
        ):  # fmt: skip
            for position in loop_range(envs.shape[0]):
                env = envs[position]
                if with_step:
                    _step_env(
                        env, positions, velocities, actions, frenet_actions, limits, dt, old_target_acceleration,
                        omega, reward_code, expert, rewards, steps, work, with_disturbance, disturbance,
                    )  # fmt: skip
                _geometry_env(env, positions, velocities, target_position, target_velocity, work, non_finite, with_angles)
                if with_noise:
                    _measure_env(env, work, noise, noise_scale, noise_keys, with_angles)

        def second_pass(
            with_finish, target_acceleration, radii, gaps, omega, with_heading, bound, gains, limits,
            with_expert, work, observations, errors, expert, out_of_bounds, non_finite, reward_code,
            weights, rewards, steps, max_steps, terminated, truncated, envs, with_noise, noise, noise_scale,
        ):  # fmt: skip
            for position in loop_range(envs.shape[0]):
                env = envs[position]
                _features_env(
                    env, target_acceleration, radii, gaps, omega, with_heading, bound, gains, limits,
                    with_expert, work, observations, errors, expert, out_of_bounds, non_finite, with_noise,
                    noise, noise_scale,
                )  # fmt: skip
                if with_finish:
                    _finish_env(
                        env, reward_code, weights, errors, non_finite, rewards, out_of_bounds, steps, max_steps,
                        terminated, truncated,
                    )  # fmt: skip

        # Distinct names keep numba's on-disk cache entries of the two variants apart.
        suffix = "parallel" if parallel else "serial"
        first_pass.__name__ = first_pass.__qualname__ = f"first_pass_{suffix}"
        second_pass.__name__ = second_pass.__qualname__ = f"second_pass_{suffix}"
        return kernel(first_pass, parallel=parallel), kernel(second_pass, parallel=parallel)

    _SERIAL = _make_loops(parallel=False)
    _PARALLEL = _make_loops(parallel=True)

    def _make_expert(parallel: bool):
        loop_range = numba.prange if parallel else range

        def expert_rows(observations, gains, out):
            for row in loop_range(observations.shape[0]):
                radial, tangential = _expert_of_row(observations[row], gains)
                out[row, 0] = radial
                out[row, 1] = tangential

        expert_rows.__name__ = expert_rows.__qualname__ = f"expert_rows_{'parallel' if parallel else 'serial'}"
        return kernel(expert_rows, parallel=parallel)


    _EXPERT_SERIAL = _make_expert(parallel=False)
    _EXPERT_PARALLEL = _make_expert(parallel=True)




@functools.lru_cache(maxsize=16)
def _layout_is_kernel_layout(layout: ObservationLayout) -> bool:
    try:
        return _is_kernel_layout(layout_offsets(layout))
    except ValueError:
        return False


def compiled_expert_action(observations: np.ndarray, layout: ObservationLayout, gains: np.ndarray) -> Optional[np.ndarray]:
    """The paper's law on observations ``(..., obs_dim)`` by the compiled loop, as
    ``(..., 2)`` Frenet accelerations; ``None`` where that loop does not apply (numba
    missing, a layout other than the standard one, not a float array), so the caller runs
    the numpy path. ``gains`` is ``(lam1, lam2, mu, sigma)``."""
    if numba is None:
        return None
    if not isinstance(observations, np.ndarray) or observations.dtype not in (np.float64, np.float32):
        return None
    if observations.ndim < 1 or observations.shape[-1] != layout.size or not _layout_is_kernel_layout(layout):
        return None
    rows = observations.reshape(-1, layout.size)
    out = np.empty((rows.shape[0], 2), dtype=observations.dtype)
    expert = _EXPERT_PARALLEL if rows.shape[0] >= PARALLEL_MIN_AGENTS else _EXPERT_SERIAL
    expert(rows, gains, out)
    return out.reshape(observations.shape[:-1] + (2,))


TargetState = Tuple[np.ndarray, np.ndarray, np.ndarray]


class FusedKernels:
    """The compiled step and refresh for one configuration (its constants bound once).

    Args:
        config: the :class:`~formation_marl.config.EnvConfig` (dt, limits, weights, reward mode).
        num_envs: ``B``.
        layout: the observation layout to write.
        gains: the expert's ``(lam1, lam2, mu, sigma)``.
        radii, gaps: the formation's ``R`` and ``d``, ``(N,)``, in the state's dtype.
    """

    def __init__(
        self,
        config: EnvConfig,
        num_envs: int,
        layout: ObservationLayout,
        gains: Sequence[float],
        radii: np.ndarray,
        gaps: np.ndarray,
    ):
        if numba is None:
            raise ImportError(
                "backend='numba' needs numba: pip install 'formation-marl[fast]'"
            ) from NUMBA_IMPORT_ERROR
        offsets = layout_offsets(layout)
        if not _is_kernel_layout(offsets):
            raise ValueError(f"fused kernel: layout columns {offsets}, expected {(FIELD_COLUMNS, HEADING_COLUMN)}")
        self.with_heading = offsets[1] >= 0
        self.config = config
        self.num_envs, self.num_agents = int(num_envs), len(radii)
        self.dtype = np.dtype(config.dtype)
        self.radii, self.gaps, self.omega = radii, gaps, config.spec.omega
        self.gains = np.asarray(gains, dtype=np.float64)
        # The reward's weights, then the log transform's floor squared (0: no transform).
        log_floor_squared = config.reward_log_floor**2 if config.reward_transform == "log" else 0.0
        self.weights = np.array(
            [config.radial_weight, config.gap_weight, config.rate_weight, config.effort_weight, log_floor_squared]
        )
        self.reward_code = REWARD_CODES[config.reward]
        self.with_expert = self.reward_code == IMITATION_REWARD
        self.frenet_actions = config.action_frame == "frenet"
        self.observation_size = layout.size
        # One block for all planes, so that the noisy ones are skewed against the others too.
        planes = WORK_COLUMNS + (NOISY_COLUMNS if config.observation_noise else 0)
        self.work = padded_planes(planes, self.num_envs, self.num_agents, np.float64)
        self.noise_scale = float(config.observation_noise)
        parallel = self.num_envs >= 2 and self.num_envs * self.num_agents >= PARALLEL_MIN_AGENTS
        self.first_pass, self.second_pass = _PARALLEL if parallel else _SERIAL
        self.all_envs = np.arange(self.num_envs)
        self.kernel_angles = kernel_angles_are_numpys()
        self.limits = np.ascontiguousarray(config.acceleration_limits, dtype=np.float64)
        # Stand-ins for the step-only actions of a refresh and for perturbations that are off.
        self._no_actions = np.zeros((1, 1, 2), dtype=self.dtype)
        self._no_disturbance = np.zeros((1, 1, 2))
        self._no_noise = np.zeros((1, 1, 12), dtype=np.float32)
        self._no_noise_keys = np.zeros(2, dtype=np.uint64)

    def _run(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        steps: np.ndarray,
        expert_cache: np.ndarray,
        actions: Optional[np.ndarray],
        old_target_state: TargetState,
        new_target_state: TargetState,
        envs: Optional[np.ndarray] = None,
        current: Optional[Tuple[np.ndarray, Sequence[np.ndarray], np.ndarray, np.ndarray]] = None,
        in_place: bool = False,
        disturbance: Optional[np.ndarray] = None,
        noise: Optional[Any] = None,
    ) -> KernelOutputs:
        config = self.config
        with_step = actions is not None
        shape = (self.num_envs, self.num_agents)
        # New arrays every call (see the simulator's module doc); errors and rewards share one
        # block and the flags another, to keep allocations few at small B.
        values = padded_planes(ERROR_COUNT + 1, self.num_envs, self.num_agents, self.dtype)
        errors, rewards = values[:ERROR_COUNT], values[ERROR_COUNT]
        non_finite, terminated, truncated = np.empty((3, self.num_envs), dtype=bool)
        if envs is None:
            envs = self.all_envs
            observations = np.empty(shape + (self.observation_size,), dtype=self.dtype)
            out_of_bounds = np.empty(shape, dtype=bool)
        else:
            # A refresh of some environments (a reset): the others keep their current outputs.
            current_observations, current_errors, current_bounds, current_non_finite = current
            observations = current_observations if in_place else current_observations.copy()
            for row, component in enumerate(current_errors):
                errors[row] = component
            out_of_bounds = current_bounds.copy()
            non_finite[:] = current_non_finite
        _, _, old_acceleration = old_target_state
        position, velocity, acceleration = new_target_state
        work = self.work
        self.first_pass(
            with_step, positions, velocities, actions if with_step else self._no_actions, self.frenet_actions,
            self.limits, config.dt, old_acceleration, self.omega, self.reward_code, expert_cache,
            rewards, steps, position, velocity, work, non_finite, envs,
            disturbance is not None, self._no_disturbance if disturbance is None else disturbance,
            noise is not None, self._no_noise if noise is None else noise.values, self.noise_scale,
            self._no_noise_keys if noise is None else noise.keys, self.kernel_angles,
        )  # fmt: skip
        if not self.kernel_angles:
            np.arctan2(work[_REL_Y], work[_REL_X], out=work[_ANGLE])
            if noise is not None:
                for x, y, angle in zip(_MEASURED_X, _MEASURED_Y, _MEASURED_ANGLE):
                    np.arctan2(work[y], work[x], out=work[angle])
        self.second_pass(
            with_step, acceleration, self.radii, self.gaps, self.omega, self.with_heading,
            config.bound, self.gains, self.limits, self.with_expert, work,
            observations, errors, expert_cache, out_of_bounds, non_finite, self.reward_code, self.weights,
            rewards, steps, config.max_steps, terminated, truncated, envs,
            noise is not None, self._no_noise if noise is None else noise.values, self.noise_scale,
        )  # fmt: skip
        return KernelOutputs(observations, errors, out_of_bounds, non_finite, rewards, terminated, truncated)

    def refresh(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        steps: np.ndarray,
        expert_cache: np.ndarray,
        target_state: TargetState,
        env_mask: Optional[np.ndarray] = None,
        current: Optional[Tuple[np.ndarray, Sequence[np.ndarray], np.ndarray, np.ndarray]] = None,
        in_place: bool = False,
        noise: Optional[Any] = None,
    ) -> KernelOutputs:
        """Outputs of the current state ``positions``, ``velocities`` ``(B, N, 2)`` about
        ``target_state`` (new arrays; ``rewards`` and the flags are not set); fills
        ``expert_cache`` ``(B, N, 2)`` with the imitation reward. With ``env_mask`` ``(B,)``
        and ``current`` (observations, the five error arrays, out_of_bounds, non_finite of
        the other environments), only those environments are recomputed; the other rows
        are copies of ``current`` (``in_place``: its observation array itself is written).
        ``noise``: the :class:`~formation_marl.perturbations.MeasurementDraws` of the
        measurement noise (its keys; the kernel writes the draws of the environments it
        recomputes into its ``values`` ``(B, N, 12)`` and scales them by
        ``observation_noise``, see :func:`_measure_env`)."""
        if env_mask is None or env_mask.all() or current is None:
            return self._run(positions, velocities, steps, expert_cache, None, target_state, target_state, noise=noise)
        return self._run(
            positions, velocities, steps, expert_cache, None, target_state, target_state,
            np.flatnonzero(env_mask), current, in_place, noise=noise,
        )  # fmt: skip

    def step(
        self,
        positions: np.ndarray,
        velocities: np.ndarray,
        steps: np.ndarray,
        expert_cache: np.ndarray,
        actions: np.ndarray,
        old_target_state: TargetState,
        new_target_state: TargetState,
        disturbance: Optional[np.ndarray] = None,
        noise: Optional[Any] = None,
    ) -> KernelOutputs:
        """Count the step (``steps`` ``(B,)`` in place) and advance ``positions`` and
        ``velocities`` in place by one period with validated ``actions`` ``(B, N, 2)``;
        the outputs are those of the new state, with rewards and episode-end flags.
        ``disturbance`` ``(B, N, 2)``: an unobserved world-frame acceleration added to the
        executed one; ``noise``: the new state's measurement noise."""
        return self._run(
            positions, velocities, steps, expert_cache, actions, old_target_state, new_target_state,
            disturbance=disturbance, noise=noise,
        )  # fmt: skip
