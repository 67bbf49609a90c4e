"""The compiled path: one fused numba kernel per step for physics, Frenet features,
observations, errors, rewards and (for the imitation reward) the expert.

No formula is written here. The per-element formulas are the functions of
:mod:`formation_marl.geometry` (:func:`~formation_marl.geometry.frenet_heading`,
:func:`~formation_marl.geometry.wrap_angle_difference`, ...), :mod:`formation_marl.controller`
(:func:`~formation_marl.controller.limit_cycle_components`) and
:mod:`formation_marl.simulator` (:func:`~formation_marl.simulator.zero_order_hold`,
:func:`~formation_marl.simulator.local_reward`, ...), which the numpy path calls on arrays;
this module compiles the *same function objects* with ``numba.njit`` and only adds the
loops over environments and agents and the ring-neighbour indexing (``(i ± 1) mod N``,
which the numpy path writes with ``np.roll``). ``tests/test_fast_path.py`` checks that both
paths agree to 1e-12 in float64.

numba is optional (the ``fast`` extra). :func:`numba_available` says whether it imports;
the simulator picks this path with ``backend="auto"`` (the default) or ``"numba"``, and the
numpy path with ``backend="numpy"`` or the environment variable
``FORMATION_MARL_BACKEND=numpy``.

Environments are independent, so the loop over them runs in parallel threads
(``numba.prange``) from :data:`PARALLEL_MIN_AGENTS` agents in all up; below that (and at
``B = 1``, where PettingZoo runs) a serial loop avoids waking the thread pool.
"""

from __future__ import annotations

import functools
import os
from typing import TYPE_CHECKING, Optional, Tuple

import numpy as np

from formation_marl.controller import limit_cycle_components
from formation_marl.geometry import (
    angular_rate_of,
    frenet_components,
    frenet_heading,
    vector_norm,
    world_components,
    wrap_angle_difference,
)
from formation_marl.observation import OBSERVATION_FIELDS, WORLD_HEADING_FIELD, ObservationLayout
from formation_marl.simulator import (
    BACKEND_VARIABLE,
    ERROR_NAMES,
    MIN_REWARD,
    clip_acceleration,
    excess_effort,
    floor_reward,
    holding_acceleration,
    local_reward,
    zero_order_hold,
)

if TYPE_CHECKING:  # pragma: no cover
    from formation_marl.simulator import FormationSimulator

try:
    import numba

    _NUMBA_IMPORT_ERROR: Optional[ImportError] = None
except ImportError as error:  # numba is an optional extra
    numba = None
    _NUMBA_IMPORT_ERROR = error

__all__ = ["numba_available", "FusedKernels", "compiled_expert_action", "PARALLEL_MIN_AGENTS", "REWARD_CODES"]

# Below this many agents in all (or with one environment) the serial kernel is faster
# than waking the thread pool; threads split the environments, never one environment.
PARALLEL_MIN_AGENTS = 384

# Reward modes as integers for the kernel.
REWARD_CODES = {"local": 0, "team": 1, "imitation": 2}

# Columns of the per-agent scratch array (B, N, WORK_COLUMNS) of the refresh.
_REL_X, _REL_Y, _VEL_X, _VEL_Y, _DISTANCE, _COS, _SIN, _ANGLE, _RATE = range(9)
WORK_COLUMNS = 9

# Observation fields the kernel writes. Their start indices are read from the layout by
# name into module constants (compile-time constants for numba, so stores need no index
# lookups); FusedKernels checks that a simulator's layout has exactly these starts.
KERNEL_FIELDS: Tuple[str, ...] = tuple(name for name, _, _ in OBSERVATION_FIELDS)
_STARTS = {name: part.start for name, part in ObservationLayout.for_action_frame("world").slices.items()}
_TARGET_DISTANCE = _STARTS["target_distance"]
_TARGET_VELOCITY = _STARTS["target_velocity"]
_TARGET_ACCELERATION = _STARTS["target_acceleration"]
_NEXT_POSITION = _STARTS["next_position"]
_NEXT_VELOCITY = _STARTS["next_velocity"]
_PREV_POSITION = _STARTS["prev_position"]
_PREV_VELOCITY = _STARTS["prev_velocity"]
_DESIRED_RADIUS = _STARTS["desired_radius"]
_DESIRED_GAP_NEXT = _STARTS["desired_gap_next"]
_DESIRED_GAP_PREV = _STARTS["desired_gap_prev"]
_DESIRED_RATE = _STARTS["desired_rate"]
_GAP_NEXT = _STARTS["gap_next"]
_GAP_PREV = _STARTS["gap_prev"]
_GAP_RATE_NEXT = _STARTS["gap_rate_next"]
_GAP_RATE_PREV = _STARTS["gap_rate_prev"]
_RADIAL_ERROR = _STARTS["radial_error"]
_ANGULAR_RATE = _STARTS["angular_rate"]
_WORLD_HEADING = _STARTS["world_heading"]


