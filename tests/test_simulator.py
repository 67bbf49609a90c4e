import math
import re

import numpy as np
import pytest

import formation_marl as fm
from baselines import LimitCycleExpert
from formation_marl.pettingzoo_env import TerminationCause
from formation_marl.planes import LAZY_ZEROS_MIN_BYTES
from formation_marl.targets import CallableTarget, CircleTarget
from tests.helpers import paper_world_frame_control, rotation


def random_state(rng, n, scale=2.0):
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    radii = rng.uniform(0.3, scale, n)
    positions = radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return positions, rng.normal(size=(n, 2))


def test_zero_order_hold_is_the_exact_double_integrator():
    env = fm.batched_env(3, formation="paper-1", action_frame="world", dt=0.1, max_steps=10_000)
    rng = np.random.default_rng(0)
    start_p, start_v = random_state(rng, 6)
    env.reset(options={"positions": start_p, "velocities": start_v})
    acceleration = rng.uniform(-2, 2, size=(3, 6, 2))
    steps = 37
    for _ in range(steps):
        env.step(acceleration)
    t = steps * 0.1
    np.testing.assert_allclose(env.positions, start_p + start_v * t + 0.5 * acceleration * t**2, rtol=0, atol=1e-11)
    np.testing.assert_allclose(env.velocities, start_v + acceleration * t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(env.time, t)


def test_frenet_action_is_held_in_the_world_frame_over_the_period():
    env = fm.batched_env(1, formation="paper-1", dt=0.2)
    rng = np.random.default_rng(1)
    p, v = random_state(rng, 6)
    env.reset(options={"positions": p, "velocities": v})
    frenet = rng.uniform(-1, 1, size=(1, 6, 2))
    heading = p / np.linalg.norm(p, axis=1, keepdims=True)
    world = np.stack(
        [heading[:, 0] * frenet[0, :, 0] - heading[:, 1] * frenet[0, :, 1],
         heading[:, 1] * frenet[0, :, 0] + heading[:, 0] * frenet[0, :, 1]], axis=1)
    env.step(frenet)
    np.testing.assert_allclose(env.positions[0], p + v * 0.2 + 0.5 * world * 0.04, atol=1e-14)


def test_expert_from_observations_equals_the_papers_world_frame_law():
    rng = np.random.default_rng(2)
    for formation, target in (("paper-1", "static"), ("paper-2", "figure-eight"), ("paper-3", "circle")):
        env = fm.parallel_env(formation=formation, target=target, max_acceleration=1e6, space_dtype="float64")
        world_env = fm.parallel_env(formation=formation, target=target, max_acceleration=1e6, action_frame="world", space_dtype="float64")
        expert = LimitCycleExpert(env)
        world_expert = LimitCycleExpert(world_env)
        for _ in range(20):
            p, v = random_state(rng, 6)
            observations, _ = env.reset(options={"positions": p, "velocities": v})
            world_observations, _ = world_env.reset(options={"positions": p, "velocities": v})
            target_p, target_v, target_a = env.unwrapped.target_state
            reference = paper_world_frame_control(p, v, target_p, target_v, target_a, env.unwrapped.config.spec)
            frenet = expert.act(observations)
            heading = (p - target_p) / np.linalg.norm(p - target_p, axis=1, keepdims=True)
            for i, agent in enumerate(env.agents):
                c, s = heading[i]
                world_from_frenet = np.array([[c, -s], [s, c]]) @ frenet[agent]
                np.testing.assert_allclose(world_from_frenet, reference[i], rtol=1e-10, atol=1e-10)
            world = world_expert.act(world_observations)
            np.testing.assert_allclose(np.stack([world[a] for a in world_env.agents]), reference, rtol=1e-10, atol=1e-10)


def test_observations_are_invariant_to_rotating_and_translating_the_world():
    rng = np.random.default_rng(3)
    base = CircleTarget(radius=1.5, angular_rate=0.3)
    angle, shift = 1.234, np.array([5.0, -3.0])
    q = rotation(angle)

    def moved(t):
        position, velocity, acceleration = base(t)
        return q @ position + shift, q @ velocity, q @ acceleration

    original = fm.batched_env(1, formation="paper-2", target=base)
    transformed = fm.batched_env(1, formation="paper-2", target=CallableTarget(moved))
    p, v = random_state(rng, 6)
    target_p, target_v, _ = base(0.0)
    p = p + target_p
    v = v + target_v
    obs_a, _ = original.reset(options={"positions": p, "velocities": v})
    obs_b, _ = transformed.reset(options={"positions": p @ q.T + shift, "velocities": v @ q.T})
    np.testing.assert_allclose(obs_a, obs_b, atol=1e-10)
    for _ in range(50):
        actions = rng.uniform(-3, 3, size=(1, 6, 2))
        obs_a, reward_a, *_ = original.step(actions)
        obs_b, reward_b, *_ = transformed.step(actions)
        np.testing.assert_allclose(obs_a, obs_b, atol=1e-9)
        np.testing.assert_allclose(reward_a, reward_b, atol=1e-9)
    np.testing.assert_allclose(transformed.positions[0], original.positions[0] @ q.T + shift, atol=1e-9)


def test_gap_features_follow_from_the_raw_local_vectors():
    """The derived gap fields are what an agent computes from its own raw observation."""
    rng = np.random.default_rng(4)
    env = fm.batched_env(5, formation="paper-3")
    obs, _ = env.reset(seed=4)
    layout = env.layout
    rho = layout.get(obs, "target_distance")
    for neighbour, field in (("next", "gap_next"), ("prev", "gap_prev")):
        relative = layout.get(obs, f"{neighbour}_position") + np.stack([rho, np.zeros_like(rho)], axis=-1)
        angle = np.arctan2(relative[..., 1], relative[..., 0])
        expected = np.mod(angle if neighbour == "next" else -angle, 2 * np.pi)
        np.testing.assert_allclose(layout.get(obs, field), expected, atol=1e-12)
    del rng


def test_gaps_sum_to_two_pi_for_a_labelled_start():
    env = fm.batched_env(64, formation=fm.FormationSpec.regular_polygon(9))
    obs, _ = env.reset(seed=5)
    np.testing.assert_allclose(env.layout.get(obs, "gap_next").sum(axis=1), 2 * np.pi, atol=1e-12)


def test_random_starts_follow_the_papers_labelling_and_region():
    env = fm.batched_env(200, formation="paper-1", spawn_radius=(0.7, 2.5), initial_speed=0.3)
    env.reset(seed=6)
    relative = env.positions
    angle = np.mod(np.arctan2(relative[..., 1], relative[..., 0]), 2 * np.pi)
    assert np.all(np.diff(angle, axis=1) >= 0)
    distance = np.linalg.norm(relative, axis=-1)
    assert distance.min() >= 0.7 and distance.max() <= 2.5
    assert np.abs(env.velocities).max() <= 0.3


def test_same_seed_gives_identical_1000_step_trajectories():
    def run(seed):
        env = fm.batched_env(4, formation="paper-2", target="figure-eight", max_steps=300)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(99)
        trajectory = [obs]
        for _ in range(1000):
            obs, rewards, terminated, truncated, _ = env.step(rng.uniform(-5, 5, size=(4, 6, 2)))
            trajectory += [obs, rewards, terminated, truncated]
        return trajectory

    first, second, other = run(7), run(7), run(8)
    assert all(np.array_equal(a, b) for a, b in zip(first, second))
    assert not np.array_equal(first[0], other[0])


def test_reset_with_a_mask_leaves_other_envs_untouched():
    env = fm.batched_env(3, formation="paper-1")
    env.reset(seed=0)
    env.step(np.ones((3, 6, 2)))
    before = env.positions.copy()
    env.reset_envs(np.array([False, True, False]))
    np.testing.assert_array_equal(env.positions[[0, 2]], before[[0, 2]])
    assert not np.array_equal(env.positions[1], before[1])
    np.testing.assert_array_equal(env.steps, [1, 0, 1])


def test_autoreset_returns_the_new_episode_and_keeps_the_final_observation():
    env = fm.batched_env(2, formation="paper-1", max_steps=3)
    env.reset(seed=0)
    for _ in range(2):
        _, _, terminated, truncated, infos = env.step(np.zeros((2, 6, 2)))
        assert not truncated.any() and "final_observation" not in infos
    obs, _, terminated, truncated, infos = env.step(np.zeros((2, 6, 2)))
    assert truncated.all() and not terminated.any()
    np.testing.assert_array_equal(env.steps, [0, 0])
    np.testing.assert_array_equal(obs, env.observations)
    assert not np.array_equal(infos["final_observation"], obs)


def test_a_large_batch_s_final_observation_holds_the_ended_rows_and_zeros_elsewhere():
    # Large enough for lazily mapped zeros (formation_marl.planes.LAZY_ZEROS_MIN_BYTES).
    num_envs = 2048
    env = fm.batched_env(num_envs, formation="paper-1", bound=4.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    finals = []
    while len(finals) < 3:
        before = env.observations.copy()
        obs, _, terminated, truncated, infos = env.step(rng.uniform(-1.0, 1.0, size=(num_envs, 6, 2)))
        done = terminated | truncated
        if not done.any():
            continue
        final = infos["final_observation"]
        assert final.shape == obs.shape and final.dtype == obs.dtype and final.flags.writeable
        assert final.nbytes >= LAZY_ZEROS_MIN_BYTES
        assert not np.array_equal(final[done], before[done])  # the state after the last step, not before
        np.testing.assert_array_equal(final[~done], 0.0)
        finals.append((final, final[done].copy()))
    for final, rows in finals:  # each step's array is its own: later steps do not write into it
        np.testing.assert_array_equal(final[np.any(final != 0.0, axis=(1, 2))], rows)


def test_termination_when_an_agent_leaves_the_bound():
    env = fm.parallel_env(formation="paper-1", bound=5.0, action_frame="world")
    p = fm.FORMATION_PRESETS["paper-1"].desired_points()
    env.reset(options={"positions": p, "velocities": np.tile([[200.0, 0.0]], (6, 1))})
    _, _, terminated, truncated, infos = env.step({a: np.zeros(2) for a in env.agents})
    assert all(terminated.values()) and not any(truncated.values())
    assert infos["agent_0"]["termination"] == TerminationCause.OUT_OF_BOUNDS
    assert env.agents == []


def test_reward_is_zero_at_the_desired_formation_under_the_expert():
    for task in ("paper-1", "paper-2"):
        spec = fm.FORMATION_PRESETS[task]
        env = fm.batched_env(1, formation=task, target="static", dt=0.01, reward_transform="none")
        p = spec.desired_points()
        tangent = np.stack([-p[:, 1], p[:, 0]], axis=1) * spec.omega
        env.reset(options={"positions": p, "velocities": tangent})
        expert = LimitCycleExpert(env)
        _, rewards, *_ , infos = env.step(expert.act(env.observations))
        # Exact in continuous time; the sampled-data step leaves an O(dt^3) residual.
        assert np.abs(rewards).max() < 1e-8
        assert np.abs(infos["radial_error"]).max() < 1e-6


@pytest.mark.parametrize("mode", ["team", "imitation"])
def test_reward_modes(mode):
    env = fm.batched_env(2, formation="paper-1", reward=mode, reward_transform="none")
    obs, _ = env.reset(seed=1)
    expert = LimitCycleExpert(env)
    actions = expert.act(obs)
    _, rewards, *_ = env.step(actions)
    if mode == "team":
        local = fm.batched_env(2, formation="paper-1", reward="local", reward_transform="none")
        local.reset(seed=1)
        _, local_rewards, *_ = local.step(actions)
        np.testing.assert_allclose(rewards, np.repeat(local_rewards.mean(axis=1, keepdims=True), 6, axis=1))
        assert np.ptp(local_rewards) > 0
    else:
        np.testing.assert_allclose(rewards, 0.0, atol=1e-20)
        env.reset(seed=1)
        _, rewards, *_ = env.step(np.zeros((2, 6, 2)))
        np.testing.assert_allclose(rewards, -np.sum(actions**2, axis=-1))


def test_actions_are_clipped_to_the_box():
    env = fm.batched_env(1, formation="paper-1", action_frame="world", max_acceleration=2.0, dt=0.1)
    env.reset(seed=0)
    start_v = env.velocities.copy()
    env.step(np.full((1, 6, 2), 100.0))
    np.testing.assert_allclose(env.velocities - start_v, 0.2)


def test_float32_option_runs_in_float32():
    env = fm.batched_env(2, formation="paper-1", dtype="float32")
    obs, _ = env.reset(seed=0)
    obs, rewards, *_ = env.step(np.zeros((2, 6, 2), dtype=np.float32))
    assert obs.dtype == np.float32 and env.positions.dtype == np.float32


@pytest.mark.parametrize(
    "config, error, message",
    [
        (dict(bogus=1), TypeError, "unknown config key(s) ['bogus']"),
        (dict(dt=0.0), ValueError, "dt must be a finite number > 0, got 0.0"),
        (dict(dt=-0.1), ValueError, "dt must be a finite number > 0, got -0.1"),
        (dict(formation="nope"), ValueError, "formation: unknown preset 'nope'"),
        (dict(target="nope"), ValueError, "target: unknown preset 'nope'"),
        (dict(action_frame="polar"), ValueError, "action_frame must be one of ['frenet', 'world'], got 'polar'"),
        (dict(max_steps=0), ValueError, "max_steps must be >= 1, got 0"),
        (dict(spawn_radius=(0.0, 1.0)), ValueError, "spawn_radius must satisfy 0 < min <= max"),
    ],
)
def test_config_errors(config, error, message):
    with pytest.raises(error, match=re.escape(message)):
        fm.parallel_env(**config)
    with pytest.raises(error, match=re.escape(message)):
        fm.batched_env(2, **config)


def test_reset_option_errors():
    env = fm.batched_env(2, formation="paper-1")
    p = fm.FORMATION_PRESETS["paper-1"].desired_points()
    with pytest.raises(ValueError, match=re.escape("reset options['positions'] must have shape (6, 2) or (2, 6, 2), got (5, 2)")):
        env.reset(options={"positions": p[:5]})
    on_target = p.copy()
    on_target[3] = 0.0
    with pytest.raises(ValueError, match=re.escape("agent 3 (env 0) starts on the target")):
        env.reset(options={"positions": on_target})
    with pytest.warns(UserWarning, match=re.escape("ignoring unknown key(s) ['speeds']")):
        env.reset(options={"positions": p, "speeds": p})
    bad = p.copy()
    bad[0, 0] = math.nan
    with pytest.raises(ValueError, match=re.escape("reset options['positions'] must be finite")):
        env.reset(options={"positions": bad})


def test_step_action_errors():
    env = fm.batched_env(2, formation="paper-1")
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros((2, 6, 2)))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape("actions must have shape (2, 6, 2), got (6, 2)")):
        env.step(np.zeros((6, 2)))
    actions = np.zeros((2, 6, 2))
    actions[1, 4, 0] = np.inf
    with pytest.raises(ValueError, match=re.escape("action for agent_4 (env 1) must be finite")):
        env.step(actions)
