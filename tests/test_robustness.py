"""Numerical robustness: near-singular states and overflow never let NaN or inf out.

Decisions (docs/reliability.md):

* ρ = 0 (an agent on the target): geometry uses the heading (1, 0) and dα/dt = 0; the expert
  evaluates E ρ as -μ(ρ-R)ρ^(σ+1) - Ω(Ω-1)ρ, finite for σ >= -1. A *start* on the target is
  a ValueError; reaching it during an episode is allowed.
* two agents on one ray / coincident agents: a zero gap (or 2π), zero relative vectors; all
  finite, no special case.
* overflow: the env is terminated with ``infos["non_finite"]``, returns its last finite
  observation and errors and ``MIN_REWARD`` under the reward transform; rewards are floored at ``MIN_REWARD`` before it.
* a start whose observation would overflow is a ValueError at reset.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, Dict, Iterator, List, Tuple

import numpy as np
import pytest

import formation_marl as fm
from baselines import LimitCycleExpert
from formation_marl.config import EnvConfig
from formation_marl.pettingzoo_env import TerminationCause
from formation_marl.reward_shaping import lowest_reward
from formation_marl.vec_env import sb3_vec_env

BACKENDS = ["numpy", "numba"] if "backend" in {f.name for f in dataclasses.fields(EnvConfig)} else [None]
ERROR_KEYS = ("radial_error", "gap_error", "prev_gap_error", "rate_error", "speed_error")


def with_backend(backend: str | None, **config: Any) -> Dict[str, Any]:
    return config if backend is None else dict(config, backend=backend)


def float_arrays(infos: Dict[str, Any]) -> Iterator[Tuple[str, np.ndarray]]:
    for key, value in infos.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            yield key, value


def assert_all_finite(observations: np.ndarray, rewards: np.ndarray, infos: Dict[str, Any]) -> None:
    assert np.isfinite(observations).all(), "observations"
    assert np.isfinite(rewards).all(), "rewards"
    for key, value in float_arrays(infos):
        assert np.isfinite(value).all(), key


def land_on_target(backend: str | None, action_frame: str) -> Tuple[Any, np.ndarray]:
    """An env whose agent 0 sits exactly on the target, and its observations: p + v dt =
    0.05 - 1 * 0.05 = 0 exactly, and a zero action keeps world and Frenet steps alike."""
    env = fm.batched_env(1, **with_backend(backend, formation="paper-1", action_frame=action_frame, dt=0.05))
    points = env.config.spec.desired_points()
    points[0] = (0.05, 0.0)
    velocities = np.zeros_like(points)
    velocities[0] = (-1.0, 0.0)
    env.reset(options={"positions": points, "velocities": velocities})
    observations, rewards, terminated, _, infos = env.step(np.zeros((1, 6, 2)))
    assert_all_finite(observations, rewards, infos)
    assert not terminated[0] and not infos["non_finite"][0]
    return env, observations


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_agent_reaching_the_target_gets_the_documented_frame(backend):
    env, observations = land_on_target(backend, "world")
    layout = env.layout
    assert env.positions[0, 0].tolist() == [0.0, 0.0]
    assert layout.get(observations, "target_distance")[0, 0] == 0.0
    assert layout.get(observations, "world_heading")[0, 0].tolist() == [1.0, 0.0]
    assert layout.get(observations, "angular_rate")[0, 0] == 0.0
    for sigma in (-1.0, -0.5, 1.0):
        assert np.isfinite(LimitCycleExpert(env, sigma=sigma, clip=False).act(observations)).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_clipped_expert_saturates_at_the_target_for_sigma_below_minus_one(backend):
    env, observations = land_on_target(backend, "frenet")
    # σ < -1 is singular at ρ = 0: the radial term is +inf, which the clip (the default) saturates.
    clipped = LimitCycleExpert(env, sigma=-2.0).act(observations)
    assert np.isfinite(clipped).all() and clipped[0, 0, 0] == env.config.max_acceleration
    observations, rewards, _, _, infos = env.step(clipped)
    assert_all_finite(observations, rewards, infos)


def test_clipped_world_frame_expert_is_finite_at_the_target_for_sigma_below_minus_one():
    env, observations = land_on_target(None, "world")
    # Agent 0's documented heading at ρ = 0 is the world x-axis, so the saturated radial
    # component lands on world x, as in the Frenet-frame test above.
    clipped = LimitCycleExpert(env, sigma=-2.0).act(observations)
    assert np.isfinite(clipped).all() and clipped[0, 0, 0] == env.config.max_acceleration
    observations, rewards, _, _, infos = env.step(clipped)
    assert_all_finite(observations, rewards, infos)


@pytest.mark.parametrize("backend", BACKENDS)
def test_agents_on_one_ray_and_coincident_agents_stay_finite(backend):
    env = fm.batched_env(1, **with_backend(backend, formation="paper-1", max_steps=200))
    points = env.config.spec.desired_points()
    points[1] = 0.5 * points[0]  # agent 1 on agent 0's ray
    points[3] = points[2]  # agents 2 and 3 coincide
    observations, infos = env.reset(options={"positions": points})
    layout = env.layout
    gap = layout.get(observations, "gap_next")[0]
    assert gap[0] == 0.0 and gap[2] == 0.0
    np.testing.assert_array_equal(layout.get(observations, "next_position")[0, 2], [0.0, 0.0])
    expert = LimitCycleExpert(env)
    for _ in range(200):
        actions = expert.act(observations)
        assert np.isfinite(actions).all()
        observations, rewards, terminated, truncated, infos = env.step(actions)
        assert_all_finite(observations, rewards, infos)
        assert not infos["non_finite"].any()


def blow_up_reward(config, dtype, steps_left):
    """``MIN_REWARD`` under the config's reward transform, in the rewards' dtype, paid for the
    step and each of its ``steps_left`` (the frozen end of an episode)."""
    lowest = np.asarray(lowest_reward(config.reward_transform, config.reward_log_floor)).astype(dtype)
    return lowest * np.asarray(1 + steps_left, dtype=dtype)


OVERFLOW_CONFIGS: List[Dict[str, Any]] = [
    dict(dt=1e200, max_acceleration=1e200),
    dict(max_acceleration=1e300),
    dict(dt=1e10, max_acceleration=1e20, dtype="float32"),
    dict(dt=1e150, reward="imitation"),
    dict(dt=1e100, max_acceleration=1e250, reward="team", action_frame="world"),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("config", OVERFLOW_CONFIGS, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_overflow_terminates_with_the_last_finite_observation(backend, config):
    env = fm.batched_env(3, **with_backend(backend, formation="paper-2", **config))
    env.reset(seed=0)
    limit = env.config.max_acceleration
    rng = np.random.default_rng(0)
    for _ in range(3):
        before = env.observations.copy()
        before_errors = {key: value.copy() for key, value in env._error_infos().items()}
        actions = rng.choice([-limit, limit], size=(3, 6, 2))
        observations, rewards, terminated, truncated, infos = env.step(actions)
        assert_all_finite(observations, rewards, infos)
        assert infos["non_finite"].all() and terminated.all() and not truncated.any()
        np.testing.assert_array_equal(infos["final_observation"], before)
        for key in ERROR_KEYS:
            np.testing.assert_array_equal(infos[key], before_errors[key])
        np.testing.assert_array_equal(rewards, blow_up_reward(env.config, rewards.dtype, env.config.max_steps - 1))
        # The auto-reset started a fresh, finite episode.
        assert (env.steps == 0).all() and np.isfinite(env.positions).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_pettingzoo_and_sb3_report_overflow_without_non_finite_values(backend):
    config = with_backend(backend, formation="paper-3", dt=1e200, max_acceleration=1e200)
    env = fm.parallel_env(**config)
    observations, _ = env.reset(seed=1)
    actions = {agent: np.array([1e200, -1e200]) for agent in env.agents}
    last, rewards, terminations, truncations, infos = env.step(actions)
    for agent in env.possible_agents:
        np.testing.assert_array_equal(last[agent], observations[agent])
        assert rewards[agent] == lowest_reward("log", 0.05) * env.config.max_steps
        assert terminations[agent] and not truncations[agent]
        assert infos[agent]["termination"] == TerminationCause.NON_FINITE
        assert all(np.isfinite(value) for value in infos[agent].values())
    assert env.agents == []
    venv = sb3_vec_env(2, **config)
    venv.seed(0)
    venv.reset()
    rows, row_rewards, dones, row_infos = venv.step(np.full((venv.num_envs, 2), 1e200))
    assert np.isfinite(rows).all() and np.isfinite(row_rewards).all() and dones.all()
    assert row_rewards.dtype == np.float32
    assert all(np.isfinite(info["terminal_observation"]).all() and not info["TimeLimit.truncated"] for info in row_infos)


@pytest.mark.parametrize("backend", BACKENDS)
def test_rewards_are_floored_and_finite_in_float32(backend):
    # Effort (u - u_hold)² overflows for |u| ~ 1e200 even while the state stays representable.
    env = fm.batched_env(1, **with_backend(backend, formation="paper-1", dt=1e-200, max_acceleration=1e200))
    env.reset(seed=0)
    observations, rewards, terminated, _, infos = env.step(np.full((1, 6, 2), 1e200))
    assert_all_finite(observations, rewards, infos)
    np.testing.assert_array_equal(rewards, blow_up_reward(env.config, rewards.dtype, 0))
    assert not infos["non_finite"].any() and not terminated.any()
    assert np.isfinite(rewards.astype(np.float32)).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_expert_with_sigma_below_minus_one_near_the_target_never_leaks(backend):
    env = fm.batched_env(4, **with_backend(backend, formation="paper-2", target="circle", max_steps=150))
    rng = np.random.default_rng(3)
    positions = np.empty((4, 6, 2))
    for env_index in range(4):
        angles = np.sort(rng.uniform(0, 2 * np.pi, 6))
        radii = 10.0 ** rng.uniform(-9, -3, 6)
        positions[env_index] = radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    target_position, target_velocity, _ = env.config.target_trajectory(0.0)
    observations, _ = env.reset(
        options={"positions": positions + target_position, "velocities": np.broadcast_to(target_velocity, (4, 6, 2))}
    )
    expert = LimitCycleExpert(env, sigma=-3.0)
    for _ in range(150):
        actions = expert.act(observations)
        assert np.isfinite(actions).all()
        observations, rewards, _, _, infos = env.step(actions)
        assert_all_finite(observations, rewards, infos)


@pytest.mark.parametrize("backend", BACKENDS)
def test_extreme_finite_starts_are_finite_or_a_clear_error(backend):
    env = fm.batched_env(1, **with_backend(backend, formation="paper-1"))
    points = env.config.spec.desired_points()
    # Far away and fast, but representable: finite, terminated as out of bounds.
    observations, infos = env.reset(options={"positions": points * 1e150, "velocities": points * 1e150})
    assert np.isfinite(observations).all()
    observations, rewards, terminated, _, infos = env.step(np.zeros((1, 6, 2)))
    assert_all_finite(observations, rewards, infos)
    assert terminated[0] and infos["out_of_bounds"].all()
    # The cross product p̄ × v̄ of this start overflows: refused at reset.
    message = "the start of env 0 is too large to represent"
    with pytest.raises(ValueError, match=re.escape(message)):
        env.reset(options={"positions": points * 1e200, "velocities": points * 1e200})
    with pytest.raises(ValueError, match=re.escape(message)):
        env.reset(options={"positions": points, "velocities": np.roll(points, 1, axis=0) * 1.7e308})
