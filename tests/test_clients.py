"""The env under the client code its users run first: PettingZoo's test utilities,
SuperSuit's wrappers and SB3 through them (PettingZoo's SB3 tutorial), pickling and copying.
Each recipe of docs/clients.md is one of these tests; TorchRL's wrapper is in
tests/test_torchrl.py, RLlib's in tests/test_rllib.py."""

from __future__ import annotations

import copy
import pickle
import re
import warnings
from pathlib import Path

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test
from pettingzoo.test.state_test import state_test

import formation_marl as fm
from eval.suite import SUITES, get_task
from formation_marl.pettingzoo_env import TerminationCause

ss = pytest.importorskip("supersuit", reason="supersuit is not installed (pip install -e '.[dev]')")

TASK_IDS = [fm.task_id(name) for name in fm.PAPER_TASKS]
CHALLENGE_CONFIGS = {task_id: get_task(task_id).config for task_id in SUITES["challenge"]}
FAILURES = CHALLENGE_CONFIGS["challenge-failures-v1"]
# The failure track's agents fail at t = 10, step 200 at dt = 0.05: a horizon just past it.
FAILURE_STEP = 200
FAILURE_HORIZON = 210
FAILURE_AGENTS = fm.parallel_env(**FAILURES).max_num_agents  # 8
FAILED = [index for _, index in FAILURES["agent_failures"]]  # 2 and 5


def failure_track(**config):
    return fm.parallel_env(**{**FAILURES, "max_steps": FAILURE_HORIZON, **config})


def zero_actions(env):
    return {agent: np.zeros(2) for agent in env.agents}


# ---------------------------------------------------------------------------- PettingZoo's utilities
def test_max_cycles_test_runs_on_the_package():
    # PettingZoo's check calls mod.parallel_env(max_cycles=4) and mod.env(max_cycles=4).
    max_cycles_test(fm)


@pytest.mark.parametrize("task", TASK_IDS)
def test_pettingzoo_make_takes_max_cycles_as_the_episode_length(task):
    env = pettingzoo.make("parallel", task, max_cycles=12)
    assert env.unwrapped.config.max_steps == 12
    env.reset(seed=0)
    for step in range(1, 13):
        _, _, terminations, truncations, _ = env.step(zero_actions(env))
        assert all(truncations.values()) == (step == 12) and not any(terminations.values())
    assert env.agents == []


def test_max_cycles_and_max_steps_must_agree():
    assert fm.parallel_env(max_cycles=30, max_steps=30).config.max_steps == 30
    with pytest.raises(ValueError, match=re.escape(
            "max_cycles=30 and max_steps=40 disagree: max_cycles is PettingZoo's name for max_steps, give one of them")):
        fm.parallel_env(max_cycles=30, max_steps=40)
    with pytest.raises(ValueError, match="max_cycles=5 and max_steps=6 disagree"):
        fm.env(max_cycles=5, max_steps=6)
    with pytest.raises(ValueError, match=re.escape("max_steps must be >= 1, got 0")):
        fm.parallel_env(max_cycles=0)


@pytest.mark.parametrize("config_id", ["challenge-failures-v1", "challenge-combined-v1", "challenge-gusts-v1"])
def test_parallel_api_test_on_challenge_tracks(config_id):
    config = {**CHALLENGE_CONFIGS[config_id], "max_steps": FAILURE_HORIZON}
    parallel_api_test(fm.parallel_env(**config), num_cycles=FAILURE_HORIZON + 5)
    api_test(fm.env(**config), num_cycles=FAILURE_HORIZON + 5)


# state_test warns that the state's box is unbounded: a failed agent that drifts has no bound.
@pytest.mark.filterwarnings("ignore:Environment's m:UserWarning")
def test_parallel_seed_test_and_state_test():
    parallel_seed_test(lambda: fm.parallel_env(**{**FAILURES, "max_steps": 40}))
    state_test(fm.env(max_steps=20), fm.parallel_env(max_steps=20), num_cycles=25)


