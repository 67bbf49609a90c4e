"""The batched simulator: the one physics path for every adapter.

``B`` independent environments of ``N`` double-integrator agents each. State arrays are
world frame: ``positions``, ``velocities`` of shape ``(B, N, 2)``; ``steps`` ``(B,)``.

Time stepping (zero-order hold): the action ``u`` is converted to the world frame at the
sampling instant and held for the control period ``dt``; the double integrator is then
integrated exactly, ``p += v dt + u dt²/2``, ``v += u dt``. The target follows its
trajectory exactly: ``time = steps * dt``.

Auto-reset rule (``autoreset=True``, the default for :func:`formation_marl.batched_env`):
an environment whose episode ends in a ``step`` is reset in that same call; the returned
observation row is the first of the new episode, the last observation of the finished one
is in ``infos["final_observation"]`` (rows valid where ``terminated | truncated``), and
rewards, flags and error infos describe the finished step.
"""

from __future__ import annotations

import warnings
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from formation_marl.config import EnvConfig
from formation_marl.controller import ExpertGains, expert_action
from formation_marl.geometry import Geometry, compute_geometry, from_frenet, to_frenet, wrap_gap
from formation_marl.observation import ObservationLayout, build_observations

__all__ = ["FormationSimulator", "label_by_paper_rule"]

Infos = Dict[str, Any]


