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
is in ``infos["final_observation"]`` (rows valid where ``terminated | truncated``, zeros elsewhere), and
rewards, flags and error infos describe the finished step.

Arrays returned by :meth:`FormationSimulator.step` are new each call and not copied:
the returned observations are ``simulator.observations`` until the next step or reset
(the simulator never reads them back; the imitation reward uses its own expert cache).

Two backends run the same formulas (:mod:`formation_marl.formulas`): ``"numba"``, one
fused compiled kernel per step (:mod:`formation_marl.fused`), and ``"numpy"``, the array
fallback. ``backend="auto"`` (the default) takes numba when it imports, unless the
environment variable ``FORMATION_MARL_BACKEND=numpy`` forces the fallback
(:func:`formation_marl.backend.resolve_backend`); ``simulator.backend`` says which runs.

Start sampling and labelling are in :mod:`formation_marl.starts`, input checks in
:mod:`formation_marl.validation`.
"""

from __future__ import annotations

import warnings
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from formation_marl.backend import BACKEND_VARIABLE, resolve_backend
from formation_marl.config import EnvConfig
from formation_marl.controller import ExpertGains, expert_action
from formation_marl.failures import RingLinks, failure_steps, linked_geometry, ring_links
from formation_marl.formulas import (
    ERROR_NAMES,
    MIN_REWARD,
    clip_acceleration,
    error_components,
    excess_effort,
    floor_reward,
    holding_acceleration,
    imitation_error,
    local_reward,
    zero_order_hold,
)
from formation_marl.fused import FusedKernels, KernelOutputs
from formation_marl.geometry import (
    Geometry,
    compute_geometry,
    frenet_components,
    from_frenet,
    vector_norm,
    world_components,
)
from formation_marl.observation import ObservationLayout, build_measured_observations, build_observations
from formation_marl.perturbations import MeasurementDraws, Perturbations
from formation_marl.planes import lazy_zeros
from formation_marl.reward_shaping import transformed_reward, with_frozen_termination
from formation_marl.starts import label_by_paper_rule, random_relative_start
from formation_marl.targets import StaticTarget
from formation_marl.validation import as_real_array, is_integer

# Reset options that client test suites pass only to check that reset() takes options
# (PettingZoo's api_test and parallel_api_test pass {"options": 1}): ignored without a warning.
CLIENT_PLACEHOLDER_OPTIONS = frozenset({"options"})

__all__ = [
    "FormationSimulator",
    "ERROR_NAMES",
    "MIN_REWARD",
    # Defined in formation_marl.backend, .formulas and .starts; importable from here too.
    "BACKEND_VARIABLE",
    "resolve_backend",
    "label_by_paper_rule",
    "random_relative_start",
    "zero_order_hold",
    "holding_acceleration",
    "excess_effort",
    "local_reward",
    "clip_acceleration",
    "floor_reward",
]

Infos = Dict[str, Any]


class FormationSimulator:
    """``B`` batched formation environments.

    Args:
        num_envs: ``B``, at least 1.
        config: an :class:`EnvConfig`.
        autoreset: reset finished environments inside :meth:`step` (see module doc).

    Attributes:
        backend: ``"numba"`` or ``"numpy"``, the path that runs (see module doc).
        observations: the current observations ``(B, N, obs_dim)``.
        expert_cache: with ``reward="imitation"``, the clipped expert action ``(B, N, 2)``
            (Frenet frame) at the current state, used by the next step's reward.
    """

    def __init__(self, num_envs: int, config: EnvConfig, autoreset: bool = True):
        if not is_integer(num_envs) or num_envs < 1:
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
        limits = config.acceleration_limits
        # One number clips exactly as before; per-agent limits broadcast over (B, N, 2).
        self._clip_limit = config.max_acceleration if np.all(limits == limits[0]) else limits[:, None]
        shape = (self.num_envs, self.num_agents, 2)
        self.positions = np.zeros(shape, dtype=self.dtype)
        self.velocities = np.zeros(shape, dtype=self.dtype)
        self.steps = np.zeros(self.num_envs, dtype=np.int64)
        self.rng = np.random.default_rng()
        self.observations = np.zeros((self.num_envs, self.num_agents, self.layout.size), dtype=self.dtype)
        self.expert_cache = np.zeros(shape, dtype=self.dtype)
        self._geometry: Optional[Geometry] = None
        self._errors: Infos = {}
        self._bounds: Tuple[np.ndarray, np.ndarray] = (
            np.zeros((self.num_envs, self.num_agents), dtype=bool),
            np.zeros(self.num_envs, dtype=bool),
        )
        self.target_state: Tuple[np.ndarray, np.ndarray, np.ndarray] = (
            np.zeros((self.num_envs, 2)),
        ) * 3
        self._static_target: Optional[Tuple[np.ndarray, np.ndarray, np.ndarray]] = None
        self.backend = resolve_backend(config.backend)
        # Failing agents: the running agents' ring (formation_marl.failures). The kernel's
        # ring is the fixed one, so a task with failures runs the numpy path on any backend.
        self.failure_steps = failure_steps(config.agent_failures, config.dt)
        self.links: Optional[RingLinks] = None
        if self.failure_steps:
            self.backend = "numpy"
            self.links = ring_links(np.ones((self.num_envs, self.num_agents), dtype=bool), self.gaps)
        self._newly_failed = np.zeros((self.num_envs, self.num_agents), dtype=bool)
        self._kernels: Optional[FusedKernels] = None
        if self.backend == "numba":
            gains = self.expert_gains
            self._kernels = FusedKernels(
                config, self.num_envs, self.layout, (gains.lam1, gains.lam2, gains.mu, gains.sigma), self.radii, self.gaps
            )
        self.perturbations: Optional[Perturbations] = None
        if config.perturbed:
            self.perturbations = Perturbations(config, self.num_envs, self.layout.size, self.dtype)
        self._has_reset = False

    # ------------------------------------------------------------------ state
    @property
    def time(self) -> np.ndarray:
        """Simulated time of each environment, ``steps * dt``, shape ``(B,)``."""
        return self.steps * self.config.dt

    @property
    def geometry(self) -> Geometry:
        """Geometry of the current state (computed on first use after a change on the numba path)."""
        if self._geometry is None:
            target_position, target_velocity, _ = self.target_state
            self._geometry = compute_geometry(self.positions, self.velocities, target_position, target_velocity)
            if self.links is not None:
                self._geometry = linked_geometry(self._geometry, self.links)
        return self._geometry

    def get_state(self) -> Dict[str, Any]:
        """Everything that the next steps depend on, as plain arrays (copies): ``positions``,
        ``velocities`` ``(B, N, 2)``, ``steps`` ``(B,)``, the generator's ``rng`` state, and the
        current ``observations``, ``expert_cache``, ``errors`` and ``bounds``, so that a
        simulator given it by :meth:`set_state` continues bit for bit (a training run's resume)."""
        return {
            "positions": self.positions.copy(),
            "velocities": self.velocities.copy(),
            "steps": self.steps.copy(),
            "rng": self.rng.bit_generator.state,
            "observations": np.array(self.observations),
            "expert_cache": self.expert_cache.copy(),
            "errors": {name: np.array(value) for name, value in self._errors.items()},
            "bounds": tuple(np.array(value) for value in self._bounds),
            "has_reset": self._has_reset,
            "perturbations": None if self.perturbations is None else self.perturbations.get_state(),
            "active": None if self.links is None else self.links.active.copy(),
        }

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Continue from a :meth:`get_state` of a simulator of the same configuration."""
        shape = self.positions.shape
        for name in ("positions", "velocities"):
            if np.shape(state[name]) != shape:
                raise ValueError(f"state {name} must have shape {shape}, got {np.shape(state[name])}")
        self.positions = np.array(state["positions"], dtype=self.dtype)
        self.velocities = np.array(state["velocities"], dtype=self.dtype)
        self.steps = np.array(state["steps"], dtype=np.int64)
        if self.links is not None:
            self.links = ring_links(np.array(state["active"], dtype=bool), self.gaps)
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state["rng"]
        # Rebuilds what the backend keeps between steps (the fused kernel's work planes);
        # the outputs are then those the saved simulator had.
        self._refresh()
        self.observations = np.array(state["observations"], dtype=self.dtype)
        self.expert_cache = np.array(state["expert_cache"], dtype=self.dtype)
        self._errors = {name: np.array(value) for name, value in state["errors"].items()}
        self._bounds = tuple(np.array(value) for value in state["bounds"])
        self._has_reset = bool(state["has_reset"])
        if self.perturbations is not None:
            self.perturbations.set_state(state["perturbations"])

    def _target_at(self, times: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        trajectory = self.config.target_trajectory
        static = isinstance(trajectory, StaticTarget)
        if static and self._static_target is not None and self._static_target[0].shape[0] == len(times):
            # A static target's state does not depend on time: evaluate it once (read-only arrays).
            return self._static_target
        position, velocity, acceleration = trajectory.evaluate(times)
        state = (
            np.asarray(position, dtype=self.dtype),
            np.asarray(velocity, dtype=self.dtype),
            np.asarray(acceleration, dtype=self.dtype),
        )
        if static and len(times) == self.num_envs:
            for array in state:
                array.setflags(write=False)
            self._static_target = state
        return state

    def _refresh(
        self, env_mask: Optional[np.ndarray] = None, in_place: bool = False, noise: Optional[MeasurementDraws] = None
    ) -> None:
        """Geometry, observations, errors and bounds of the current state, once per change
        (new arrays). ``env_mask`` ``(B,)`` says which environments changed: the fused kernel
        recomputes only those, the numpy path all of them. ``noise``: the measurement draws
        of :meth:`~formation_marl.perturbations.Perturbations.measurement_noise`, which each
        backend computes from their key and scales by ``observation_noise`` alike."""
        self.target_state = self._target_at(self.time)
        if self._kernels is not None:
            # Before the first refresh there are no current outputs to keep.
            current = None
            if self._errors:
                errors = tuple(self._errors[name] for name in ERROR_NAMES)
                current = (self.observations, errors, *self._bounds)
            outputs = self._kernels.refresh(
                self.positions, self.velocities, self.steps, self.expert_cache, self.target_state, env_mask, current,
                in_place, noise,
            )  # fmt: skip
            self._store(outputs)
            return
        self._geometry = None
        geometry = self.geometry
        observations = np.empty((self.num_envs, self.num_agents, self.layout.size), dtype=self.dtype)
        parts = (self.target_state[2], self.radii, self.gaps, self.omega, observations, self.links)
        if noise is None:
            build_observations(self.layout, geometry, *parts)
        else:
            build_measured_observations(self.layout, geometry, self.perturbations.scaled_noise(noise), *parts)
        same_shape = self.observations.shape == observations.shape
        if self.perturbations is not None and env_mask is not None and same_shape:
            # Fresh noise (or a delayed view) must not replace the rows of the other envs.
            observations[~env_mask] = self.observations[~env_mask]
        if self.links is not None and same_shape:
            # A failed agent observes nothing new: its row stays the last it had.
            observations[~self.links.active] = self.observations[~self.links.active]
        self.observations = observations
        self._errors = self._errors_of(geometry)
        out_of_bounds = geometry.distance > self.config.bound
        if self.links is not None:
            out_of_bounds &= self.links.active
        non_finite = ~(np.isfinite(self.positions).all(axis=(1, 2)) & np.isfinite(self.velocities).all(axis=(1, 2)))
        self._bounds = (out_of_bounds, non_finite)
        if self.config.reward == "imitation":
            self.expert_cache = self.clip_actions(expert_action(observations, self.layout, self.expert_gains))

    def _store(self, outputs: KernelOutputs) -> None:
        self.observations = outputs.observations
        self._errors = dict(zip(ERROR_NAMES, outputs.errors))
        self._bounds = (outputs.out_of_bounds, outputs.non_finite)
        self._geometry = None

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
            observations ``(B, N, obs_dim)`` (a copy) and infos: the error components of
            :meth:`_error_infos`, ``out_of_bounds`` ``(B, N)`` and ``non_finite`` ``(B,)``, the
            keys :meth:`step` returns too.
        """
        if seed is not None:
            if not is_integer(seed):
                raise TypeError(f"seed must be an integer or None, got {seed!r}")
            if seed < 0:
                raise ValueError(f"seed must be >= 0, got {seed!r}")
            self.rng = np.random.default_rng(int(seed))
        self.reset_envs(np.ones(self.num_envs, dtype=bool), options)
        self._has_reset = True
        infos = self._error_infos()
        infos["out_of_bounds"], infos["non_finite"] = self._bounds
        return self.observations, infos

    def reset_envs(self, env_mask: np.ndarray, options: Optional[Mapping[str, Any]] = None) -> None:
        """Reset the environments where ``env_mask`` (B,) is true; the others are untouched."""
        self._reset_envs(env_mask, options, in_place=False)

    def _reset_envs(self, env_mask: np.ndarray, options: Optional[Mapping[str, Any]], in_place: bool) -> None:
        """:meth:`reset_envs`; ``in_place`` lets the fused kernel write the new episodes' rows
        into the current observation array (the auto-reset of :meth:`step`, whose array is
        not yet returned) instead of a copy."""
        env_mask = np.asarray(env_mask, dtype=bool)
        if env_mask.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape ({self.num_envs},), got {env_mask.shape}")
        count = int(env_mask.sum())
        if count == 0:
            return
        if options is not None and not isinstance(options, Mapping):
            raise TypeError(f"reset options must be a dict or None, got {options!r}")
        options = dict(options or {})
        unknown = sorted(set(options) - {"positions", "velocities"} - CLIENT_PLACEHOLDER_OPTIONS)
        if unknown:
            # A warning, not an error: other envs ignore options they do not know.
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
        if self.links is not None:
            active = self.links.active.copy()
            active[env_mask] = True
            self.links = ring_links(active, self.gaps)
        perturbations = self.perturbations
        if perturbations is None:
            self._refresh(env_mask, in_place)
        else:
            self._refresh(env_mask, in_place, perturbations.measurement_noise(self.rng))
            perturbations.reset(env_mask, self.observations, self.rng)
        if "positions" in options:
            too_large = self._non_finite_outputs() & env_mask
            if too_large.any():
                env = int(np.flatnonzero(too_large)[0])
                raise ValueError(
                    f"reset options['positions'] / ['velocities']: the start of env {env} is too large to "
                    "represent: its observations or errors overflow (not finite)"
                )

    def _explicit_start(self, name: str, value: Any, count: int) -> np.ndarray:
        array = np.array(as_real_array(value, f"reset options[{name!r}]"))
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
        relative, relative_velocity = random_relative_start(
            self.rng, count, self.num_agents, self.config.spawn_radius, self.config.initial_speed
        )
        positions = relative + target_position[:, None, :]
        velocities = relative_velocity + target_velocity[:, None, :]
        return positions.astype(self.dtype), velocities.astype(self.dtype)

    # ------------------------------------------------------------------ step
    def clip_actions(self, actions: np.ndarray) -> np.ndarray:
        """Component-wise clip of ``(..., N, 2)`` to each agent's ``[-max_acceleration,
        max_acceleration]`` (documented)."""
        return clip_acceleration(actions, self._clip_limit)

    def validate_actions(self, actions: Any) -> np.ndarray:
        """Actions as a ``(B, N, 2)`` array; ``ValueError`` naming the agent when not finite."""
        expected = (self.num_envs, self.num_agents, 2)
        array = as_real_array(actions, "actions", self.dtype, f"a numeric array of shape {expected}")
        if array.shape != expected:
            raise ValueError(f"actions must have shape {expected}, got {array.shape}")
        # One reduction on the common path; the agent is located only when something is wrong.
        if not np.isfinite(array).all():
            finite = np.isfinite(array).all(axis=-1)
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
            and, when an episode ended and ``autoreset``, ``final_observation``). The
            arrays are new each step (not copies: see the module doc).
        """
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        return self.step_validated(self.validate_actions(actions))

    def step_validated(self, actions: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Infos]:
        """:meth:`step` with actions that the caller has validated as :meth:`validate_actions`
        does (shape ``(B, N, 2)``, finite, this dtype): for adapters that check their own
        input format and name the agent in their errors."""
        # Both backends build new arrays each step, so these stay the last finite outputs.
        previous_observations, previous_errors = self.observations, self._errors
        perturbations, disturbance, noise = self.perturbations, None, None
        if perturbations is not None:
            # One order of draws for both backends: actuator, disturbance, measurements.
            actions = perturbations.noisy_actions(actions, self.rng)
            disturbance = perturbations.step_disturbance(self.rng)
            noise = perturbations.measurement_noise(self.rng)
        if self._kernels is not None:
            # The fused kernel also counts the step, checks its outputs, floors and transforms
            # its rewards and sets the episode-end flags as it writes them.
            new_target_state = self._static_target or self._target_at((self.steps + 1) * self.config.dt)
            outputs = self._kernels.step(
                self.positions, self.velocities, self.steps, self.expert_cache, actions, self.target_state,
                new_target_state, disturbance, noise,
            )  # fmt: skip
            self.target_state = new_target_state
            self._store(outputs)
            out_of_bounds, non_finite = outputs.out_of_bounds, outputs.non_finite
            rewards, terminated, truncated = outputs.rewards, outputs.terminated, outputs.truncated
        else:
            rewards = self._numpy_step(actions, disturbance, noise)
            out_of_bounds, non_finite = self._bounds
            non_finite = non_finite | self._non_finite_outputs()
            rewards = floor_reward(np.where(non_finite[:, None], MIN_REWARD, rewards))
            if self.config.reward_transform != "none":
                rewards = transformed_reward(rewards, self.config.reward_transform, self.config.reward_log_floor).astype(
                    rewards.dtype, copy=False
                )
            terminated = out_of_bounds.any(axis=1) | non_finite
            truncated = (self.steps >= self.config.max_steps) & ~terminated
        if self.config.termination_reward == "frozen":
            rewards = with_frozen_termination(rewards, terminated, self.config.max_steps - self.steps)
        if non_finite.any():
            self._keep_last_finite(non_finite, previous_observations, previous_errors)
        if perturbations is not None and perturbations.delay:
            self.observations = perturbations.delayed(self.observations)
            if self.config.reward == "imitation":
                # The expert to imitate acts on what the agent sees.
                self.expert_cache = self.clip_actions(expert_action(self.observations, self.layout, self.expert_gains))
        infos = self._error_infos()
        infos["out_of_bounds"] = out_of_bounds
        infos["non_finite"] = non_finite
        if self.links is not None:
            infos["failed"] = self._newly_failed
            infos["active"] = self.links.active.copy()
        observations = self.observations
        done = terminated | truncated
        if self.autoreset and done.any():
            # Only the finished rows are copied (the contract: rows valid where done; the
            # others are zeros); the reset then writes the new episodes' rows.
            final_observation = lazy_zeros(observations.shape, observations.dtype)
            final_observation[done] = observations[done]
            infos["final_observation"] = final_observation
            self._reset_envs(done, None, in_place=True)
            observations = self.observations
        return observations, rewards, terminated, truncated, infos

    def _numpy_step(
        self, actions: np.ndarray, disturbance: Optional[np.ndarray] = None, noise: Optional[MeasurementDraws] = None
    ) -> np.ndarray:
        """The numpy path of :meth:`step`: integrate (with the unobserved ``disturbance``
        ``(B, N, 2)``), refresh (with the measurement ``noise``), and return rewards ``(B, N)``."""
        applied = self.clip_actions(actions)
        links = self.links
        if links is not None:
            # A failed agent executes nothing (it vanishes, or drifts on as an obstacle).
            applied = np.where(links.active[..., None], applied, 0.0)
        geometry = self.geometry
        cos, sin = geometry.heading[..., 0], geometry.heading[..., 1]
        first, second = applied[..., 0], applied[..., 1]
        if self.config.action_frame == "frenet":
            radial, tangential = first, second
            world_x, world_y = world_components(cos, sin, first, second)
        else:
            world_x, world_y = first, second
            radial, tangential = frenet_components(cos, sin, first, second)
        config = self.config
        if config.reward == "imitation":
            expert = self.expert_cache
            imitation = imitation_error(radial, tangential, expert[..., 0], expert[..., 1])
        else:
            target_acceleration = self.target_state[2][:, None, :]
            relative_position = geometry.relative_position
            effort = excess_effort(
                world_x,
                world_y,
                holding_acceleration(target_acceleration[..., 0], self.omega, relative_position[..., 0]),
                holding_acceleration(target_acceleration[..., 1], self.omega, relative_position[..., 1]),
            )
        world_actions = np.stack([world_x, world_y], axis=-1)
        if disturbance is not None:
            world_actions = world_actions + disturbance
        frozen = None
        if links is not None and config.failed_agents == "vanish":
            frozen = ~links.active
            kept = self.positions[frozen], self.velocities[frozen]
        self.positions[...], self.velocities[...] = zero_order_hold(
            self.positions, self.velocities, world_actions, config.dt
        )
        if frozen is not None:
            self.positions[frozen], self.velocities[frozen] = kept
        self.steps += 1
        if links is not None:
            self._fail_agents()
        self._refresh(noise=noise)
        if config.reward == "imitation":
            return self._running_rewards(-imitation)
        errors = self._errors
        rewards = local_reward(
            errors["radial_error"],
            errors["gap_error"],
            errors["prev_gap_error"],
            errors["rate_error"],
            effort,
            config.radial_weight,
            config.gap_weight,
            config.rate_weight,
            config.effort_weight,
        )
        rewards = self._running_rewards(rewards)
        if config.reward == "team":
            if self.links is not None:
                running = self.links.active
                mean = rewards.sum(axis=1, keepdims=True) / running.sum(axis=1, keepdims=True)
                return np.where(running, mean, 0.0)
            rewards = np.broadcast_to(rewards.mean(axis=1, keepdims=True), rewards.shape).copy()
        return rewards

    def _running_rewards(self, rewards: np.ndarray) -> np.ndarray:
        """``rewards`` ``(B, N)`` with zeros for failed agents."""
        return rewards if self.links is None else np.where(self.links.active, rewards, 0.0)

    def _fail_agents(self) -> None:
        """Take the agents whose failure step each environment has reached out of its ring."""
        newly = np.zeros_like(self.links.active)
        for step, agent in self.failure_steps:
            newly[:, agent] |= self.steps == step
        newly &= self.links.active
        self._newly_failed = newly
        if newly.any():
            self.links = ring_links(self.links.active & ~newly, self.gaps)

    def _non_finite_outputs(self) -> np.ndarray:
        """``(B,)``: true where the current observations or error components are not finite.

        One sum per array on the common path (NaN and inf propagate through it); only when a
        sum is not finite (which a finite overflow can also cause) is each env checked."""
        bad = np.zeros(self.num_envs, dtype=bool)
        with np.errstate(over="ignore", invalid="ignore"):
            for array in (self.observations, *self._errors.values()):
                if not np.isfinite(array.sum()):
                    bad |= ~np.isfinite(array.reshape(self.num_envs, -1)).all(axis=1)
        return bad

    def _keep_last_finite(self, envs: np.ndarray, observations: np.ndarray, errors: Infos) -> None:
        """Where ``envs`` (B,), put back the last finite ``observations`` and ``errors`` (see
        :data:`MIN_REWARD` for the rule); the state arrays keep their overflowed values."""
        self.observations[envs] = observations[envs]
        for key, value in self._errors.items():
            value[envs] = errors[key][envs]

    def _error_infos(self) -> Infos:
        """Per-agent formation errors ``(B, N)``: ``radial_error = ρ - R``,
        ``gap_error = α̂_i - d_i``, ``prev_gap_error = α̂_{i-} - d_{i-}``,
        ``rate_error = dα/dt - Ω``, ``speed_error = |v̄| - |R Ω|`` (a new dict of the
        current state's arrays)."""
        return dict(self._errors)

    def _errors_of(self, geometry: Geometry) -> Infos:
        speed = vector_norm(geometry.relative_velocity[..., 0], geometry.relative_velocity[..., 1])
        links = self.links
        gaps, previous_gaps = (self.gaps, self.previous_gaps) if links is None else (links.gaps, links.previous_gaps)
        components = error_components(
            geometry.distance, self.radii, geometry.gap_next, gaps, geometry.gap_prev, previous_gaps,
            geometry.angular_rate, self.omega, speed,
        )  # fmt: skip
        if links is not None:
            components = [np.where(links.active, component, 0.0) for component in components]
        return dict(zip(ERROR_NAMES, components))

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
