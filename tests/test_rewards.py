"""Reward values away from the formation, against a hand-written copy of the formula of
docs/environment.md (## Rewards):

    r_i = −( radial_weight · e_ρ² + gap_weight · (e_g² + e_g⁻²)/2 + rate_weight · e_ω²
             + effort_weight · |u_i − (a0 − Ω² p̄_i)|² )

with the errors of the state after the step and the excess effort at the step's start;
``team`` is the mean over agents, ``imitation`` is ``−|u_i − u_i^expert|²``. That is the
reward with ``reward_transform="none"`` (``-c``); the default ``log`` reward is
``−log(1 + c / reward_log_floor²)`` of the same cost ``c``. The reference
below integrates the double integrator, evaluates the target and measures ρ, the gaps and
the rates itself; the expert comes from ``tests/helpers.py`` (the paper's world-frame law).
"""

import dataclasses
import math

import numpy as np
import pettingzoo
import pytest

import formation_marl as fm
from eval.suite import UnknownTaskError, get_task
from formation_marl.spec import FormationSpec
from tests.helpers import paper_world_frame_control

TWO_PI = 2.0 * math.pi
# Unequal radii and gaps, Ω away from 0 and 1: a swapped R and d, a wrong neighbour or a
# dropped Ω term changes the value.
SPEC = FormationSpec(R=[1.0, 1.6, 0.7, 1.2], d=[1.0, 2.1, 1.4, TWO_PI - 4.5], omega=0.7)
# A moving target with a non-zero acceleration, evaluated by hand below.
CENTER, RADIUS, RATE, PHASE = np.array([0.3, -0.2]), 0.8, 0.5, 0.4
# Near the ring about the target's start, in counter-clockwise order, but off every radius,
# gap and rate.
RELATIVE_START = np.array([[1.3, 0.2], [0.4, 1.1], [-1.2, 0.5], [0.3, -0.9]])
VELOCITIES = np.array([[0.1, 0.6], [-0.7, 0.2], [-0.3, -0.8], [0.9, 0.1]])
DT = 0.1
MAX_ACCELERATION = 3.0
# Frenet-frame actions for three steps; some components outside the box (clipped to ±3).
ACTIONS = np.array(
    [
        [[0.5, -1.0], [2.0, 0.3], [-4.5, 1.2], [0.1, 3.6]],
        [[-0.4, 0.8], [1.1, -2.2], [0.6, 0.6], [-1.5, -0.2]],
        [[3.2, -0.1], [-0.3, 0.9], [1.7, -1.1], [0.2, 0.4]],
    ]
)
BACKENDS = ["auto", "numpy"]  # "auto" is numba where it imports (unless FORMATION_MARL_BACKEND says numpy)


def target_state(time):
    """The circle target of CENTER, RADIUS, RATE, PHASE at ``time``, by hand."""
    angle = RATE * time + PHASE
    position = CENTER + RADIUS * np.array([math.cos(angle), math.sin(angle)])
    velocity = RADIUS * RATE * np.array([-math.sin(angle), math.cos(angle)])
    acceleration = -RADIUS * RATE**2 * np.array([math.cos(angle), math.sin(angle)])
    return position, velocity, acceleration


POSITIONS = RELATIVE_START + target_state(0.0)[0]


def make_env(backend, **config):
    settings = dict(
        formation=SPEC,
        target=fm.CircleTarget(center=tuple(CENTER), radius=RADIUS, angular_rate=RATE, phase=PHASE),
        dt=DT,
        max_acceleration=MAX_ACCELERATION,
        backend=backend,
        reward_transform="none",
    )
    settings.update(config)
    return fm.parallel_env(**settings)


def headings(relative_position):
    """Unit vectors along p̄ (the Frenet x-axes), (N, 2)."""
    return relative_position / np.linalg.norm(relative_position, axis=1, keepdims=True)


