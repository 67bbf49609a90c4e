"""Policies for formation-marl. Each maps observations to actions:

* a PettingZoo dict ``{agent: obs (obs_dim,)}`` to a dict ``{agent: action (2,)}``, or
* a batched array ``(..., obs_dim)`` to an array ``(..., 2)``.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Protocol, Union, runtime_checkable

import numpy as np

from formation_marl.controller import ExpertGains, expert_action
from formation_marl.geometry import from_frenet
from formation_marl.prediction import DEFAULT_LEAD, checked_lead, predictive_expert_action
from formation_marl.validation import is_integer

__all__ = ["Policy", "LimitCycleExpert", "ZeroPolicy", "RandomPolicy"]

Observations = Union[Dict[str, np.ndarray], np.ndarray]


@runtime_checkable
class Policy(Protocol):
    def act(self, observations: Observations) -> Observations: ...


def _env_parts(env: Any):
    """Layout, action frame and action limit of a PettingZoo env, a batched env, or a wrapper
    (with one limit per agent, the largest: the env clips each agent to its own)."""
    base = getattr(env, "unwrapped", env)
    simulator = getattr(base, "simulator", base)
    if not hasattr(simulator, "layout") or not hasattr(simulator, "config"):
        raise TypeError(f"expected a formation-marl environment, got {env!r}")
    return simulator.layout, simulator.config.action_frame, simulator.config.max_acceleration_bound


def _checked_observations(observations: Any, size: Optional[int]) -> np.ndarray:
    """``observations`` as a numeric array ``(..., size)``, or a clear error naming them.

    ``size`` is the env's observation size; ``None`` (a policy built without an env)
    checks only that the input is a numeric array with at least one dimension.
    """
    array = np.asarray(observations)
    if array.dtype.kind not in "biuf":
        raise TypeError(f"observations must be a numeric array (..., obs_dim), got {observations!r:.100}")
    if array.ndim < 1:
        raise ValueError(f"observations must have shape (..., obs_dim), got a scalar {observations!r:.100}")
    if size is not None and array.shape[-1] != size:
        raise ValueError(f"observations must have last dimension {size}, got shape {array.shape}")
    return array


class _ArrayPolicy:
    """Dispatches dicts and arrays to :meth:`act_array`."""

    def act(self, observations: Observations) -> Observations:
        if isinstance(observations, dict):
            if not observations:
                return {}
            agents = list(observations)
            try:
                stacked = np.stack([np.asarray(observations[agent]) for agent in agents])
            except ValueError as error:
                shapes = {agent: np.shape(observations[agent]) for agent in agents}
                raise ValueError(f"observations of all agents must have the same shape, got {shapes}") from error
            actions = self.act_array(stacked)
            return {agent: actions[i] for i, agent in enumerate(agents)}
        return self.act_array(observations)

    def act_array(self, observations: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class LimitCycleExpert(_ArrayPolicy):
    """The paper's limit-cycle controller computed from each agent's observation alone.

    Args:
        env: a formation-marl env (PettingZoo, AEC or batched); only its observation layout,
            action frame, action bound and (when ``predictive``) control period are read.
        lam1, lam2, mu, sigma: controller gains (paper: 1, 1, 1, -1).
        clip: clip to the env's action box (what the env would do anyway).
        predictive: evaluate the law at the state predicted half a control period ahead
            (:func:`formation_marl.prediction.predictive_expert_action`), which makes the
            steady error of the sampled closed loop second order in ``dt`` instead of first.
        iterations: fixed-point iterations of the predictive expert (>= 1).
        lead: how many control periods ahead the predictive expert predicts (>= 0; ½ by default).
        across_delay: the predictive expert also predicts across the env's
            ``observation_delay`` (``lead`` plus the delay in steps), so it acts on where it
            expects the agents to be now rather than where they were when observed.
    """

    def __init__(
        self,
        env: Any,
        lam1: float = 1.0,
        lam2: float = 1.0,
        mu: float = 1.0,
        sigma: float = -1.0,
        clip: bool = True,
        predictive: bool = False,
        iterations: int = 3,
        lead: float = DEFAULT_LEAD,
        across_delay: bool = False,
    ):
        self.layout, self.action_frame, self.max_acceleration = _env_parts(env)
        self.gains = ExpertGains(lam1=lam1, lam2=lam2, mu=mu, sigma=sigma)
        self.clip = clip
        if not isinstance(predictive, (bool, np.bool_)):
            raise TypeError(f"predictive must be a bool, got {predictive!r}")
        if not is_integer(iterations) or iterations < 1:
            raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
        if not isinstance(across_delay, (bool, np.bool_)):
            raise TypeError(f"across_delay must be a bool, got {across_delay!r}")
        lead = checked_lead(lead)
        if (across_delay or lead != DEFAULT_LEAD) and not predictive:
            raise ValueError("lead and across_delay set how far the predictive expert predicts: "
                             "they need predictive=True")
        self.predictive = bool(predictive)
        self.iterations = int(iterations)
        base = getattr(env, "unwrapped", env)
        config = getattr(base, "simulator", base).config
        # The control period and the delay are part of the sampled-data design: read them from
        # the env so the expert and what it compensates can never disagree.
        self.dt = float(config.dt)
        self.lead = lead + (config.observation_delay if across_delay else 0)

    def act_array(self, observations: np.ndarray) -> np.ndarray:
        observations = _checked_observations(observations, self.layout.size)
        if self.predictive:
            actions = predictive_expert_action(observations, self.layout, self.gains, self.dt, self.iterations,
                                                self.lead)
        else:
            actions = expert_action(observations, self.layout, self.gains)
        if self.action_frame == "world":
            if self.clip:
                # σ < -1 makes the radial term ±inf at ρ = 0. Rotating inf gives inf * 0 = NaN,
                # which no clip repairs, so saturate infinite Frenet components first; the clip
                # below stays component-wise in the world (action) frame, as the env's does.
                limit = self.max_acceleration
                actions = np.where(np.isinf(actions), np.copysign(limit, actions), actions)
            actions = from_frenet(actions, self.layout.get(observations, "world_heading"))
        if self.clip:
            actions = np.clip(actions, -self.max_acceleration, self.max_acceleration)
        return actions


class ZeroPolicy(_ArrayPolicy):
    """Always zero acceleration. With an env, observations are checked against its layout."""

    def __init__(self, env: Optional[Any] = None):
        self.size = None if env is None else _env_parts(env)[0].size

    def act_array(self, observations: np.ndarray) -> np.ndarray:
        observations = _checked_observations(observations, self.size)
        return np.zeros(observations.shape[:-1] + (2,), dtype=observations.dtype)


class RandomPolicy(_ArrayPolicy):
    """Uniform random accelerations in the action box, from its own seeded generator."""

    def __init__(self, env: Any, seed: Optional[int] = None):
        layout, _, self.max_acceleration = _env_parts(env)
        self.size = layout.size
        self.rng = np.random.default_rng(seed)

    def act_array(self, observations: np.ndarray) -> np.ndarray:
        observations = _checked_observations(observations, self.size)
        limit = self.max_acceleration
        return self.rng.uniform(-limit, limit, size=observations.shape[:-1] + (2,))
