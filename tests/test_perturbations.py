"""The perturbation fields of EnvConfig, each against an independent computation: saturation,
actuator and sensing noise, observation delay and unobserved disturbances (failing agents:
tests/test_failures.py; backend agreement on every knob: tests/test_fast_path.py)."""

import math

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import formation_marl as fm
from baselines.policies import LimitCycleExpert
from formation_marl.geometry import compute_geometry, to_frenet

BACKENDS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(not fm.fused.numba_available(), reason="numba"))]


def start(num_agents=6, radius=2.0):
    """A fixed world-frame start on a circle (no random draw), velocities tangential."""
    angles = np.linspace(0.0, 2 * np.pi, num_agents, endpoint=False) + 0.1
    positions = radius * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    velocities = 0.3 * np.stack([-np.sin(angles), np.cos(angles)], axis=-1)
    return {"positions": positions, "velocities": velocities}


def rollout(env, steps, policy="expert", seed=3):
    observations, _ = env.reset(seed=seed, options=start(env.num_agents))
    expert = LimitCycleExpert(env)
    record = [observations.copy()]
    states = [np.concatenate([env.positions, env.velocities], axis=-1)]
    for _ in range(steps):
        actions = expert.act(observations) if policy == "expert" else np.zeros((env.num_envs, env.num_agents, 2))
        observations, *_ = env.step(actions)
        record.append(observations.copy())
        states.append(np.concatenate([env.positions, env.velocities], axis=-1))
    return np.stack(record), np.stack(states)


@pytest.mark.parametrize("backend", BACKENDS)
def test_zero_noise_and_delay_are_bit_exact_with_the_nominal_env(backend):
    nominal = rollout(fm.batched_env(2, backend=backend), 30)
    off = rollout(fm.batched_env(2, backend=backend, observation_noise=0.0, action_noise=0, observation_delay=0,
                                 disturbance=None, agent_failures=[]), 30)  # fmt: skip
    for first, second in zip(nominal, off):
        np.testing.assert_array_equal(first, second)


@pytest.mark.parametrize("backend", BACKENDS)
def test_per_agent_saturation_caps_exactly_those_agents(backend):
    limits = [0.3, 0.5, 1.0, 20.0, 20.0, 0.7]
    env = fm.batched_env(1, backend=backend, max_acceleration=limits, action_frame="world")
    env.reset(options=start())
    before = env.velocities.copy()
    actions = np.tile([[15.0, -15.0]], (1, 6, 1))
    env.step(actions)
    expected = np.minimum(np.array(limits), 15.0)[:, None] * np.array([1.0, -1.0])
    np.testing.assert_allclose((env.velocities - before)[0] / env.config.dt, expected, rtol=1e-12)
    parallel = fm.parallel_env(max_acceleration=limits)
    assert [parallel.action_space(agent).high.tolist() for agent in parallel.possible_agents] == [
        [float(np.float32(limit))] * 2 for limit in limits
    ]


@pytest.mark.parametrize("backend", BACKENDS)
def test_action_noise_has_the_configured_standard_deviation(backend):
    sigma, count = 0.4, 4000
    env = fm.batched_env(count, backend=backend, action_noise=sigma, action_frame="world")
    env.reset(seed=0, options=start())
    before = env.velocities.copy()
    env.step(np.zeros((count, 6, 2)))
    executed = (env.velocities - before) / env.config.dt
    assert abs(executed.mean()) < 4 * sigma / math.sqrt(executed.size)
    assert executed.std() == pytest.approx(sigma, rel=0.02)


@pytest.mark.parametrize("backend", BACKENDS)
def test_observation_noise_has_the_configured_standard_deviation(backend):
    # Far from the target a measurement error moves the distance by its radial component
    # and the successor's offset by the difference of two independent errors.
    sigma, count, radius = 0.01, 3000, 40.0
    env = fm.batched_env(count, backend=backend, observation_noise=sigma, spawn_radius=(0.5, 3.0))
    observations, _ = env.reset(seed=1, options=start(radius=radius))
    layout = env.layout
    truth = compute_geometry(env.positions, env.velocities, *env.target_state[:2])
    distance_error = layout.get(observations, "target_distance") - truth.distance
    assert abs(distance_error.mean()) < 4 * sigma / math.sqrt(distance_error.size)
    assert distance_error.std() == pytest.approx(sigma, rel=0.03)
    offset = np.roll(truth.relative_position, -1, axis=1) - truth.relative_position
    offset_error = layout.get(observations, "next_position") - to_frenet(offset, truth.heading)
    assert offset_error.std() == pytest.approx(sigma * math.sqrt(2.0), rel=0.03)
    # The derived fields follow the noisy measurements: the radial error is ρ - R of the measured ρ.
    np.testing.assert_allclose(
        layout.get(observations, "radial_error"),
        layout.get(observations, "target_distance") - layout.get(observations, "desired_radius"),
        atol=1e-12,
    )
    # The state itself is not perturbed by sensing.
    np.testing.assert_array_equal(env.positions, np.broadcast_to(start(radius=radius)["positions"], env.positions.shape))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("noise", [0.0, 0.05])