def frenet_to_world(vectors, heading):
    cos, sin = heading[:, 0], heading[:, 1]
    return np.stack([cos * vectors[:, 0] - sin * vectors[:, 1], sin * vectors[:, 0] + cos * vectors[:, 1]], axis=1)


def world_to_frenet(vectors, heading):
    cos, sin = heading[:, 0], heading[:, 1]
    return np.stack([cos * vectors[:, 0] + sin * vectors[:, 1], cos * vectors[:, 1] - sin * vectors[:, 0]], axis=1)


def errors_of(positions, velocities, time, spec):
    """(e_ρ, e_g, e_g⁻, e_ω, e_v) of each agent, (N,) each, measured by hand."""
    target_position, target_velocity, _ = target_state(time)
    relative = positions - target_position
    relative_velocity = velocities - target_velocity
    rho = np.hypot(relative[:, 0], relative[:, 1])
    angles = np.arctan2(relative[:, 1], relative[:, 0])
    count = len(positions)
    gaps = np.array([(angles[(i + 1) % count] - angles[i]) % TWO_PI for i in range(count)])
    rates = (relative[:, 0] * relative_velocity[:, 1] - relative[:, 1] * relative_velocity[:, 0]) / rho**2
    desired_prev = np.array([spec.d[(i - 1) % count] for i in range(count)])
    gaps_prev = np.array([gaps[(i - 1) % count] for i in range(count)])
    speed = np.hypot(relative_velocity[:, 0], relative_velocity[:, 1])
    return (
        rho - spec.R,
        gaps - spec.d,
        gaps_prev - desired_prev,
        rates - spec.omega,
        speed - abs(spec.omega) * spec.R,
    )


def hand_rollout(actions, action_frame, weights, spec=SPEC, positions=POSITIONS, velocities=VELOCITIES):
    """Local rewards (T, N) and error components of each step, integrated by hand."""
    radial_weight, gap_weight, rate_weight, effort_weight = weights
    positions, velocities = positions.astype(float), velocities.astype(float)
    rewards, errors = [], []
    for step, action in enumerate(actions):
        time = step * DT
        target_position, _, target_acceleration = target_state(time)
        relative = positions - target_position
        applied = np.clip(action, -MAX_ACCELERATION, MAX_ACCELERATION)
        world = frenet_to_world(applied, headings(relative)) if action_frame == "frenet" else applied
        holding = target_acceleration - spec.omega**2 * relative
        effort = ((world - holding) ** 2).sum(axis=1)
        positions = positions + velocities * DT + 0.5 * world * DT**2
        velocities = velocities + world * DT
        e_rho, e_gap, e_gap_prev, e_rate, e_speed = errors_of(positions, velocities, time + DT, spec)
        rewards.append(
            -(
                radial_weight * e_rho**2
                + gap_weight * (e_gap**2 + e_gap_prev**2) / 2.0
                + rate_weight * e_rate**2
                + effort_weight * effort
            )
        )
        errors.append((e_rho, e_gap, e_gap_prev, e_rate, e_speed))
    return np.array(rewards), errors


def env_rollout(env, actions):
    """Rewards (T, N) and per-agent infos of each step from an env reset at POSITIONS, VELOCITIES."""
    env.reset(options={"positions": POSITIONS, "velocities": VELOCITIES})
    rewards, infos = [], []
    for action in actions:
        _, reward, terminated, truncated, info = env.step(dict(zip(env.possible_agents, action)))
        assert not any(terminated.values()) and not any(truncated.values())
        rewards.append([reward[agent] for agent in env.possible_agents])
        infos.append(info)
    return np.array(rewards), infos


WEIGHT_CASES = {
    "defaults": dict(),
    "distinct": dict(radial_weight=0.3, gap_weight=1.7, rate_weight=2.5, effort_weight=0.2),
    "radial only": dict(radial_weight=2.0, gap_weight=0.0, rate_weight=0.0, effort_weight=0.0),
    "gap only": dict(radial_weight=0.0, gap_weight=3.0, rate_weight=0.0, effort_weight=0.0),
    "rate only": dict(radial_weight=0.0, gap_weight=0.0, rate_weight=1.5, effort_weight=0.0),
    "effort only": dict(radial_weight=0.0, gap_weight=0.0, rate_weight=0.0, effort_weight=0.5),
}