def test_render_test_in_every_render_mode():
    # render_test makes the env in each mode of metadata["render_modes"] and checks each frame.
    render_test(lambda render_mode: fm.env(render_mode=render_mode, max_steps=20))


def test_reset_takes_pettingzoo_tests_options_without_warning():
    env = fm.parallel_env()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset(seed=0, options={"options": 1})
    with pytest.warns(UserWarning, match=re.escape("ignoring unknown key(s) ['position']")):
        env.reset(options={"position": np.ones((6, 2))})


# ---------------------------------------------------------------------------- episode end, before reset
def test_a_step_after_the_end_answers_empty_dicts_and_changes_nothing():
    env = fm.parallel_env(max_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        env.step(zero_actions(env))
    state, time = env.state(), env.time
    assert env.step({}) == ({}, {}, {}, {}, {})
    with pytest.warns(UserWarning, match=re.escape("step() after the episode's end ignores the actions for ['agent_0']")):
        assert env.step({"agent_0": np.zeros(2)}) == ({}, {}, {}, {}, {})
    np.testing.assert_array_equal(env.state(), state)
    assert env.time == time and env.agents == []
    observations, _ = env.reset(seed=0)
    assert set(observations) == set(env.possible_agents)


def test_step_and_state_before_the_first_reset_say_so():
    env = fm.parallel_env()
    with pytest.raises(RuntimeError, match=re.escape("step() was called before reset(): call reset() first")):
        env.step({agent: np.zeros(2) for agent in env.possible_agents})
    with pytest.raises(RuntimeError, match=re.escape("state() was called before reset(): call reset() first")):
        env.state()


def test_parallel_env_has_the_space_dicts_and_a_shared_generator():
    env = fm.parallel_env(max_acceleration=[1, 2, 3, 4, 5, 6])
    assert env.observation_spaces == {agent: env.observation_space(agent) for agent in env.possible_agents}
    assert env.action_spaces == {agent: env.action_space(agent) for agent in env.possible_agents}
    assert env.action_spaces["agent_2"].high.tolist() == [3.0, 3.0]
    twin = fm.parallel_env()
    env.reset(seed=4)
    twin.reset(seed=4)
    assert env.np_random is env.simulator.rng
    # reset(seed=...) reseeds the generator that wrappers draw from.
    assert env.np_random.integers(1 << 30) == twin.np_random.integers(1 << 30)


# ---------------------------------------------------------------------------- the bounded observation box
def test_observation_box_is_finite_with_a_positive_width_and_follows_the_config():
    env = fm.parallel_env()
    box = env.observation_space("agent_0")
    assert np.isfinite(box.low).all() and np.isfinite(box.high).all() and (box.high > box.low).all()
    envelope, layout = env.envelope, env.layout
    # The defaults: A = 20√2, v0 = 0.5√2, bound 50, dt 0.05 (docs/clients.md).
    acceleration = 20 * np.sqrt(2)
    speed = np.sqrt(0.5 + 4 * acceleration * (50 + acceleration * 0.05**2 / 8)) + acceleration * 0.05
    assert envelope.speed == pytest.approx(speed, rel=1e-12)
    assert envelope.distance == pytest.approx(50 + speed * 0.05, rel=1e-12)
    assert (round(envelope.speed, 1), round(envelope.distance, 1)) == (76.6, 53.8)  # docs/clients.md
    assert box.high[layout["target_distance"]].item() == pytest.approx(envelope.distance)
    assert box.high[layout["angular_rate"]].item() == pytest.approx(np.pi / 0.05)
    wider = fm.parallel_env(bound=80.0).observation_space("agent_0")
    assert wider.high[layout["target_distance"]] > box.high[layout["target_distance"]]
    assert fm.parallel_env(dtype="float32").observation_space("agent_0").dtype == np.float32
    world = fm.parallel_env(action_frame="world")
    heading = world.layout["world_heading"]
    assert world.observation_space("agent_0").high[heading].tolist() == [1.0, 1.0]


def test_the_bounds_table_of_the_docs_names_every_field():
    text = (Path(__file__).resolve().parents[1] / "docs" / "clients.md").read_text(encoding="utf-8")
    table = text.split("| fields | bound |", 1)[1].split("\n\n", 1)[0]
    documented = set(re.findall(r"`([a-z_]+)`", "\n".join(line.split("|")[1] for line in table.splitlines()[2:])))
    layout = fm.parallel_env(action_frame="world").layout
    assert documented == {name for name, _, _ in layout.fields}


# The fields whose bounds are physical (the angular rates grow without limit near the target).
PHYSICAL_FIELDS = ("target_distance", "target_velocity", "target_acceleration", "next_position", "next_velocity",
                   "prev_position", "prev_velocity", "desired_radius", "desired_gap_next", "desired_gap_prev",
                   "desired_rate", "gap_next", "gap_prev", "radial_error")
ROLLOUT_CONFIGS = {
    "paper-2": {"formation": "paper-2", "target": "figure-eight"},
    "world-frame": {"formation": "paper-3", "target": "circle", "action_frame": "world"},
    **{task_id: CHALLENGE_CONFIGS[task_id] for task_id in (
        "challenge-failures-v1", "challenge-wind-v1", "challenge-actuator-noise-v1", "challenge-delay-5-v1",
        "challenge-saturation-mixed-v1")},
}


@pytest.mark.parametrize("name", list(ROLLOUT_CONFIGS))
def test_physical_bounds_hold_before_the_clip_over_rollouts_that_leave_the_bound(name):
    # Bang-bang actions at the limit drive agents out of a small bound: every episode ends at
    # the bound, where the envelope's margin for the last step is needed.
    config = {**ROLLOUT_CONFIGS[name], "bound": 6.0, "max_steps": 400}
    # The physics' envelope, before the float32 rounding of the handed-out observations.
    box = fm.parallel_env(**config, space_dtype="float64").observation_space("agent_0")
    layout = fm.parallel_env(**config).layout
    columns = np.concatenate([np.arange(layout.size)[layout[field]] for field in PHYSICAL_FIELDS])
    simulator = fm.batched_env(16, **config)
    observations, _ = simulator.reset(seed=3)
    rng = np.random.default_rng(5)
    limit = simulator.config.acceleration_limits[None, :, None]
    largest_distance, terminated_count = 0.0, 0
    for _ in range(400):
        actions = limit * rng.choice([-1.0, 1.0], size=observations.shape[:2] + (2,))
        observations, _, terminated, _, infos = simulator.step(actions)
        for batch in (observations, infos.get("final_observation", observations)):
            values = batch[..., columns]
            assert (values >= box.low[columns]).all() and (values <= box.high[columns]).all()
            largest_distance = max(largest_distance, float(batch[..., layout["target_distance"]].max()))
        terminated_count += int(terminated.sum())
    assert terminated_count > 16
    if not simulator.config.observation_delay:  # a delayed agent sees where it was, inside
        assert largest_distance > 6.0  # the last step's overshoot, inside the envelope


@pytest.mark.parametrize("config_id", ["challenge-sensing-noise-high-v1", "challenge-gusts-v1", "challenge-combined-v1"])
def test_every_observation_is_in_the_box_and_the_clip_acts_only_outside_it(config_id):
    config = {**CHALLENGE_CONFIGS[config_id], "max_steps": 150}
    env = fm.parallel_env(**config)
    twin = fm.batched_env(1, **config)
    box = env.observation_space("agent_0")
    simulator_box = fm.parallel_env(**config, space_dtype="float64").observation_space("agent_0")
    observations, _ = env.reset(seed=2)
    raw, _ = twin.reset(seed=2)
    rng = np.random.default_rng(0)
    while env.agents:
        rows = np.stack([observations[agent] for agent in env.agents])
        assert all(box.contains(observations[agent]) for agent in env.agents)
        # Clipped in the simulator's float64, then rounded once to the box's float32.
        np.testing.assert_array_equal(rows, np.clip(raw[0][[env.possible_agents.index(a) for a in env.agents]],
                                                    simulator_box.low, simulator_box.high).astype(box.dtype))
        actions = rng.uniform(-1.5, 1.5, size=(len(env.possible_agents), 2))
        observations, *_ = env.step({agent: actions[i] for i, agent in enumerate(env.possible_agents)
                                     if agent in env.agents})
        raw, *_ = twin.step(actions[None])


def test_a_start_outside_the_envelope_is_clipped_into_the_box():
    env = fm.parallel_env()
    box = env.observation_space("agent_0")
    positions = fm.FORMATION_PRESETS["paper-1"].desired_points()
    positions[0] = [500.0, 0.0]
    velocities = np.zeros((6, 2))
    velocities[1] = [0.0, 1e4]
    observations, _ = env.reset(options={"positions": positions, "velocities": velocities})
    assert all(box.contains(observation) for observation in observations.values())
    assert observations["agent_0"][env.layout["target_distance"]].item() == box.high[env.layout["target_distance"]]


# ---------------------------------------------------------------------------- SuperSuit
def test_normalize_obs_maps_the_box_to_the_unit_interval():
    env = ss.normalize_obs_v0(fm.parallel_env(max_steps=30), env_min=-1.0, env_max=1.0)
    parallel_api_test(env, num_cycles=40)
    observations, _ = env.reset(seed=0)
    for observation in observations.values():
        assert (np.abs(observation) <= 1.0).all()


@pytest.mark.parametrize("wrap", [
    lambda env: ss.frame_skip_v0(env, 3),
    lambda env: ss.frame_stack_v2(env, 4),
    lambda env: ss.dtype_v0(env, np.float32),
    lambda env: ss.clip_actions_v0(env),
    lambda env: ss.sticky_actions_v0(env, 0.25),
    lambda env: ss.delay_observations_v0(env, 2),
    lambda env: ss.black_death_v3(env),
], ids=["frame_skip", "frame_stack", "dtype", "clip_actions", "sticky_actions", "delay_observations", "black_death"])
def test_supersuit_wrappers_pass_parallel_api_test(wrap):
    parallel_api_test(wrap(fm.parallel_env(max_steps=30)), num_cycles=70)


def test_frame_skip_on_the_parallel_env_draws_from_the_seeded_generator():
    def episode(seed):
        env = ss.frame_skip_v0(fm.parallel_env(max_steps=60), (1, 4))
        observations, _ = env.reset(seed=seed)
        trace = [observations["agent_0"]]
        while env.agents:
            observations, *_ = env.step(zero_actions(env))
            trace.append(observations.get("agent_0", trace[-1]))
        return np.stack(trace), env.unwrapped.time

    first, second = episode(1), episode(1)
    np.testing.assert_array_equal(first[0], second[0])
    assert first[1] == pytest.approx(60 * 0.05)  # the skips add up to the whole episode
    assert len(first[0]) < 60  # and each step skipped more than one frame on average


def test_black_death_runs_the_failure_track_through_its_end_and_the_next_episode():
    env = ss.black_death_v3(failure_track())
    parallel_api_test(env, num_cycles=FAILURE_HORIZON + 5)
    observations, _ = env.reset(seed=0)
    failed = {f"agent_{index}" for index in FAILED}
    for step in range(1, FAILURE_HORIZON + 1):
        observations, rewards, terminations, truncations, infos = env.step(zero_actions(env))
        if step == FAILURE_STEP:
            assert {agent for agent in failed if infos[agent]["termination"] == TerminationCause.FAILED} == failed
        if step > FAILURE_STEP:
            for agent in failed:
                assert not observations[agent].any() and rewards[agent] == 0.0
    assert env.unwrapped.agents == [], "the env's episode is over"
    if env.agents:
        # SuperSuit 3.11 reports the end one step late: the env answers that step with empty
        # dicts, and the wrapper ends the episode on zeros.
        observations, rewards, terminations, _, _ = env.step(zero_actions(env))
        assert all(terminations.values()) and not any(rewards.values()) and env.agents == []
    observations, _ = env.reset(seed=1)
    assert all(observations[agent].any() for agent in env.possible_agents)


def sb3_vec_env(parallel, copies: int, num_cpus: int, seed: int = 0):
    """PettingZoo's SB3 tutorial: agents as rows of a vec env, ``copies`` envs side by side.

    The copies are pickled copies of one env, and SuperSuit's SB3 wrapper has no ``seed()``:
    the concatenated env under it seeds copy ``i`` with ``seed + i``."""
    vec_env = ss.pettingzoo_env_to_vec_env_v1(parallel)
    vec_env = ss.concat_vec_envs_v1(vec_env, copies, num_cpus=num_cpus, base_class="stable_baselines3")
    vec_env.venv.reset(seed=seed)
    return vec_env


@pytest.mark.parametrize("num_cpus", [0, 2], ids=["in-process", "subprocesses"])
def test_concat_vec_envs_steps_the_failure_track_across_episode_ends(num_cpus):
    vec_env = sb3_vec_env(ss.black_death_v3(failure_track()), copies=2, num_cpus=num_cpus)
    rows = 2 * FAILURE_AGENTS
    try:
        observations = vec_env.reset()
        assert observations.shape == (rows, vec_env.observation_space.shape[0])
        assert not np.array_equal(observations[:FAILURE_AGENTS], observations[FAILURE_AGENTS:]), \
            "each copy starts its own episode"
        failed_rows = FAILED + [FAILURE_AGENTS + index for index in FAILED]
        ends = 0
        for step in range(1, 2 * (FAILURE_HORIZON + 1) + 1):
            observations, rewards, dones, infos = vec_env.step(np.zeros((rows, 2), dtype=np.float32))
            assert np.isfinite(observations).all() and np.isfinite(rewards).all()
            if FAILURE_STEP < step <= FAILURE_HORIZON:
                assert not observations[failed_rows].any() and not rewards[failed_rows].any()
            if dones.all():
                ends += 1
                assert all("terminal_observation" in info for info in infos)
                assert observations[failed_rows].any(), "the next episode starts every agent"
        assert ends == 2
    finally:
        vec_env.close()


@pytest.mark.parametrize("num_cpus", [0, 2], ids=["in-process", "subprocesses"])
def test_sb3_ppo_learns_through_supersuit_across_episode_ends(num_cpus):
    from stable_baselines3 import PPO

    vec_env = sb3_vec_env(ss.black_death_v3(failure_track()), copies=2, num_cpus=num_cpus)
    try:
        model = PPO("MlpPolicy", vec_env, n_steps=FAILURE_HORIZON + 20, batch_size=230, n_epochs=1,
                    policy_kwargs={"net_arch": [16]}, device="cpu")
        rows = 2 * FAILURE_AGENTS
        model.learn(total_timesteps=rows * (FAILURE_HORIZON + 20))
        assert model.num_timesteps == rows * (FAILURE_HORIZON + 20)
        # The rollout crossed the episode's end: the next episode starts inside it.
        assert model.rollout_buffer.episode_starts[1:].all(axis=1).any()
        actions, _ = model.predict(vec_env.reset(), deterministic=True)
        assert actions.shape == (rows, 2) and np.isfinite(actions).all()
    finally:
        vec_env.close()


def test_sb3_ppo_on_the_nominal_env_without_black_death():
    from stable_baselines3 import PPO

    vec_env = sb3_vec_env(fm.parallel_env(max_steps=25), copies=2, num_cpus=0)
    model = PPO("MlpPolicy", vec_env, n_steps=32, batch_size=96, n_epochs=1, policy_kwargs={"net_arch": [16]},
                device="cpu")
    model.learn(total_timesteps=12 * 64)
    assert model.num_timesteps == 12 * 64
    assert model.rollout_buffer.episode_starts[1:].all(axis=1).any()


# ---------------------------------------------------------------------------- pickling, copying, render(mode)
@pytest.mark.parametrize("duplicate", [lambda env: pickle.loads(pickle.dumps(env)), copy.deepcopy],
                         ids=["pickle", "deepcopy"])
def test_an_env_that_rendered_pickles_and_the_copy_goes_on_alike(duplicate):
    env = fm.parallel_env(render_mode="rgb_array", max_steps=20)
    env.reset(seed=0)
    for _ in range(3):
        env.step(zero_actions(env))
    frame = env.render()
    twin = duplicate(env)
    np.testing.assert_array_equal(twin.render(), frame)
    actions = {agent: np.array([1.0, -0.5]) for agent in env.agents}
    expected, twin_result = env.step(actions), twin.step(actions)
    for part, twin_part in zip(expected, twin_result):
        assert part.keys() == twin_part.keys()
    for agent in env.agents:
        np.testing.assert_array_equal(expected[0][agent], twin_result[0][agent])
    np.testing.assert_array_equal(twin.render(), env.render())
    env.close()
    twin.close()


def test_the_aec_view_that_rendered_deep_copies():
    env = fm.env(render_mode="rgb_array", max_steps=20)
    env.reset(seed=0)
    env.render()
    twin = copy.deepcopy(env)
    assert twin.render().shape == env.render().shape


def test_render_takes_the_mode_that_clients_pass():
    env = fm.parallel_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    np.testing.assert_array_equal(env.render(None), frame)
    np.testing.assert_array_equal(env.render("rgb_array"), frame)
    with pytest.raises(ValueError, match=re.escape(
            "render(mode='human'): this env renders in render_mode='rgb_array', set when it is made "
            "(parallel_env(render_mode='human'))")):
        env.render("human")


def test_actions_for_failed_agents_are_ignored_and_unknown_agents_refused():
    # TorchRL's wrapper sends an action for every agent of its groups, failed ones included.
    every, running = failure_track(), failure_track()
    every.reset(seed=0)
    running.reset(seed=0)
    for _ in range(FAILURE_STEP + 3):
        pushed = {agent: np.array([0.05, -0.02]) for agent in every.possible_agents}
        first = every.step(pushed)
        second = running.step({agent: pushed[agent] for agent in running.agents})
        for part, twin in zip(first, second):
            assert part.keys() == twin.keys()
        for agent in first[0]:
            np.testing.assert_array_equal(first[0][agent], second[0][agent])
    assert len(every.agents) == FAILURE_AGENTS - len(FAILED)
    np.testing.assert_array_equal(every.state(), running.state())
    with pytest.raises(ValueError, match=re.escape("actions given for unknown agent(s) ['agent_99']")):
        every.step({**zero_actions(every), "agent_99": np.zeros(2)})


def test_pad_action_space_gives_heterogeneous_saturation_one_box_and_the_env_clips_each_agent():
    config = {**CHALLENGE_CONFIGS["challenge-saturation-mixed-v1"], "max_steps": 20}
    limits = fm.parallel_env(**config).config.acceleration_limits
    with pytest.raises(AssertionError, match="action spaces not consistent"):
        ss.pettingzoo_env_to_vec_env_v1(fm.parallel_env(**config))
    padded = ss.pad_action_space_v0(fm.parallel_env(**config))
    parallel_api_test(padded, num_cycles=25)
    assert all(padded.action_space(agent).high.tolist() == [limits.max()] * 2 for agent in padded.possible_agents)
    vec_env = ss.pettingzoo_env_to_vec_env_v1(padded)
    vec_env.reset(seed=0)
    own = fm.parallel_env(**config)
    own.reset(seed=0)
    observations, *_ = vec_env.step(np.full((len(limits), 2), limits.max()))
    expected, *_ = own.step({agent: np.full(2, limit) for agent, limit in zip(own.possible_agents, limits)})
    np.testing.assert_array_equal(observations, np.stack([expected[agent] for agent in own.possible_agents]))