def label_by_paper_rule(
    relative_positions: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """The paper's labelling: an index array ``(B, N)`` ordering agents counter-clockwise by
    angle in ``[0, 2π)`` about the target, ties by distance, remaining ties at random."""
    angle = wrap_gap(np.arctan2(relative_positions[..., 1], relative_positions[..., 0]))
    distance = np.hypot(relative_positions[..., 0], relative_positions[..., 1])
    tie_break = rng.random(angle.shape)
    return np.lexsort((tie_break, distance, angle), axis=-1)


class FormationSimulator:
    """``B`` batched formation environments.

    Args:
        num_envs: ``B``, at least 1.
        config: an :class:`EnvConfig`.
        autoreset: reset finished environments inside :meth:`step` (see module doc).
    """

    def __init__(self, num_envs: int, config: EnvConfig, autoreset: bool = True):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.config = config
        self.num_envs = int(num_envs)
        self.num_agents = config.num_agents
        self.autoreset = autoreset
        self.dtype = np.dtype(config.dtype)
        self.layout = ObservationLayout.for_action_frame(config.action_frame)
        self.expert_gains = ExpertGains()
        spec = config.spec
        self.radii = spec.R.astype(self.dtype)
        self.gaps = spec.d.astype(self.dtype)
        self.previous_gaps = np.roll(self.gaps, 1)
        self.omega = spec.omega
        shape = (self.num_envs, self.num_agents, 2)
        self.positions = np.zeros(shape, dtype=self.dtype)
        self.velocities = np.zeros(shape, dtype=self.dtype)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.rng = np.random.default_rng()
        self.observations = np.zeros((self.num_envs, self.num_agents, self.layout.size), dtype=self.dtype)
        self.geometry: Optional[Geometry] = None
        self.target_state: Tuple[np.ndarray, np.ndarray, np.ndarray] = (
            np.zeros((self.num_envs, 2)),
        ) * 3
        self._has_reset = False

    # ------------------------------------------------------------------ state
    @property
    def time(self) -> np.ndarray:
        """Simulated time of each environment, ``steps * dt``, shape ``(B,)``."""
        return self.steps * self.config.dt

    def _target_at(self, times: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        position, velocity, acceleration = self.config.target_trajectory.evaluate(times)
        return (
            np.asarray(position, dtype=self.dtype),
            np.asarray(velocity, dtype=self.dtype),
            np.asarray(acceleration, dtype=self.dtype),
        )

    def _refresh(self) -> None:
        """Geometry and observations of the current state, computed once per step."""
        self.target_state = self._target_at(self.time)
        target_position, target_velocity, target_acceleration = self.target_state
        self.geometry = compute_geometry(self.positions, self.velocities, target_position, target_velocity)
        build_observations(
            self.layout, self.geometry, target_acceleration, self.radii, self.gaps, self.omega, self.observations
        )

    # ------------------------------------------------------------------ reset
    def reset(
        self, seed: Optional[int] = None, options: Optional[Mapping[str, Any]] = None
    ) -> Tuple[np.ndarray, Infos]:
        """Reset every environment.

        Args:
            seed: reseeds the simulator's generator (``None`` keeps the current stream).
            options: ``{"positions": ..., "velocities": ...}`` world-frame starts of shape
                ``(N, 2)`` (all envs) or ``(B, N, 2)``, used in the order given; velocities
                default to zero. Without positions, a random start labelled by the paper's rule.

        Returns:
            observations ``(B, N, obs_dim)`` (a copy) and infos (error components).
        """
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
                raise TypeError(f"seed must be an integer or None, got {seed!r}")
            self.rng = np.random.default_rng(int(seed))
        self.reset_envs(np.ones(self.num_envs, dtype=bool), options)
        self._has_reset = True
        return self.observations.copy(), self._error_infos()

    def reset_envs(self, env_mask: np.ndarray, options: Optional[Mapping[str, Any]] = None) -> None:
        """Reset the environments where ``env_mask`` (B,) is true; the others are untouched."""
        env_mask = np.asarray(env_mask, dtype=bool)
        if env_mask.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape ({self.num_envs},), got {env_mask.shape}")
        count = int(env_mask.sum())
        if count == 0:
            return
        options = dict(options or {})
        unknown = sorted(set(options) - {"positions", "velocities"})
        if unknown:
            # A warning, not an error: PettingZoo's own API checks pass {"options": 1}.
            warnings.warn(f"reset options: ignoring unknown key(s) {unknown}; known: ['positions', 'velocities']", stacklevel=3)
        start_times = np.zeros(count)
        target_position, target_velocity, _ = self._target_at(start_times)
        if "positions" in options:
            positions = self._explicit_start("positions", options["positions"], count)
            relative = positions - target_position[:, None, :]
            on_target = np.hypot(relative[..., 0], relative[..., 1]) == 0.0
            if on_target.any():
                env, agent = (int(i) for i in np.argwhere(on_target)[0])
                raise ValueError(
                    f"reset options['positions']: agent {agent} (env {env}) starts on the target at "
                    f"{positions[env, agent].tolist()}"
                )
            if "velocities" in options:
                velocities = self._explicit_start("velocities", options["velocities"], count)
            else:
                velocities = np.zeros_like(positions)
        elif "velocities" in options:
            raise ValueError("reset options['velocities'] needs options['positions'] as well")
        else:
            positions, velocities = self._random_start(count, target_position, target_velocity)
        self.positions[env_mask] = positions
        self.velocities[env_mask] = velocities
        self.steps[env_mask] = 0
        self._refresh()

    def _explicit_start(self, name: str, value: Any, count: int) -> np.ndarray:
        try:
            array = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"reset options[{name!r}] must be a numeric array, got {value!r}") from None
        agents_shape = (self.num_agents, 2)
        if array.shape == agents_shape:
            array = np.broadcast_to(array, (count,) + agents_shape)
        elif array.shape != (count,) + agents_shape:
            raise ValueError(
                f"reset options[{name!r}] must have shape {agents_shape} or {(count,) + agents_shape}, "
                f"got {array.shape}"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(f"reset options[{name!r}] must be finite, got {array.tolist()}")
        return array.astype(self.dtype)

    def _random_start(
        self, count: int, target_position: np.ndarray, target_velocity: np.ndarray
    ) -> Tuple[np.ndarray, np.ndarray]:
        low, high = self.config.spawn_radius
        shape = (count, self.num_agents)
        radius = np.sqrt(self.rng.uniform(low * low, high * high, size=shape))
        angle = self.rng.uniform(0.0, 2.0 * np.pi, size=shape)
        relative = radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
        speed = self.config.initial_speed
        relative_velocity = self.rng.uniform(-speed, speed, size=shape + (2,))
        order = label_by_paper_rule(relative, self.rng)
        relative = np.take_along_axis(relative, order[..., None], axis=1)
        relative_velocity = np.take_along_axis(relative_velocity, order[..., None], axis=1)
        positions = relative + target_position[:, None, :]
        velocities = relative_velocity + target_velocity[:, None, :]
        return positions.astype(self.dtype), velocities.astype(self.dtype)

    # ------------------------------------------------------------------ step
    def clip_actions(self, actions: np.ndarray) -> np.ndarray:
        """Component-wise clip to ``[-max_acceleration, max_acceleration]`` (documented)."""
        limit = self.config.max_acceleration
        return np.clip(actions, -limit, limit)

    def validate_actions(self, actions: Any) -> np.ndarray:
        """Actions as a ``(B, N, 2)`` array; ``ValueError`` naming the agent when not finite."""
        expected = (self.num_envs, self.num_agents, 2)
        try:
            array = np.asarray(actions, dtype=self.dtype)
        except (TypeError, ValueError):
            raise ValueError(f"actions must be a numeric array of shape {expected}, got {actions!r}") from None
        if array.shape != expected:
            raise ValueError(f"actions must have shape {expected}, got {array.shape}")
        finite = np.isfinite(array).all(axis=-1)
        if not finite.all():
            env, agent = (int(i) for i in np.argwhere(~finite)[0])
            raise ValueError(
                f"action for agent_{agent} (env {env}) must be finite, got {array[env, agent].tolist()}"
            )
        return array

    def expert_actions(self) -> np.ndarray:
        """The paper's law at the current observations, in the action frame, ``(B, N, 2)``."""
        frenet = expert_action(self.observations, self.layout, self.expert_gains)
        if self.config.action_frame == "world":
            return from_frenet(frenet, self.geometry.heading)
        return frenet

    def step(self, actions: Any) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Infos]:
        """Advance every environment one control period.

        Args:
            actions: accelerations ``(B, N, 2)`` in the configured action frame; clipped
                component-wise to ``±max_acceleration``.

        Returns:
            observations ``(B, N, obs_dim)``, rewards ``(B, N)``, terminated ``(B,)``,
            truncated ``(B,)``, infos (arrays ``(B, N)`` of error components, see
            :meth:`_error_infos`, plus ``out_of_bounds`` ``(B, N)``, ``non_finite`` ``(B,)``
            and, when an episode ended and ``autoreset``, ``final_observation``).
        """
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        applied = self.clip_actions(self.validate_actions(actions))
        geometry = self.geometry
        _, _, target_acceleration = self.target_state
        if self.config.action_frame == "frenet":
            frenet_actions = applied
            world_actions = from_frenet(applied, geometry.heading)
        else:
            world_actions = applied
            frenet_actions = to_frenet(applied, geometry.heading)
        if self.config.reward == "imitation":
            expert = self.clip_actions(expert_action(self.observations, self.layout, self.expert_gains))
            imitation_error = np.sum((frenet_actions - expert) ** 2, axis=-1)
        # Effort is measured against the acceleration that holds the desired formation
        # (target acceleration plus centripetal Ω²ρ), so it vanishes at the formation.
        holding = target_acceleration[:, None, :] - self.omega**2 * geometry.relative_position
        excess_effort = np.sum((world_actions - holding) ** 2, axis=-1)

        dt = self.config.dt
        self.positions += self.velocities * dt + world_actions * (0.5 * dt * dt)
        self.velocities += world_actions * dt
        self.steps += 1
        self._refresh()

        infos = self._error_infos()
        if self.config.reward == "imitation":
            rewards = -imitation_error
        else:
            config = self.config
            rewards = -(
                config.radial_weight * infos["radial_error"] ** 2
                + config.gap_weight * 0.5 * (infos["gap_error"] ** 2 + infos["prev_gap_error"] ** 2)
                + config.rate_weight * infos["rate_error"] ** 2
                + config.effort_weight * excess_effort
            )
            if config.reward == "team":
                rewards = np.broadcast_to(rewards.mean(axis=1, keepdims=True), rewards.shape).copy()

        out_of_bounds = self.geometry.distance > self.config.bound
        non_finite = ~(np.isfinite(self.positions).all(axis=(1, 2)) & np.isfinite(self.velocities).all(axis=(1, 2)))
        terminated = out_of_bounds.any(axis=1) | non_finite
        truncated = (self.steps >= self.config.max_steps) & ~terminated
        infos["out_of_bounds"] = out_of_bounds
        infos["non_finite"] = non_finite
        observations = self.observations.copy()
        done = terminated | truncated
        if self.autoreset and done.any():
            infos["final_observation"] = observations.copy()
            self.reset_envs(done)
            observations[done] = self.observations[done]
        return observations, rewards, terminated, truncated, infos

    def _error_infos(self) -> Infos:
        """Per-agent formation errors ``(B, N)``: ``radial_error = ρ - R``,
        ``gap_error = α̂_i - d_i``, ``prev_gap_error = α̂_{i-} - d_{i-}``,
        ``rate_error = dα/dt - Ω``, ``speed_error = |v̄| - |R Ω|``."""
        geometry = self.geometry
        relative_speed = np.hypot(geometry.relative_velocity[..., 0], geometry.relative_velocity[..., 1])
        return {
            "radial_error": geometry.distance - self.radii,
            "gap_error": geometry.gap_next - self.gaps,
            "prev_gap_error": geometry.gap_prev - self.previous_gaps,
            "rate_error": geometry.angular_rate - self.omega,
            "speed_error": relative_speed - np.abs(self.radii * self.omega),
        }

    # ------------------------------------------------------------------ state for critics
    @property
    def state_size(self) -> int:
        return 6 * self.num_agents + 3

    def global_state(self) -> np.ndarray:
        """Centralised state ``(B, 6N + 3)``: ``p̄`` (N·2), ``v̄`` (N·2), ``a0`` (2), ``R`` (N),
        ``d`` (N), ``Ω`` (1); world-frame vectors relative to the target."""
        geometry = self.geometry
        count = self.num_envs
        return np.concatenate(
            [
                geometry.relative_position.reshape(count, -1),
                geometry.relative_velocity.reshape(count, -1),
                self.target_state[2],
                np.broadcast_to(self.radii, (count, self.num_agents)),
                np.broadcast_to(self.gaps, (count, self.num_agents)),
                np.full((count, 1), self.omega),
            ],
            axis=1,
        ).astype(self.dtype)