def weights_of(config):
    defaults = dict(radial_weight=1.0, gap_weight=1.0, rate_weight=1.0, effort_weight=0.01)
    defaults.update(config)
    return tuple(defaults[name] for name in ("radial_weight", "gap_weight", "rate_weight", "effort_weight"))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("action_frame", ["frenet", "world"])
@pytest.mark.parametrize("case", list(WEIGHT_CASES), ids=list(WEIGHT_CASES))
def test_local_reward_equals_the_documented_formula_away_from_the_formation(case, action_frame, backend):
    config = WEIGHT_CASES[case]
    env = make_env(backend, action_frame=action_frame, **config)
    rewards, _ = env_rollout(env, ACTIONS)
    expected, _ = hand_rollout(ACTIONS, action_frame, weights_of(config))
    # Every term is away from zero here, so each case pins its terms' values.
    assert np.all(np.abs(expected) > 1e-3)
    np.testing.assert_allclose(rewards, expected, rtol=1e-10, atol=1e-12)


def test_each_reward_term_is_a_separate_non_zero_share_of_the_reward():
    # The single-term cases above test each term alone; this one checks the terms add up and
    # that none is negligible in the test state, so that dropping any one is visible.
    single = {case: hand_rollout(ACTIONS, "frenet", weights_of(WEIGHT_CASES[case]))[0] for case in WEIGHT_CASES}
    for case in ("radial only", "gap only", "rate only", "effort only"):
        assert np.all(np.abs(single[case]) > 1e-3), case
    rewards, _ = env_rollout(make_env("auto", radial_weight=2.0, gap_weight=3.0, rate_weight=1.5, effort_weight=0.5), ACTIONS)
    total = single["radial only"] + single["gap only"] + single["rate only"] + single["effort only"]
    np.testing.assert_allclose(rewards, total, rtol=1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
def test_error_infos_equal_the_hand_measured_errors(backend):
    _, infos = env_rollout(make_env(backend), ACTIONS)
    _, errors = hand_rollout(ACTIONS, "frenet", weights_of({}))
    names = ("radial_error", "gap_error", "prev_gap_error", "rate_error", "speed_error")
    for info, expected in zip(infos, errors):
        for name, values in zip(names, expected):
            got = [info[agent][name] for agent in sorted(info, key=lambda agent: int(agent.split("_")[1]))]
            np.testing.assert_allclose(got, values, rtol=1e-10, atol=1e-12, err_msg=name)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("action_frame", ["frenet", "world"])
def test_team_reward_is_the_mean_of_the_local_rewards(action_frame, backend):
    config = WEIGHT_CASES["distinct"]
    rewards, _ = env_rollout(make_env(backend, reward="team", action_frame=action_frame, **config), ACTIONS)
    local, _ = hand_rollout(ACTIONS, action_frame, weights_of(config))
    expected = np.repeat(local.mean(axis=1, keepdims=True), SPEC.num_agents, axis=1)
    assert np.ptp(local, axis=1).min() > 1e-2  # the agents' local rewards differ
    np.testing.assert_allclose(rewards, expected, rtol=1e-10)


def hand_imitation_rewards(actions, action_frame, max_acceleration):
    """``−|u − u_expert|²`` (T, N), Frenet frame, both clipped, the expert at the step's start."""
    positions, velocities = POSITIONS.astype(float), VELOCITIES.astype(float)
    rewards = []
    for step, action in enumerate(actions):
        target_position, target_velocity, target_acceleration = target_state(step * DT)
        heading = headings(positions - target_position)
        expert_world = paper_world_frame_control(
            positions, velocities, target_position, target_velocity, target_acceleration, SPEC
        )
        expert = np.clip(world_to_frenet(expert_world, heading), -max_acceleration, max_acceleration)
        applied = np.clip(action, -max_acceleration, max_acceleration)
        if action_frame == "frenet":
            frenet, world = applied, frenet_to_world(applied, heading)
        else:
            frenet, world = world_to_frenet(applied, heading), applied
        rewards.append(-((frenet - expert) ** 2).sum(axis=1))
        positions = positions + velocities * DT + 0.5 * world * DT**2
        velocities = velocities + world * DT
    return np.array(rewards)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("action_frame", ["frenet", "world"])
@pytest.mark.parametrize("max_acceleration", [MAX_ACCELERATION, 0.6], ids=["box 3", "box 0.6 (expert clipped)"])
def test_imitation_reward_is_minus_the_squared_distance_to_the_clipped_expert(max_acceleration, action_frame, backend):
    env = make_env(backend, reward="imitation", action_frame=action_frame, max_acceleration=max_acceleration)
    rewards, _ = env_rollout(env, ACTIONS)
    expected = hand_imitation_rewards(ACTIONS, action_frame, max_acceleration)
    assert np.all(expected < -1e-3)
    np.testing.assert_allclose(rewards, expected, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_imitation_reward_is_zero_for_the_expert_action(backend):
    env = make_env(backend, reward="imitation", max_acceleration=50.0, space_dtype="float64")  # the expert from exact values
    observations, _ = env.reset(options={"positions": POSITIONS, "velocities": VELOCITIES})
    expert = fm.expert_action(np.stack([observations[a] for a in env.possible_agents]), env.layout, fm.ExpertGains())
    _, rewards, _, _, _ = env.step(dict(zip(env.possible_agents, expert)))
    np.testing.assert_allclose(list(rewards.values()), 0.0, atol=1e-20)


def test_batched_rewards_equal_the_formula_in_every_env():
    # Two envs from different starts in one batch: each row has its own reward.
    env = fm.batched_env(
        2, formation=SPEC, target=fm.CircleTarget(center=tuple(CENTER), radius=RADIUS, angular_rate=RATE, phase=PHASE),
        dt=DT, max_acceleration=MAX_ACCELERATION, reward_transform="none", **WEIGHT_CASES["distinct"],
    )  # fmt: skip
    other_positions = POSITIONS * 1.2 + 0.05
    env.reset(options={"positions": np.stack([POSITIONS, other_positions]), "velocities": np.stack([VELOCITIES, -VELOCITIES])})
    got = np.array([env.step(np.stack([action, action[::-1]]))[1] for action in ACTIONS])
    weights = weights_of(WEIGHT_CASES["distinct"])
    first, _ = hand_rollout(ACTIONS, "frenet", weights)
    second, _ = hand_rollout(ACTIONS[:, ::-1], "frenet", weights, positions=other_positions, velocities=-VELOCITIES)
    np.testing.assert_allclose(got[:, 0], first, rtol=1e-10)
    np.testing.assert_allclose(got[:, 1], second, rtol=1e-10)



@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("mode", ["local", "team", "imitation"])
@pytest.mark.parametrize("floor", [None, 0.3], ids=["default floor 0.05", "floor 0.3"])
def test_the_default_log_reward_is_minus_log_one_plus_the_cost_over_the_floor_squared(floor, mode, backend):
    config = {"reward": mode, **WEIGHT_CASES["distinct"]}
    cost = -env_rollout(make_env(backend, **config), ACTIONS)[0]
    assert np.all(cost > 1e-3)
    log_config = {**config, "reward_transform": "log"}
    if floor is not None:
        log_config["reward_log_floor"] = floor
    rewards, _ = env_rollout(make_env(backend, **log_config), ACTIONS)
    np.testing.assert_allclose(rewards, -np.log1p(cost / (0.05 if floor is None else floor) ** 2), rtol=1e-12)


def test_an_env_built_without_reward_fields_has_the_log_reward_with_floor_0_05_and_the_frozen_end():
    config = fm.EnvConfig()
    assert (config.reward_transform, config.reward_log_floor, config.termination_reward) == ("log", 0.05, "frozen")


def fly_out_rollout(backend, termination_reward, max_steps=300):
    """Rewards ``(T, 3, N)``, terminated flags ``(T, 3)`` and each row's step count before each
    step ``(T, 3)`` of a batch where agent 0 of rows 0 and 1 accelerates outward at full
    thrust, until both rows have left the bound once (rows reset on their own as they end)."""
    env = fm.batched_env(3, formation="paper-1", backend=backend, max_steps=max_steps, termination_reward=termination_reward)
    env.reset(seed=2)
    actions = np.zeros((3, 6, 2))
    actions[:2, 0, 0] = env.config.max_acceleration  # the Frenet frame's first axis points away from the target
    rewards, terminated, steps = [], [], []
    while not terminated or not np.any(terminated, axis=0)[:2].all():
        steps.append(env.steps.copy())
        _, step_rewards, step_terminated, _, _ = env.step(actions)
        rewards.append(step_rewards)
        terminated.append(step_terminated)
        if len(rewards) > max_steps:
            raise AssertionError("the flying agents never left the bound")
    return np.array(rewards), np.array(terminated), np.array(steps)


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_early_end_pays_its_last_reward_for_every_step_left(backend):
    frozen, ended, steps = fly_out_rollout(backend, "frozen")
    step, step_ended, _ = fly_out_rollout(backend, "step")
    np.testing.assert_array_equal(ended, step_ended)
    np.testing.assert_array_equal(frozen[~ended], step[~ended])
    for step_index, row in zip(*np.nonzero(ended)):
        steps_left = 300 - (steps[step_index, row] + 1)
        assert steps_left > 0
        np.testing.assert_array_equal(frozen[step_index, row], step[step_index, row] * (1 + steps_left))
    assert ended[:, :2].any(axis=0).all() and not ended[:, 2].any()


def test_leaving_the_bound_does_not_pay_more_than_staying_still():
    # Under "step" rewards a flight out of bounds ends a run of negative rewards early; the
    # frozen end charges the rest of the episode, as the score does.
    frozen, ended, _ = fly_out_rollout("numpy", "frozen")
    step, _, _ = fly_out_rollout("numpy", "step")
    first_end = int(np.argmax(ended[:, 0]))
    flight = slice(0, first_end + 1)
    still_return = frozen[:, 2].mean(axis=-1).sum() * 300 / len(frozen)
    assert step[flight, 0].mean(axis=-1).sum() > still_return > frozen[flight, 0].mean(axis=-1).sum()


@pytest.mark.parametrize("name", list(fm.PAPER_TASKS))
def test_the_v0_tasks_keep_the_former_reward_and_the_v1_tasks_have_the_log_reward_and_the_frozen_end(name):
    old, new = (pettingzoo.make("parallel", fm.task_id(name, version)) for version in (0, 1))
    assert fm.task_id(name) == f"formation_marl/{name}-v1"
    assert (old.config.reward_transform, new.config.reward_transform) == ("none", "log")
    assert (old.config.termination_reward, new.config.termination_reward) == ("step", "frozen")
    assert dataclasses.replace(old.config, reward_transform="log", termination_reward="frozen") == new.config
    actions = {agent: np.array([0.3, -0.2]) for agent in new.possible_agents}
    old.reset(seed=4)
    new.reset(seed=4)
    _, old_rewards, *_ = old.step(actions)
    _, new_rewards, *_ = new.step(actions)
    for agent in new.possible_agents:
        assert new_rewards[agent] == pytest.approx(-math.log1p(-old_rewards[agent] / 0.05**2), rel=1e-12)


def test_an_old_suite_task_id_names_its_new_id():
    with pytest.raises(UnknownTaskError, match=r"task 'paper-1-v0' is now 'paper-1-v1': the default reward became"):
        get_task("paper-1-v0")
