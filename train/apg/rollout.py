"""A differentiable closed-loop rollout of the simulator, in torch: the model through which the
analytic policy gradient (:mod:`train.apg.trainer`) differentiates the score.

It runs a training scenario's episodes from the starts :func:`train.data.collect.closed_loop_outcomes`
draws and steps them as the simulator does (exact zero-order hold, the documented action clip, the
episode ending when an agent leaves the arena), with the per-element formulas of
:mod:`formation_marl.formulas` and :mod:`formation_marl.geometry` applied to tensors: only the
square root and the polar angle are torch's own calls. The law runs as the simulator's policies run
it, on numpy (:func:`formation_marl.prediction.law_action`); its gradient is the paper's law's
(:func:`formation_marl.formulas.observed_limit_cycle` on tensors), the same as the predictive law's
up to terms of the order of the control period. A rollout of the zero correction reproduces
``closed_loop_outcomes`` of the law to rounding.

Of the challenge conditions the rollout models the observation delay (the policy acts on the
observations of ``observation_delay`` steps ago, the start's until then, as the simulator's delay
line does); a scenario under any other perturbation (noise, failures, disturbances, saturation
by agent) is refused.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import numpy as np
import torch

from baselines.residual import correction_gate
from formation_marl.controller import ExpertGains
from formation_marl.formulas import error_components, local_observation, observed_limit_cycle, zero_order_hold
from formation_marl.geometry import angular_rate_of, frenet_heading, world_components, wrap_angle_difference
from formation_marl.metrics import headline_error, winding_number
from formation_marl.prediction import DEFAULT_LEAD, law_action
from train.data.collect import FRENET_LAYOUT, reset_to_starts, scenario_simulator
from train.data.family import TrainingScenario

__all__ = ["TorchGeometry", "torch_geometry", "DifferentiableEpisodes", "RolloutResult"]

# The simulator's configuration fields a rollout has a model of; any other condition is refused.
_MODELLED_CONDITIONS = ("dt", "observation_delay")


class TorchGeometry(NamedTuple):
    """:class:`formation_marl.geometry.Geometry` as tensors ``(B, N)`` (``relative_*`` ``(B, N, 2)``)."""

    relative_position: torch.Tensor
    relative_velocity: torch.Tensor
    distance: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor
    angle: torch.Tensor
    angular_rate: torch.Tensor
    gap_next: torch.Tensor
    gap_prev: torch.Tensor
    gap_rate_next: torch.Tensor
    gap_rate_prev: torch.Tensor


def _norm(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    # formation_marl.geometry.vector_norm's formula, with torch's square root.
    return torch.sqrt(x * x + y * y)


def torch_geometry(positions: torch.Tensor, velocities: torch.Tensor, target_position: torch.Tensor,
                   target_velocity: torch.Tensor) -> TorchGeometry:
    """:func:`formation_marl.geometry.compute_geometry` of agents ``(B, N, 2)`` about a target ``(2,)``."""
    relative_position = positions - target_position
    relative_velocity = velocities - target_velocity
    x, y = relative_position[..., 0], relative_position[..., 1]
    distance = _norm(x, y)
    cos, sin, safe_distance = frenet_heading(x, y, distance)
    angle = torch.atan2(y, x)
    rate = angular_rate_of(x, y, relative_velocity[..., 0], relative_velocity[..., 1], safe_distance)
    gap_next = wrap_angle_difference(torch.roll(angle, -1, -1) - angle)
    gap_rate_next = torch.roll(rate, -1, -1) - rate
    return TorchGeometry(relative_position, relative_velocity, distance, cos, sin, angle, rate, gap_next,
                         torch.roll(gap_next, 1, -1), gap_rate_next, torch.roll(gap_rate_next, 1, -1))


class RolloutResult(NamedTuple):
    """What a rollout returns: ``errors`` ``(B,)``, the time-mean formation error (a tensor that
    carries the gradient), and ``winding`` ``(B,)``, the final winding numbers (numpy)."""

    errors: torch.Tensor
    winding: np.ndarray


class DifferentiableEpisodes:
    """``episodes`` episodes of ``scenario`` from the starts of ``seed`` and ``round_index``, as
    :func:`train.data.collect.closed_loop_outcomes` runs them, ready to be rolled out in torch.

    Raises:
        ValueError: the scenario runs under a condition the rollout has no model of.
    """

    def __init__(self, scenario: TrainingScenario, horizon: int, episodes: int, seed: int, round_index: int):
        unmodelled = sorted(name for name, _ in scenario.conditions if name not in _MODELLED_CONDITIONS)
        if unmodelled:
            raise ValueError(f"the differentiable rollout models the plain training conditions and the observation "
                             f"delay only; scenario {scenario.name!r} runs under {unmodelled}")
        simulator = scenario_simulator(scenario, horizon, episodes)
        reset_to_starts(simulator, scenario, seed, round_index)
        config = simulator.config
        self.delay = int(config.observation_delay)
        self.scenario, self.horizon, self.dt = scenario, int(horizon), float(config.dt)
        self.spec = scenario.formation
        self.bound = float(config.bound)
        target_position, target_velocity, target_acceleration = config.target_trajectory.evaluate(
            np.arange(self.horizon + 1) * self.dt)
        as_tensor = lambda values: torch.tensor(np.asarray(values, dtype=np.float64))  # noqa: E731
        self.target_position, self.target_velocity = as_tensor(target_position), as_tensor(target_velocity)
        self.target_acceleration = as_tensor(target_acceleration)
        self.start_positions, self.start_velocities = as_tensor(simulator.positions), as_tensor(simulator.velocities)
        self.radii, self.gaps = as_tensor(self.spec.R), as_tensor(self.spec.d)
        self.acceleration_limit = as_tensor(config.acceleration_limits)[:, None]

    @property
    def num_episodes(self) -> int:
        return int(self.start_positions.shape[0])

    def observation_planes(self, geometry: TorchGeometry, step: int) -> torch.Tensor:
        """The local observations as ``(obs_dim, B, N)`` planes (:func:`formation_marl.observation.build_observations`)."""
        columns = FRENET_LAYOUT.field_columns
        positions, velocities = geometry.relative_position, geometry.relative_velocity
        next_offset = torch.roll(positions, -1, 1) - positions
        next_velocity = torch.roll(velocities, -1, 1) - velocities
        prev_offset = torch.roll(positions, 1, 1) - positions
        prev_velocity = torch.roll(velocities, 1, 1) - velocities
        planes = torch.empty((FRENET_LAYOUT.size, *geometry.distance.shape), dtype=torch.float64)
        acceleration = self.target_acceleration[step]
        local_observation(
            planes, columns, cos=geometry.cos, sin=geometry.sin, distance=geometry.distance,
            velocity_x=velocities[..., 0], velocity_y=velocities[..., 1],
            target_acceleration_x=acceleration[0], target_acceleration_y=acceleration[1],
            next_offset_x=next_offset[..., 0], next_offset_y=next_offset[..., 1],
            next_velocity_x=next_velocity[..., 0], next_velocity_y=next_velocity[..., 1],
            prev_offset_x=prev_offset[..., 0], prev_offset_y=prev_offset[..., 1],
            prev_velocity_x=prev_velocity[..., 0], prev_velocity_y=prev_velocity[..., 1],
            radius=self.radii, gap=self.gaps, previous_gap=torch.roll(self.gaps, 1, 0), omega=float(self.spec.omega),
            gap_next=geometry.gap_next, gap_prev=geometry.gap_prev, gap_rate_next=geometry.gap_rate_next,
            gap_rate_prev=geometry.gap_rate_prev, angular_rate=geometry.angular_rate,
        )  # fmt: skip
        return planes

    def formation_error(self, geometry: TorchGeometry) -> torch.Tensor:
        """``E`` ``(B,)`` (:func:`formation_marl.metrics.formation_error`) of the geometry."""
        speed = _norm(geometry.relative_velocity[..., 0], geometry.relative_velocity[..., 1])
        radial, gap, _, rate, speed_error = error_components(
            geometry.distance, self.radii, geometry.gap_next, self.gaps, geometry.gap_prev,
            torch.roll(self.gaps, 1, 0), geometry.angular_rate, float(self.spec.omega), speed,
        )  # fmt: skip
        return headline_error(radial, gap, rate, speed_error, self.spec, xp=torch)

    def rollout(self, correction: Optional[Callable[[torch.Tensor], torch.Tensor]], gains: ExpertGains, law: str,
                gate_scale: float, lead: float = DEFAULT_LEAD) -> RolloutResult:
        """Roll the residual policy ``law + correction_gate · correction(observations)``
        (:func:`baselines.residual.residual_action`; the law alone when ``correction`` is None) out
        for the horizon. The time-mean error counts step 0 and freezes an episode's error once it
        has ended, as ``closed_loop_outcomes`` does."""
        positions, velocities = self.start_positions, self.start_velocities
        geometry = torch_geometry(positions, velocities, self.target_position[0], self.target_velocity[0])
        error = self.formation_error(geometry)
        total = error
        running = torch.ones(self.num_episodes, dtype=torch.bool)
        winding = winding_number(geometry.gap_next.detach().numpy())
        seen = []
        for step in range(self.horizon):
            seen.append(self.observation_planes(geometry, step))
            # The delay line: what the agents observed observation_delay steps ago (the start's before).
            planes = seen[max(step - self.delay, 0)]
            observations = planes.permute(1, 2, 0)
            action = self._law(planes, observations, gains, law, lead)
            if correction is not None:
                gate = correction_gate(observations, FRENET_LAYOUT, gate_scale, xp=torch)
                action = action + gate[..., None] * correction(observations)
            action = torch.where(running[:, None, None], action, torch.zeros_like(action))
            # formation_marl.formulas.clip_acceleration, on tensors.
            applied = torch.clamp(action, -self.acceleration_limit, self.acceleration_limit)
            world_x, world_y = world_components(geometry.cos, geometry.sin, applied[..., 0], applied[..., 1])
            positions, velocities = zero_order_hold(positions, velocities, torch.stack([world_x, world_y], -1), self.dt)
            geometry = torch_geometry(positions, velocities, self.target_position[step + 1],
                                      self.target_velocity[step + 1])
            error = torch.where(running, self.formation_error(geometry), error)
            now_winding = winding_number(geometry.gap_next.detach().numpy())
            winding = np.where(running.numpy(), now_winding, winding)
            total = total + error
            ended = (geometry.distance.detach() > self.bound).any(dim=-1)
            ended |= ~(torch.isfinite(positions.detach()).all(dim=-1).all(dim=-1)
                       & torch.isfinite(velocities.detach()).all(dim=-1).all(dim=-1))
            running = running & ~ended
        return RolloutResult(errors=total / (self.horizon + 1), winding=winding)

    def _law(self, planes: torch.Tensor, observations: torch.Tensor, gains: ExpertGains, law: str,
             lead: float) -> torch.Tensor:
        """The law's action: its value from :func:`~formation_marl.prediction.law_action` on the
        observations, its gradient from the paper's law on the same tensors."""
        radial, tangential = observed_limit_cycle(planes, FRENET_LAYOUT.field_columns, gains.lam1, gains.lam2,
                                                  gains.mu, gains.sigma)
        surrogate = torch.stack([radial, tangential], -1)
        if law == "expert":
            return surrogate
        value = torch.as_tensor(law_action(observations.detach().numpy(), FRENET_LAYOUT, gains, law, self.dt, lead))
        return surrogate + (value - surrogate).detach()