# Planes of B·N values (the work planes, the error and reward rows) start this many bytes
# apart modulo a 4 KiB page. When B·N is a multiple of 512 (B = 1,024, 4,096, ...) whole
# planes would start at the same offset in a page, map to the same L1 cache sets and evict
# one another at every agent (measured: 10x slower at B = 4,096); 448 spreads nine planes.
PLANE_SKEW_BYTES = 448
PAGE_BYTES = 4096


def padded_planes(count: int, num_envs: int, num_agents: int, dtype: np.dtype) -> np.ndarray:
    """An uninitialised ``(count, B, N)`` array whose planes are each C-contiguous and start
    :data:`PLANE_SKEW_BYTES` apart modulo a page (see there)."""
    itemsize = np.dtype(dtype).itemsize
    plane_bytes = num_envs * num_agents * itemsize
    if plane_bytes < PAGE_BYTES:
        # Small planes share cache sets with nothing much; skip the reshapes (small B).
        return np.empty((count, num_envs, num_agents), dtype=dtype)
    stride_bytes = -(-plane_bytes // PAGE_BYTES) * PAGE_BYTES + PLANE_SKEW_BYTES
    stride = stride_bytes // itemsize
    flat = np.empty(count * stride, dtype=dtype)
    return flat.reshape(count, stride)[:, : num_envs * num_agents].reshape(count, num_envs, num_agents)


def numba_available() -> bool:
    """Whether numba imports (install the ``fast`` extra to get it)."""
    return numba is not None


def layout_offsets(layout: ObservationLayout) -> Tuple[np.ndarray, int]:
    """Start index of each of :data:`KERNEL_FIELDS` in ``layout`` and that of
    ``world_heading`` (-1 when absent). ``ValueError`` when the layout has fields the
    kernel does not write."""
    slices = layout.slices
    expected = set(KERNEL_FIELDS) | {WORLD_HEADING_FIELD[0]}
    unknown = sorted(set(slices) - expected)
    missing = sorted(set(KERNEL_FIELDS) - set(slices))
    if unknown or missing:
        raise ValueError(f"fused kernel: layout fields unknown {unknown}, missing {missing}")
    offsets = np.array([slices[name].start for name in KERNEL_FIELDS], dtype=np.int64)
    heading = slices[WORLD_HEADING_FIELD[0]].start if WORLD_HEADING_FIELD[0] in slices else -1
    return offsets, heading


if numba is not None:
    _jit = numba.njit(cache=True, inline="always")
    _frenet_heading = _jit(frenet_heading)
    _angular_rate_of = _jit(angular_rate_of)
    _wrap_angle_difference = _jit(wrap_angle_difference)
    _vector_norm = _jit(vector_norm)
    _frenet_components = _jit(frenet_components)
    _world_components = _jit(world_components)
    _limit_cycle_components = _jit(limit_cycle_components)
    _zero_order_hold = _jit(zero_order_hold)
    _holding_acceleration = _jit(holding_acceleration)
    _excess_effort = _jit(excess_effort)
    _local_reward = _jit(local_reward)
    _clip_acceleration = _jit(clip_acceleration)
    _floor_reward = _jit(floor_reward)

    @numba.njit(cache=True)
    def _geometry_env(env, positions, velocities, target_position, target_velocity, work, non_finite):
        """First pass of a refresh for environment ``env``: relative state, distance, heading
        and angular rate of each agent into the ``work`` planes ``(WORK_COLUMNS, B, N)``."""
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
        non_finite[env] = not finite

    @numba.njit(cache=True)
    def _features_env(
        env, target_acceleration, radii, gaps, omega, with_heading, bound, gains, limit, with_expert,
        work, observations, errors, expert, out_of_bounds, non_finite,
    ):  # fmt: skip
        """Second pass, once the angles are in ``work``: observations ``(N, obs_dim)``, errors
        ``(5, N)``, bounds and (if asked) the clipped expert of environment ``env``; marks
        ``non_finite[env]`` when an output overflowed."""
        num_agents = observations.shape[1]
        acceleration_x = target_acceleration[env, 0]
        acceleration_y = target_acceleration[env, 1]
        # Whether every output is finite (a finite state can overflow). A running AND of
        # comparisons, not a floating-point sum, so no long chain of additions.
        finite = True
        for agent in range(num_agents):
            successor = (agent + 1) % num_agents
            predecessor = (agent - 1 + num_agents) % num_agents
            cos, sin, distance = work[_COS, env, agent], work[_SIN, env, agent], work[_DISTANCE, env, agent]
            angle, rate = work[_ANGLE, env, agent], work[_RATE, env, agent]
            rel_x, rel_y = work[_REL_X, env, agent], work[_REL_Y, env, agent]
            vel_x, vel_y = work[_VEL_X, env, agent], work[_VEL_Y, env, agent]
            gap_next = _wrap_angle_difference(work[_ANGLE, env, successor] - angle)
            gap_prev = _wrap_angle_difference(angle - work[_ANGLE, env, predecessor])
            gap_rate_next = work[_RATE, env, successor] - rate
            gap_rate_prev = rate - work[_RATE, env, predecessor]
            radial_velocity, tangential_velocity = _frenet_components(cos, sin, vel_x, vel_y)
            acceleration_radial, acceleration_tangential = _frenet_components(cos, sin, acceleration_x, acceleration_y)
            radius, gap, previous_gap = radii[agent], gaps[agent], gaps[predecessor]
            observations[env, agent, _TARGET_DISTANCE] = distance
            observations[env, agent, _TARGET_VELOCITY] = radial_velocity
            observations[env, agent, _TARGET_VELOCITY + 1] = tangential_velocity
            observations[env, agent, _TARGET_ACCELERATION] = acceleration_radial
            observations[env, agent, _TARGET_ACCELERATION + 1] = acceleration_tangential
            # next_position, next_velocity (fields 3, 4), prev_position, prev_velocity (5, 6),
            # each relative to the agent.
            for position_field, velocity_field, other in (
                (_NEXT_POSITION, _NEXT_VELOCITY, successor),
                (_PREV_POSITION, _PREV_VELOCITY, predecessor),
            ):
                along, across = _frenet_components(
                    cos, sin, work[_REL_X, env, other] - rel_x, work[_REL_Y, env, other] - rel_y
                )
                observations[env, agent, position_field] = along
                observations[env, agent, position_field + 1] = across
                along, across = _frenet_components(
                    cos, sin, work[_VEL_X, env, other] - vel_x, work[_VEL_Y, env, other] - vel_y
                )
                observations[env, agent, velocity_field] = along
                observations[env, agent, velocity_field + 1] = across
            observations[env, agent, _DESIRED_RADIUS] = radius
            observations[env, agent, _DESIRED_GAP_NEXT] = gap
            observations[env, agent, _DESIRED_GAP_PREV] = previous_gap
            observations[env, agent, _DESIRED_RATE] = omega
            observations[env, agent, _GAP_NEXT] = gap_next
            observations[env, agent, _GAP_PREV] = gap_prev
            observations[env, agent, _GAP_RATE_NEXT] = gap_rate_next
            observations[env, agent, _GAP_RATE_PREV] = gap_rate_prev
            observations[env, agent, _RADIAL_ERROR] = distance - radius
            observations[env, agent, _ANGULAR_RATE] = rate
            if with_heading:
                observations[env, agent, _WORLD_HEADING] = cos
                observations[env, agent, _WORLD_HEADING + 1] = sin
            errors[0, env, agent] = distance - radius
            errors[1, env, agent] = gap_next - gap
            errors[2, env, agent] = gap_prev - previous_gap
            errors[3, env, agent] = rate - omega
            errors[4, env, agent] = _vector_norm(vel_x, vel_y) - np.abs(radius * omega)
            out_of_bounds[env, agent] = distance > bound
            for column in range(observations.shape[2]):
                finite &= np.isfinite(observations[env, agent, column])
            for row in range(5):
                finite &= np.isfinite(errors[row, env, agent])
            if with_expert:
                # From the observation values as stored (their dtype), as the numpy path does.
                obs = observations[env, agent]
                radial, tangential = _limit_cycle_components(
                    obs[_TARGET_DISTANCE], obs[_TARGET_VELOCITY], obs[_TARGET_VELOCITY + 1], obs[_TARGET_ACCELERATION], obs[_TARGET_ACCELERATION + 1],
                    obs[_DESIRED_RADIUS], obs[_DESIRED_GAP_NEXT], obs[_DESIRED_GAP_PREV], obs[_DESIRED_RATE], obs[_GAP_NEXT],
                    obs[_GAP_PREV], obs[_GAP_RATE_NEXT], obs[_GAP_RATE_PREV], gains[0], gains[1], gains[2], gains[3],
                )  # fmt: skip
                expert[env, agent, 0] = _clip_acceleration(radial, limit)
                expert[env, agent, 1] = _clip_acceleration(tangential, limit)
        if not finite:
            non_finite[env] = True

    @numba.njit(cache=True)
    def _step_env(
        env, positions, velocities, actions, frenet_actions, limit, dt, old_target_position,
        old_target_acceleration, omega, reward_code, expert, rewards, steps, work,
    ):  # fmt: skip
        """Count the step and apply clipped actions of environment ``env`` over one period
        (exact ZOH); leave the step's effort term (or the imitation error) in ``rewards[env]``
        for :func:`_finish_env`. The heading and relative position of the current state are
        those its refresh left in ``work`` (the numpy path uses its cached geometry alike)."""
        steps[env] += 1
        for agent in range(positions.shape[1]):
            rel_x, rel_y = work[_REL_X, env, agent], work[_REL_Y, env, agent]
            cos, sin = work[_COS, env, agent], work[_SIN, env, agent]
            first = _clip_acceleration(actions[env, agent, 0], limit)
            second = _clip_acceleration(actions[env, agent, 1], limit)
            if frenet_actions:
                radial, tangential = first, second
                world_x, world_y = _world_components(cos, sin, first, second)
            else:
                world_x, world_y = first, second
                radial, tangential = _frenet_components(cos, sin, first, second)
            if reward_code == 2:
                rewards[env, agent] = (radial - expert[env, agent, 0]) ** 2 + (tangential - expert[env, agent, 1]) ** 2
            else:
                holding_x = _holding_acceleration(old_target_acceleration[env, 0], omega, rel_x)
                holding_y = _holding_acceleration(old_target_acceleration[env, 1], omega, rel_y)
                rewards[env, agent] = _excess_effort(world_x, world_y, holding_x, holding_y)
            position, velocity = _zero_order_hold(positions[env, agent, 0], velocities[env, agent, 0], world_x, dt)
            positions[env, agent, 0] = position
            velocities[env, agent, 0] = velocity
            position, velocity = _zero_order_hold(positions[env, agent, 1], velocities[env, agent, 1], world_y, dt)
            positions[env, agent, 1] = position
            velocities[env, agent, 1] = velocity

    @numba.njit(cache=True)
    def _finish_env(
        env, reward_code, weights, errors, non_finite, rewards, out_of_bounds, steps, max_steps, terminated, truncated
    ):  # fmt: skip
        """Turn the step's effort term (or imitation error) into the reward of ``env``, floored
        at ``MIN_REWARD`` (all of it where the env is not finite); set its episode-end flags."""
        num_agents = rewards.shape[1]
        ended = non_finite[env]
        for agent in range(num_agents):
            ended = ended or out_of_bounds[env, agent]
        terminated[env] = ended
        truncated[env] = steps[env] >= max_steps and not ended
        if non_finite[env]:
            for agent in range(num_agents):
                rewards[env, agent] = MIN_REWARD
            return
        if reward_code == 2:
            for agent in range(num_agents):
                rewards[env, agent] = _floor_reward(-rewards[env, agent])
            return
        total = 0.0
        for agent in range(num_agents):
            reward = _local_reward(
                errors[0, env, agent], errors[1, env, agent], errors[2, env, agent], errors[3, env, agent],
                rewards[env, agent], weights[0], weights[1], weights[2], weights[3],
            )  # fmt: skip
            rewards[env, agent] = _floor_reward(reward)
            total += reward
        if reward_code == 1:
            mean = _floor_reward(total / num_agents)
            for agent in range(num_agents):
                rewards[env, agent] = mean

    def _make_loops(parallel: bool):
        loop_range = numba.prange if parallel else range

        def first_pass(
            with_step, positions, velocities, actions, frenet_actions, limit, dt, old_target_position,
            old_target_acceleration, omega, reward_code, expert, rewards, steps, target_position, target_velocity,
            work, non_finite, envs,
        ):  # fmt: skip
            for position in loop_range(envs.shape[0]):
                env = envs[position]
                if with_step:
                    _step_env(
                        env, positions, velocities, actions, frenet_actions, limit, dt, old_target_position,
                        old_target_acceleration, omega, reward_code, expert, rewards, steps, work,
                    )  # fmt: skip
                _geometry_env(env, positions, velocities, target_position, target_velocity, work, non_finite)

        def second_pass(
            with_finish, target_acceleration, radii, gaps, omega, with_heading, bound, gains, limit,
            with_expert, work, observations, errors, expert, out_of_bounds, non_finite, reward_code, weights,
            rewards, steps, max_steps, terminated, truncated, envs,
        ):  # fmt: skip
            for position in loop_range(envs.shape[0]):
                env = envs[position]
                _features_env(
                    env, target_acceleration, radii, gaps, omega, with_heading, bound, gains, limit,
                    with_expert, work, observations, errors, expert, out_of_bounds, non_finite,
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
        jit = numba.njit(cache=True, parallel=parallel)
        return jit(first_pass), jit(second_pass)

    _SERIAL = _make_loops(parallel=False)
    _PARALLEL = _make_loops(parallel=True)

    def _make_expert(parallel: bool):
        loop_range = numba.prange if parallel else range

        def expert_rows(observations, gains, out):
            for row in loop_range(observations.shape[0]):
                radial, tangential = _limit_cycle_components(
                    observations[row, _TARGET_DISTANCE], observations[row, _TARGET_VELOCITY],
                    observations[row, _TARGET_VELOCITY + 1], observations[row, _TARGET_ACCELERATION],
                    observations[row, _TARGET_ACCELERATION + 1], observations[row, _DESIRED_RADIUS],
                    observations[row, _DESIRED_GAP_NEXT], observations[row, _DESIRED_GAP_PREV],
                    observations[row, _DESIRED_RATE], observations[row, _GAP_NEXT], observations[row, _GAP_PREV],
                    observations[row, _GAP_RATE_NEXT], observations[row, _GAP_RATE_PREV],
                    gains[0], gains[1], gains[2], gains[3],
                )  # fmt: skip
                out[row, 0] = radial
                out[row, 1] = tangential

        expert_rows.__name__ = expert_rows.__qualname__ = f"expert_rows_{'parallel' if parallel else 'serial'}"
        return numba.njit(cache=True, parallel=parallel)(expert_rows)

    _EXPERT_SERIAL = _make_expert(parallel=False)
    _EXPERT_PARALLEL = _make_expert(parallel=True)


def compiled_expert_action(observations: np.ndarray, layout: ObservationLayout, gains: np.ndarray) -> Optional[np.ndarray]:
    """The paper's law on observations ``(..., obs_dim)`` by the compiled loop, as
    ``(..., 2)`` Frenet accelerations; ``None`` where that loop does not apply (numba
    missing or turned off, a layout it does not know, not a float array), so the caller
    runs the numpy path. ``gains`` is ``(lam1, lam2, mu, sigma)``."""
    if numba is None or os.environ.get(BACKEND_VARIABLE) == "numpy":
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


@functools.lru_cache(maxsize=16)
def _layout_is_kernel_layout(layout: ObservationLayout) -> bool:
    try:
        offsets, heading_offset = layout_offsets(layout)
    except ValueError:
        return False
    return offsets.tolist() == [_STARTS[name] for name in KERNEL_FIELDS] and heading_offset in (-1, _WORLD_HEADING)


class FusedKernels:
    """The compiled step and refresh of one simulator (its constants bound once).

    Args:
        simulator: the :class:`~formation_marl.simulator.FormationSimulator` it serves.
    """

    def __init__(self, simulator: FormationSimulator):
        if numba is None:
            raise ImportError(
                "backend='numba' needs numba: pip install 'formation-marl[fast]'"
            ) from _NUMBA_IMPORT_ERROR
        config = simulator.config
        offsets, heading_offset = layout_offsets(simulator.layout)
        expected = [_STARTS[name] for name in KERNEL_FIELDS]
        if offsets.tolist() != expected or heading_offset not in (-1, _WORLD_HEADING):
            raise ValueError(f"fused kernel: layout starts {offsets.tolist()} (heading {heading_offset}), expected {expected}")
        self.with_heading = heading_offset >= 0
        gains = simulator.expert_gains
        self.gains = np.array([gains.lam1, gains.lam2, gains.mu, gains.sigma])
        self.weights = np.array([config.radial_weight, config.gap_weight, config.rate_weight, config.effort_weight])
        self.reward_code = REWARD_CODES[config.reward]
        self.with_expert = config.reward == "imitation"
        self.frenet_actions = config.action_frame == "frenet"
        self.observation_size = simulator.layout.size
        self.work = padded_planes(WORK_COLUMNS, simulator.num_envs, simulator.num_agents, np.float64)
        parallel = simulator.num_envs >= 2 and simulator.num_envs * simulator.num_agents >= PARALLEL_MIN_AGENTS
        self.first_pass, self.second_pass = _PARALLEL if parallel else _SERIAL
        self.simulator = simulator
        self.all_envs = np.arange(simulator.num_envs)
        # Stand-in for the step-only actions of a refresh.
        self._no_actions = np.zeros((1, 1, 2), dtype=simulator.dtype)

    def _run(
        self,
        actions: Optional[np.ndarray],
        new_target_state: Tuple[np.ndarray, np.ndarray, np.ndarray],
        envs: Optional[np.ndarray] = None,
        in_place: bool = False,
    ) -> Tuple[np.ndarray, ...]:
        simulator = self.simulator
        config = simulator.config
        with_step = actions is not None
        shape = (simulator.num_envs, simulator.num_agents)
        # New arrays every call (see the simulator's module doc); errors and rewards share one
        # block and the flags another, to keep allocations few at small B.
        values = padded_planes(6, simulator.num_envs, simulator.num_agents, simulator.dtype)
        errors, rewards = values[:5], values[5]
        non_finite, terminated, truncated = np.empty((3, simulator.num_envs), dtype=bool)
        if envs is None:
            envs = self.all_envs
            observations = np.empty(shape + (self.observation_size,), dtype=simulator.dtype)
            out_of_bounds = np.empty(shape, dtype=bool)
        else:
            # A refresh of some environments (a reset): the others keep their current outputs.
            observations = simulator.observations if in_place else simulator.observations.copy()
            current_errors = simulator._errors
            for row, name in enumerate(ERROR_NAMES):
                errors[row] = current_errors[name]
            current_bounds, current_non_finite = simulator._bounds
            out_of_bounds = current_bounds.copy()
            non_finite[:] = current_non_finite
        old_position, _, old_acceleration = simulator.target_state
        position, velocity, acceleration = new_target_state
        work = self.work
        self.first_pass(
            with_step, simulator.positions, simulator.velocities, actions if with_step else self._no_actions,
            self.frenet_actions, config.max_acceleration, config.dt, old_position, old_acceleration,
            simulator.omega, self.reward_code, simulator.expert_cache, rewards, simulator.steps, position, velocity,
            work, non_finite, envs,
        )  # fmt: skip
        # numpy's arctan2 is vectorised (SIMD), several times faster than the scalar libm
        # call a compiled loop makes, and it is the very function the numpy path uses.
        np.arctan2(work[_REL_Y], work[_REL_X], out=work[_ANGLE])
        self.second_pass(
            with_step, acceleration, simulator.radii, simulator.gaps, simulator.omega, self.with_heading,
            config.bound, self.gains, config.max_acceleration, self.with_expert, work,
            observations, errors, simulator.expert_cache, out_of_bounds, non_finite, self.reward_code, self.weights,
            rewards, simulator.steps, config.max_steps, terminated, truncated, envs,
        )  # fmt: skip
        return observations, errors, out_of_bounds, non_finite, rewards, terminated, truncated

    def refresh(
        self, env_mask: Optional[np.ndarray] = None, in_place: bool = False
    ) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Observations ``(B, N, obs_dim)``, errors ``(5, B, N)``, out_of_bounds ``(B, N)`` and
        non_finite ``(B,)`` of the simulator's current state (new arrays); fills its expert
        cache. With ``env_mask`` ``(B,)``, only those environments are recomputed; the other
        rows are copies of the simulator's current outputs (``in_place``: its observation array
        itself is written)."""
        # Before the first refresh there are no current outputs to keep.
        if env_mask is None or env_mask.all() or not self.simulator._errors:
            return self._run(None, self.simulator.target_state)[:4]
        return self._run(None, self.simulator.target_state, np.flatnonzero(env_mask), in_place)[:4]

    def step(
        self, actions: np.ndarray, new_target_state: Tuple[np.ndarray, np.ndarray, np.ndarray]
    ) -> Tuple[np.ndarray, ...]:
        """Count the step and advance the simulator's state in place by one period with
        validated ``actions`` ``(B, N, 2)``. Returns observations, errors, out_of_bounds,
        non_finite (as :meth:`refresh`, of the new state), rewards ``(B, N)``, terminated and
        truncated ``(B,)``."""
        return self._run(actions, new_target_state)
