"""Policies for formation-marl. Each maps observations to actions:

* a PettingZoo dict ``{agent: obs (obs_dim,)}`` to a dict ``{agent: action (2,)}``, or
* a batched array ``(..., obs_dim)`` to an array ``(..., 2)``.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Protocol, Union, runtime_checkable

import numpy as np

from formation_marl.controller import ExpertGains, expert_action
from formation_marl.geometry import from_frenet
from formation_marl.observation import ObservationLayout
from formation_marl.prediction import predictive_expert_action

__all__ = ["Policy", "LimitCycleExpert", "ZeroPolicy", "RandomPolicy"]

Observations = Union[Dict[str, np.ndarray], np.ndarray]


@runtime_checkable
class Policy(Protocol):
    def act(self, observations: Observations) -> Observations: ...


def _env_parts(env: Any):
    """Layout, action frame and action limit of a PettingZoo env, a batched env, or a wrapper."""
    base = getattr(env, "unwrapped", env)
    simulator = getattr(base, "simulator", base)
    if not hasattr(simulator, "layout") or not hasattr(simulator, "config"):
        raise TypeError(f"expected a formation-marl environment, got {env!r}")
    return simulator.layout, simulator.config.action_frame, simulator.config.max_acceleration


class _ArrayPolicy:
    """Dispatches dicts and arrays to :meth:`act_array`."""

    def act(self, observations: Observations) -> Observations:
        if isinstance(observations, dict):
            if not observations:
                return {}
            agents = list(observations)
            stacked = np.stack([np.asarray(observations[agent]) for agent in agents])
            actions = self.act_array(stacked)
            return {agent: actions[i] for i, agent in enumerate(agents)}
        return self.act_array(np.asarray(observations))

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
    ):
        self.layout, self.action_frame, self.max_acceleration = _env_parts(env)
        self.gains = ExpertGains(lam1=lam1, lam2=lam2, mu=mu, sigma=sigma)
        self.clip = clip
        if not isinstance(predictive, (bool, np.bool_)):
            raise TypeError(f"predictive must be a bool, got {predictive!r}")
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
            raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
        self.predictive = bool(predictive)
        self.iterations = int(iterations)
        base = getattr(env, "unwrapped", env)
        # The control period is part of the sampled-data design: read it from the env so
        # the expert and the zero-order hold it compensates can never disagree.
        self.dt = float(getattr(base, "simulator", base).config.dt)

    def act_array(self, observations: np.ndarray) -> np.ndarray:
        if observations.shape[-1] != self.layout.size:
            raise ValueError(
                f"observations must have last dimension {self.layout.size}, got shape {observations.shape}"
            )
        if self.predictive:
            actions = predictive_expert_action(observations, self.layout, self.gains, self.dt, self.iterations)
        else:
            actions = expert_action(observations, self.layout, self.gains)
        if self.action_frame == "world":
            actions = from_frenet(actions, self.layout.get(observations, "world_heading"))
        if self.clip:
            actions = np.clip(actions, -self.max_acceleration, self.max_acceleration)
        return actions


class ZeroPolicy(_ArrayPolicy):
    """Always zero acceleration."""

    def __init__(self, env: Optional[Any] = None):
        pass

    def act_array(self, observations: np.ndarray) -> np.ndarray:
        return np.zeros(observations.shape[:-1] + (2,), dtype=observations.dtype)


class RandomPolicy(_ArrayPolicy):
    """Uniform random accelerations in the action box, from its own seeded generator."""

    def __init__(self, env: Any, seed: Optional[int] = None):
        _, _, self.max_acceleration = _env_parts(env)
        self.rng = np.random.default_rng(seed)

    def act_array(self, observations: np.ndarray) -> np.ndarray:
        limit = self.max_acceleration
        return self.rng.uniform(-limit, limit, size=observations.shape[:-1] + (2,))
