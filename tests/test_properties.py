"""Property-based tests over random admissible formations (N = 2..50) and random states.

Each property is a closed-form statement that holds for every admissible spec and start:
world invariance of the observation, the winding-number identity of the gaps, finiteness
of the expert off its singularity, and one physics path behind all three adapters.
"""

from __future__ import annotations

import math
from typing import Callable, Tuple

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_marl as fm
from baselines import LimitCycleExpert
from formation_marl.controller import ExpertGains, expert_action
from formation_marl.targets import CallableTarget, CircleTarget, Target
from formation_marl.vec_env import sb3_vec_env
from tests.helpers import rotation

TWO_PI = 2.0 * math.pi
PROPERTY_SETTINGS = settings(max_examples=12, deadline=None)


def random_spec(rng: np.random.Generator, num_agents: int) -> fm.FormationSpec:
    """Random positive gap weights normalised to 2π, random radii and rate."""
    weights = rng.uniform(0.05, 1.0, num_agents)
    return fm.FormationSpec(
        R=rng.uniform(0.3, 3.0, num_agents),
        d=weights / weights.sum() * TWO_PI,
        omega=float(rng.uniform(-1.5, 1.5)),
    )


def labelled_start(
    rng: np.random.Generator, num_agents: int, target_position: np.ndarray, target_velocity: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Agents in counter-clockwise label order around the target (distinct angles), ``(N, 2)`` each."""
    angles = np.sort(rng.uniform(0.0, TWO_PI, num_agents))
    radii = rng.uniform(0.2, 4.0, num_agents)
    relative = radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return relative + target_position, rng.normal(scale=0.7, size=(num_agents, 2)) + target_velocity


def moved_target(base: Target, angle: float, shift: np.ndarray) -> CallableTarget:
    """``base`` seen in a world rotated by ``angle`` and translated by ``shift``."""
    turn = rotation(angle)

    def trajectory(time: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        position, velocity, acceleration = base(time)
        return turn @ position + shift, turn @ velocity, turn @ acceleration

    return CallableTarget(trajectory)


@PROPERTY_SETTINGS
@given(
    num_agents=st.integers(2, 50),
    seed=st.integers(0, 2**32 - 1),
    angle=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-100.0, 100.0), st.floats(-100.0, 100.0)),
    moving=st.booleans(),
)
def test_rotating_and_translating_the_world_changes_no_observation(num_agents, seed, angle, shift, moving):
    rng = np.random.default_rng(seed)
    spec = random_spec(rng, num_agents)
    shift = np.asarray(shift)
    turn = rotation(angle)
    base: Target = CircleTarget(radius=1.5, angular_rate=0.3) if moving else fm.StaticTarget((0.0, 0.0))
    # The component-wise action box is not rotation invariant: keep the expert inside it.
    config = dict(formation=spec, action_frame="world", max_steps=10_000, bound=1e6, max_acceleration=1e9)
    original = fm.batched_env(1, target=base, **config)
    transformed = fm.batched_env(1, target=moved_target(base, angle, shift), **config)
    target_position, target_velocity, _ = base(0.0)
    positions, velocities = labelled_start(rng, num_agents, target_position, target_velocity)
    obs_a, _ = original.reset(options={"positions": positions, "velocities": velocities})
    obs_b, _ = transformed.reset(options={"positions": positions @ turn.T + shift, "velocities": velocities @ turn.T})
    layout = original.layout
    frame_free = [name for name, _, _ in layout.fields if name != "world_heading"]
    expert = LimitCycleExpert(original, clip=False)
    tolerance = 1e-8 * (1.0 + np.abs(shift).max())
    for _ in range(5):
        gaps = layout.get(obs_a, "gap_next")
        if np.any(np.minimum(gaps, TWO_PI - gaps) < 1e-6):
            # Two agents on one ray: the gap jumps between 0 and 2π there, and a rounding
            # error of the rotated world may land on the other side. Stop at the wrap.
            break
        for name in frame_free:
            np.testing.assert_allclose(layout.get(obs_b, name), layout.get(obs_a, name), atol=tolerance, err_msg=name)
        # world_heading is a world-frame vector: it turns with the world.
        np.testing.assert_allclose(layout.get(obs_b, "world_heading"), layout.get(obs_a, "world_heading") @ turn.T,
                                   atol=tolerance)
        world_a = expert.act(obs_a)
        world_b = expert.act(obs_b)
        np.testing.assert_allclose(world_b, world_a @ turn.T, atol=tolerance * (1.0 + np.abs(world_a).max()))
        obs_a, reward_a, *_ = original.step(world_a)
        obs_b, reward_b, *_ = transformed.step(world_a @ turn.T)
        np.testing.assert_allclose(reward_b, reward_a, rtol=1e-7, atol=tolerance)
    else:
        np.testing.assert_allclose(transformed.positions[0], original.positions[0] @ turn.T + shift, atol=tolerance)


def cyclic_descents(angles: np.ndarray) -> np.ndarray:
    """How many times the ring ``0, 1, .., N-1, 0`` steps clockwise in angle relative to agent 0,
    shape ``(B,)``: 1 exactly when the ring order is the counter-clockwise angular order."""
    relative = np.mod(angles - angles[:, :1], TWO_PI)
    closed = np.concatenate([relative, np.zeros_like(relative[:, :1])], axis=1)
    return (np.diff(closed, axis=1) < 0).sum(axis=1)


@PROPERTY_SETTINGS
@given(num_agents=st.integers(2, 50), seed=st.integers(0, 2**32 - 1), num_envs=st.integers(1, 8))
def test_gaps_sum_to_two_pi_times_the_winding_and_to_two_pi_in_ring_order(num_agents, seed, num_envs):
    rng = np.random.default_rng(seed)
    env = fm.batched_env(num_envs, formation=random_spec(rng, num_agents), max_steps=10_000, bound=1e6)
    observations, _ = env.reset(seed=seed)
    layout = env.layout
    # A labelled start is in ring order: the gaps close the circle exactly once.
    np.testing.assert_allclose(layout.get(observations, "gap_next").sum(axis=1), TWO_PI, atol=1e-9)
    np.testing.assert_allclose(layout.get(observations, "gap_prev").sum(axis=1), TWO_PI, atol=1e-9)
    for _ in range(20):
        # Large random accelerations scramble the ring order in some envs.
        observations, *_ = env.step(rng.uniform(-20.0, 20.0, size=(num_envs, num_agents, 2)))
        relative = env.positions - env.target_state[0][:, None, :]
        windings = cyclic_descents(np.arctan2(relative[..., 1], relative[..., 0]))
        gap_sum = layout.get(observations, "gap_next").sum(axis=1)
        np.testing.assert_allclose(gap_sum, TWO_PI * windings, atol=1e-8)
        in_order = windings == 1
        np.testing.assert_allclose(gap_sum[in_order], TWO_PI, atol=1e-8)


@PROPERTY_SETTINGS
@given(
    num_agents=st.integers(2, 50),
    seed=st.integers(0, 2**32 - 1),
    sigma=st.floats(-3.0, 2.0),
    log_distance=st.floats(-6.0, 3.0),
)
def test_expert_is_finite_off_its_singularity(num_agents, seed, sigma, log_distance):
    """Finite for every finite observation with ρ > 0, any σ; at ρ = 0 finite for σ >= -1 and,
    clipped, for every σ (ρ^(σ+1) is the one singular factor, documented in the controller)."""
    rng = np.random.default_rng(seed)
    env = fm.batched_env(1, formation=random_spec(rng, num_agents), target="figure-eight")
    positions = rng.normal(size=(num_agents, 2))
    positions *= 10.0**log_distance / np.linalg.norm(positions, axis=1, keepdims=True)
    velocities = rng.normal(scale=10.0, size=(num_agents, 2))
    observations, _ = env.reset(options={"positions": positions, "velocities": velocities})
    gains = dict(lam1=float(rng.uniform(0.1, 5)), lam2=float(rng.uniform(0.1, 5)), mu=float(rng.uniform(0.1, 5)))
    unclipped = LimitCycleExpert(env, sigma=sigma, clip=False, **gains).act(observations)
    assert np.isfinite(unclipped).all()
    at_target = observations.copy()
    layout = env.layout
    at_target[..., layout["target_distance"]] = 0.0
    at_target[..., layout["target_velocity"].start + 0] = 0.0
    clipped = LimitCycleExpert(env, sigma=sigma, clip=True, **gains).act(at_target)
    assert np.isfinite(clipped).all()
    assert np.abs(clipped).max() <= env.config.max_acceleration
    if sigma >= -1.0:
        assert np.isfinite(expert_action(at_target, layout, ExpertGains(sigma=sigma, **gains))).all()


ADAPTER_CONFIGS = st.fixed_dictionaries(
    {
        "reward": st.sampled_from(["local", "team", "imitation"]),
        "action_frame": st.sampled_from(["frenet", "world"]),
        "target": st.sampled_from(["static", "constant-velocity", "circle", "figure-eight"]),
        "max_steps": st.integers(5, 40),
        "dtype": st.sampled_from(["float64", "float32"]),
    }
)


def rollout_actions(seed: int, steps: int, num_agents: int, limit: float) -> Callable[[int], np.ndarray]:
    actions = np.random.default_rng(seed).uniform(-1.5 * limit, 1.5 * limit, size=(steps, num_agents, 2))
    return lambda step: actions[step]


@settings(max_examples=8, deadline=None)
@given(num_agents=st.integers(2, 50), seed=st.integers(0, 2**31 - 1), config=ADAPTER_CONFIGS)
def test_batched_pettingzoo_and_sb3_give_identical_trajectories(num_agents, seed, config):
    spec = random_spec(np.random.default_rng(seed), num_agents)
    config = dict(config, formation=spec, max_acceleration=3.0)
    steps = config["max_steps"]
    action_at = rollout_actions(seed + 1, steps, num_agents, 3.0)
    batched = fm.batched_env(1, **config)
    parallel = fm.parallel_env(**config, space_dtype="float64")  # the simulator's values, unrounded
    venv = sb3_vec_env(1, **config)
    batch_obs, _ = batched.reset(seed=seed)
    agent_obs, _ = parallel.reset(seed=seed)
    venv.seed(seed)
    row_obs = venv.reset()
    agents = parallel.possible_agents
    box = parallel.observation_space(agents[0])

    def in_box(observations):
        # The PettingZoo view clips into its bounded box (the angular rates of close passes).
        return np.clip(observations, box.low, box.high)

    for step in range(steps):
        np.testing.assert_array_equal(np.stack([agent_obs[a] for a in agents]), in_box(batch_obs[0]))
        np.testing.assert_array_equal(row_obs, batch_obs[0])
        actions = action_at(step)
        batch_obs, batch_rewards, terminated, truncated, batch_infos = batched.step(actions[None])
        agent_obs, rewards, terminations, truncations, _ = parallel.step(dict(zip(agents, actions)))
        row_obs, row_rewards, dones, row_infos = venv.step(actions)
        np.testing.assert_array_equal([rewards[a] for a in agents], batch_rewards[0])
        np.testing.assert_array_equal(row_rewards, batch_rewards[0].astype(np.float32))
        assert [terminations[a] for a in agents] == [bool(terminated[0])] * num_agents
        assert [truncations[a] for a in agents] == [bool(truncated[0])] * num_agents
        assert dones.tolist() == [bool(terminated[0] or truncated[0])] * num_agents
        if terminated[0] or truncated[0]:
            # PettingZoo returns the last observation; the auto-resetting adapters keep it aside.
            final = batch_infos["final_observation"][0]
            np.testing.assert_array_equal(np.stack([agent_obs[a] for a in agents]), in_box(final))
            np.testing.assert_array_equal(np.stack([info["terminal_observation"] for info in row_infos]), final)
            assert truncated[0] == (step + 1 == steps) and not parallel.agents
            break