@pytest.mark.parametrize("delay", [1, 4])
def test_delayed_observation_equals_the_clean_one_k_steps_back_in_a_twin(backend, delay, noise):
    steps, max_steps = 25, 12  # crosses an auto-reset
    config = dict(backend=backend, observation_noise=noise, max_steps=max_steps, formation="paper-2")
    delayed_env = fm.batched_env(2, observation_delay=delay, **config)
    twin = fm.batched_env(2, **config)
    delayed, _ = delayed_env.reset(seed=5, options=start())
    clean, _ = twin.reset(seed=5, options=start())
    history = [clean.copy()]
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(delayed, clean)
    for step in range(1, steps + 1):
        actions = rng.uniform(-1, 1, size=(2, 6, 2))
        delayed, *_ = delayed_env.step(actions)
        clean, *_ = twin.step(actions)
        history.append(clean.copy())
        episode_step = step % max_steps
        # The first k steps of an episode repeat its start's observation.
        back = step - min(delay, episode_step)
        np.testing.assert_array_equal(delayed, history[back], err_msg=f"step {step}")
        np.testing.assert_array_equal(delayed_env.positions, twin.positions)


@pytest.mark.parametrize("backend", BACKENDS)
def test_returned_observations_are_never_written_afterwards(backend):
    # The delay ring holds the arrays themselves (no copies): an array it has returned must
    # leave it, through steps, auto-resets, partial and full resets.
    env = fm.batched_env(3, backend=backend, observation_delay=2, observation_noise=0.02, max_steps=7)
    held = [env.reset(seed=1)[0]]
    copies = [held[0].copy()]
    rng = np.random.default_rng(1)
    for step in range(30):
        held.append(env.step(rng.uniform(-1, 1, size=(3, 6, 2)))[0])
        copies.append(held[-1].copy())
        if step == 10:
            env.reset_envs(np.array([True, False, True]))
        if step == 20:
            env.reset(seed=2)
    assert len({id(array) for array in held}) == len(held)
    for step, (array, copy) in enumerate(zip(held, copies)):
        np.testing.assert_array_equal(array, copy, err_msg=f"step {step}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_constant_disturbance_adds_a_t_to_the_velocities_under_zero_action(backend):
    wind = np.array([0.3, -0.2])
    env = fm.batched_env(2, backend=backend, disturbance={"kind": "constant", "acceleration": wind.tolist()})
    observations, states = rollout(env, 40, policy="zero")
    times = np.arange(41) * env.config.dt
    v0, p0 = states[0, ..., 2:], states[0, ..., :2]
    np.testing.assert_allclose(states[..., 2:], v0 + times[:, None, None, None] * wind, rtol=0, atol=1e-12)
    expected_positions = p0 + times[:, None, None, None] * v0 + 0.5 * times[:, None, None, None] ** 2 * wind
    np.testing.assert_allclose(states[..., :2], expected_positions, rtol=0, atol=1e-12)
    # The agents do not observe it: no observation field carries the disturbance.
    nominal, _ = rollout(fm.batched_env(2, backend=backend), 0, policy="zero")
    np.testing.assert_array_equal(observations[0], nominal[0])


def test_per_agent_constant_disturbance():
    wind = np.arange(12.0).reshape(6, 2) / 10
    env = fm.batched_env(1, disturbance={"kind": "constant", "acceleration": wind.tolist()})
    _, states = rollout(env, 10, policy="zero")
    np.testing.assert_allclose(states[-1, 0, :, 2:] - states[0, 0, :, 2:], 10 * env.config.dt * wind, atol=1e-12)


@pytest.mark.parametrize("per_agent", [False, True])
def test_gusts_are_an_ornstein_uhlenbeck_process_of_the_configured_scale(per_agent):
    scale, tau, count, steps = 0.5, 0.4, 1500, 30
    env = fm.batched_env(
        count, disturbance={"kind": "gusts", "scale": scale, "correlation_time": tau, "per_agent": per_agent},
        action_frame="world",
    )  # fmt: skip
    _, states = rollout(env, steps, policy="zero")
    gusts = np.diff(states[..., 2:], axis=0) / env.config.dt  # (T, B, N, 2): the held disturbance
    assert gusts.std() == pytest.approx(scale, rel=0.03)
    lag = np.exp(-env.config.dt / tau)
    correlation = (gusts[1:] * gusts[:-1]).mean() / gusts.var()
    assert correlation == pytest.approx(lag, abs=0.02)
    spread_over_agents = gusts.std(axis=2).max()
    if per_agent:
        assert spread_over_agents > 0.1
    else:
        assert spread_over_agents < 1e-12  # one wind field per environment


@pytest.mark.parametrize(
    "config",
    [
        dict(observation_noise=0.05, observation_delay=2),
        dict(action_noise=0.3, disturbance={"kind": "gusts", "scale": 0.2, "correlation_time": 1.0}),
    ],
)
def test_same_seed_same_run_and_state_resumes_bit_for_bit(config):
    first = rollout(fm.batched_env(2, max_steps=15, **config), 30, seed=9)
    second = rollout(fm.batched_env(2, max_steps=15, **config), 30, seed=9)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)
    env = fm.batched_env(2, max_steps=15, **config)
    env.reset(seed=4)
    zeros = np.zeros((2, 6, 2))
    for _ in range(7):
        env.step(zeros)
    saved = env.get_state()
    resumed = fm.batched_env(2, max_steps=15, **config)
    resumed.set_state(saved)
    for _ in range(12):
        expected = env.step(zeros)[0]
        np.testing.assert_array_equal(resumed.step(zeros)[0], expected)


@pytest.mark.parametrize(
    "config",
    [
        dict(max_acceleration=[0.5, 1, 1, 2, 2, 3], observation_noise=0.05),
        dict(observation_delay=3, action_noise=0.1, disturbance={"kind": "constant", "acceleration": [0.1, 0.0]}),
    ],
)
def test_pettingzoo_api_with_perturbations(config):
    parallel_api_test(fm.parallel_env(**config), num_cycles=40)


def test_the_expert_runs_unchanged_on_perturbed_observations():
    env = fm.parallel_env(observation_noise=0.02, observation_delay=2, max_acceleration=[1, 2, 3, 1, 2, 3])
    observations, _ = env.reset(seed=0)
    expert = LimitCycleExpert(env)
    for _ in range(5):
        observations, *_ = env.step(expert.act(observations))
    assert set(observations) == set(env.possible_agents)


BAD = [
    (dict(observation_noise=-0.1), ValueError, "observation_noise must be a finite number >= 0, got -0.1"),
    (dict(action_noise=-1), ValueError, "action_noise must be a finite number >= 0, got -1.0"),
    (dict(action_noise="0.1"), TypeError, "action_noise must be a number, got '0.1'"),
    (dict(observation_delay=-1), ValueError, "observation_delay must be in [0, max_steps=1000), got -1"),
    (dict(observation_delay=50, max_steps=50), ValueError, "observation_delay must be in [0, max_steps=50), got 50"),
    (dict(observation_delay=1.5), TypeError, "observation_delay must be an integer number of steps, got 1.5"),
    (dict(max_acceleration=[1.0, 2.0]), ValueError, "one per agent (length 6), got shape (2,)"),
    (dict(max_acceleration=[1, 1, 1, 1, 1, -1]), ValueError, "max_acceleration[5] (agent_5) must be a finite number > 0, got -1.0"),
    (dict(disturbance={"kind": "tornado"}), ValueError, "disturbance['kind'] must be one of ['constant', 'gusts'], got 'tornado'"),
    (dict(disturbance={"kind": "constant", "acceleration": [1, 2, 3]}), ValueError, "disturbance['acceleration'] must have shape (2,) or (6, 2), got (3,)"),
    (dict(disturbance={"kind": "gusts", "scale": -1, "correlation_time": 1}), ValueError, "disturbance['scale'] must be a finite number >= 0, got -1"),
    (dict(disturbance={"kind": "gusts", "scale": 1, "correlation_time": 0}), ValueError, "disturbance['correlation_time'] must be a finite number > 0, got 0.0"),
    (dict(disturbance={"kind": "gusts", "scale": 1, "correlation_time": 1, "tau": 2}), ValueError, "unknown key(s) ['tau']"),
    (dict(disturbance=[0.1, 0.2]), TypeError, "disturbance must be None or a dict with a 'kind', got [0.1, 0.2]"),
    (dict(agent_failures=[(1.0, 6)]), ValueError, "agent_failures: unknown agent 6 in (1.0, 6); agents are 0..5"),
    (dict(agent_failures=[(1.0, i) for i in range(6)]), ValueError, "agent_failures: every agent fails"),
    (dict(agent_failures=[(1.0, 2), (2.0, 2)]), ValueError, "agent_failures: agent(s) [2] fail more than once"),
    (dict(agent_failures=[(-1.0, 2)]), ValueError, "the time of (-1.0, 2) must be a finite number > 0, got -1.0"),
    (dict(agent_failures=[(1.0, "agent_2")]), TypeError, "the agent of (1.0, 'agent_2') must be an integer index"),
    (dict(failed_agents="explode"), ValueError, "failed_agents must be one of ['vanish', 'drift'], got 'explode'"),
]


@pytest.mark.parametrize("config, error, message", BAD)
def test_bad_perturbations_are_refused_naming_field_and_value(config, error, message):
    with pytest.raises(error) as raised:
        fm.parallel_env(**config)
    assert message in str(raised.value)


def test_config_round_trips_through_to_dict():
    config = fm.EnvConfig(
        max_acceleration=[1, 2, 3, 4, 5, 6], observation_noise=0.1, observation_delay=2,
        disturbance={"kind": "gusts", "scale": 0.2, "correlation_time": 1.0}, agent_failures=[(2.0, 1)],
        failed_agents="drift",
    )  # fmt: skip
    values = config.to_dict()
    values["formation"] = "paper-1"
    assert fm.EnvConfig.from_kwargs(values) == config
