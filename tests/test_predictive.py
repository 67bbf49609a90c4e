"""The sampled-data (predictive) expert: second-order steady error, and still local."""

import math

import numpy as np
import pytest

import formation_marl as fm
from baselines import LimitCycleExpert
from formation_marl import theory
from formation_marl.geometry import to_frenet
from formation_marl.prediction import predict_observations, predictive_expert_action, rotate
from formation_marl.targets import StaticTarget
from tests.helpers import rotation


def plain(env):
    return LimitCycleExpert(env)


def predictive(env):
    return LimitCycleExpert(env, predictive=True)


def steady_error(make_policy, dt, **kwargs):
    # Starting on the formation skips the transient: only the sampled loop's offset from
    # the continuous limit cycle is left to settle (rate ~0.3, hence the warm-up).
    settings = dict(task="paper-2", num_envs=2, warmup_time=20.0, measure_time=5.0, start="formation")
    settings.update(kwargs)
    result = theory.steady_radial_error(make_policy, dt, **settings)
    assert result.kept == result.num_envs, result
    return result.rms


def test_predictive_steady_error_falls_as_dt_squared():
    dts = np.array([0.025, 0.05, 0.1])
    errors = np.array([steady_error(predictive, dt) for dt in dts])
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert 1.7 < slope < 2.3, (slope, errors)


def test_predictive_is_ten_times_better_than_plain_at_dt_0_1_on_paper_2():
    plain_error = steady_error(plain, 0.1)
    predictive_error = steady_error(predictive, 0.1)
    assert predictive_error * 10 <= plain_error, (plain_error, predictive_error)
    # The plain expert's offset is first order: halving dt halves it.
    assert steady_error(plain, 0.05) == pytest.approx(plain_error / 2, rel=0.2)


@pytest.mark.slow
def test_predictive_beats_plain_from_random_starts():
    settings = dict(task="paper-2", num_envs=64, seed=0, warmup_time=60.0, measure_time=10.0, start="random")
    plain_result = theory.steady_radial_error(plain, 0.1, **settings)
    predictive_result = theory.steady_radial_error(predictive, 0.1, **settings)
    assert plain_result.kept >= 48 and predictive_result.kept >= 48
    assert predictive_result.rms * 10 <= plain_result.rms


def world_state(rng, count=6):
    angles = np.sort(rng.uniform(0, 2 * np.pi, count))
    radii = rng.uniform(0.4, 2.0, count)
    positions = radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return positions, rng.normal(size=(count, 2))


@pytest.mark.parametrize("action_frame", ["frenet", "world"])
def test_predictive_expert_is_local(action_frame):
    rng = np.random.default_rng(5)
    positions, velocities = world_state(rng)
    turn, shift = 1.1, np.array([3.0, -2.0])
    q = rotation(turn)
    base = fm.batched_env(1, formation="paper-2", target="static", action_frame=action_frame, dt=0.1)
    moved = fm.batched_env(
        1, formation="paper-2", target=StaticTarget(position=tuple(shift)), action_frame=action_frame, dt=0.1
    )
    base_observations, _ = base.reset(options={"positions": positions, "velocities": velocities})
    moved_observations, _ = moved.reset(
        options={"positions": positions @ q.T + shift, "velocities": velocities @ q.T}
    )
    base_actions = LimitCycleExpert(base, predictive=True).act(base_observations)
    moved_actions = LimitCycleExpert(moved, predictive=True).act(moved_observations)
    if action_frame == "world":
        base_actions = to_frenet(base_actions, base.geometry.heading)
        moved_actions = to_frenet(moved_actions, moved.geometry.heading)
    np.testing.assert_allclose(moved_actions, base_actions, atol=1e-10)
    # ...and it differs from the plain law, by O(dt), so the check above is not vacuous.
    plain_actions = LimitCycleExpert(base).act(base_observations)
    if action_frame == "world":
        plain_actions = to_frenet(plain_actions, base.geometry.heading)
    assert 1e-3 < np.abs(plain_actions - base_actions).max() < 2.0


def test_prediction_of_own_state_is_exact_for_the_zero_order_hold():
    rng = np.random.default_rng(7)
    positions, velocities = world_state(rng)
    env = fm.batched_env(1, formation="paper-1", target="constant-velocity", dt=0.1)
    observations, _ = env.reset(options={"positions": positions, "velocities": velocities})
    actions = rng.uniform(-1.0, 1.0, size=(1, 6, 2))
    predicted, _ = predict_observations(observations, env.layout, actions, horizon=0.1)
    after, *_ = env.step(actions)
    layout = env.layout
    for name in ("target_distance", "target_velocity", "radial_error", "angular_rate"):
        np.testing.assert_allclose(layout.get(predicted, name), layout.get(after, name), atol=1e-12, err_msg=name)


def test_prediction_is_exact_on_the_continuous_formation():
    # On the continuous limit cycle every agent moves on its circle at rate Ω: the own
    # prediction under the law's (centripetal) action and the neighbours' polar prediction
    # agree with the exact circular motion up to the O(h²) velocity error of holding the
    # centripetal acceleration fixed over h.
    spec = fm.FORMATION_PRESETS["paper-2"]
    env = fm.batched_env(1, formation=spec, target="static", dt=0.001)
    options = theory.formation_start(env, np.array([0.4]))
    observations, _ = env.reset(options=options)
    horizon = 0.001
    predicted, turn = predict_observations(observations, env.layout, env.expert_actions(), horizon)
    np.testing.assert_allclose(turn, spec.omega * horizon, atol=1e-9)
    layout = env.layout
    for name in ("gap_next", "gap_prev", "target_distance", "angular_rate", "gap_rate_next"):
        np.testing.assert_allclose(layout.get(predicted, name), layout.get(observations, name), atol=1e-6, err_msg=name)


def test_zero_horizon_prediction_is_the_identity():
    rng = np.random.default_rng(11)
    positions, velocities = world_state(rng)
    env = fm.batched_env(1, formation="paper-3", target="figure-eight", action_frame="world")
    observations, _ = env.reset(options={"positions": positions, "velocities": velocities})
    predicted, turn = predict_observations(observations, env.layout, rng.normal(size=(1, 6, 2)), 0.0)
    np.testing.assert_allclose(predicted, observations, atol=1e-12)
    np.testing.assert_array_equal(turn, 0.0)


def test_fixed_point_iteration_converges():
    rng = np.random.default_rng(2)
    env = fm.batched_env(4, formation="paper-2", target="figure-eight", dt=0.1)
    observations, _ = env.reset(seed=3)
    gains = fm.ExpertGains()
    three = predictive_expert_action(observations, env.layout, gains, 0.1, iterations=3)
    eight = predictive_expert_action(observations, env.layout, gains, 0.1, iterations=8)
    assert np.abs(three - eight).max() < 1e-4 * max(1.0, np.abs(eight).max())
    del rng


def test_rotate_is_a_rotation():
    vectors = np.array([[1.0, 0.0], [0.0, 2.0]])
    np.testing.assert_allclose(rotate(vectors, np.array([math.pi / 2, math.pi])), [[0.0, 1.0], [0.0, -2.0]], atol=1e-15)


def test_predictive_expert_works_on_the_pettingzoo_env():
    env = fm.parallel_env(formation="paper-2", target="figure-eight", dt=0.1)
    observations, _ = env.reset(seed=0)
    actions = LimitCycleExpert(env, predictive=True).act(observations)
    assert set(actions) == set(observations)
    assert all(action.shape == (2,) and np.all(np.isfinite(action)) for action in actions.values())


def test_bad_arguments_are_named():
    env = fm.batched_env(1, formation="paper-1")
    with pytest.raises(TypeError, match="predictive"):
        LimitCycleExpert(env, predictive="yes")
    with pytest.raises(ValueError, match="iterations"):
        LimitCycleExpert(env, predictive=True, iterations=0)
    observations, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="dt"):
        predictive_expert_action(observations, env.layout, fm.ExpertGains(), dt=-0.1)
    with pytest.raises(ValueError, match="horizon"):
        predict_observations(observations, env.layout, np.zeros((1, 6, 2)), horizon=math.nan)


def test_lead_zero_is_the_plain_law():
    env = fm.batched_env(3, formation="paper-3", target="figure-eight", dt=0.1)
    observations, _ = env.reset(seed=4)
    gains = fm.ExpertGains()
    np.testing.assert_allclose(predictive_expert_action(observations, env.layout, gains, 0.1, lead=0.0),
                               fm.expert_action(observations, env.layout, gains), atol=1e-12)


def test_without_delay_the_lookahead_expert_is_the_predictive_expert():
    env = fm.batched_env(3, formation="paper-3", target="figure-eight")
    observations, _ = env.reset(seed=5)
    lookahead = LimitCycleExpert(env, predictive=True, across_delay=True)
    np.testing.assert_array_equal(lookahead.act(observations), predictive(env).act(observations))


@pytest.mark.parametrize("delay", [2, 5])
def test_the_lookahead_expert_predicts_across_the_envs_delay(delay):
    env = fm.batched_env(3, formation="paper-3", target="figure-eight", observation_delay=delay)
    observations, _ = env.reset(seed=6)
    for _ in range(delay + 3):
        observations, *_ = env.step(LimitCycleExpert(env).act(observations))
    expected = predictive_expert_action(observations, env.layout, fm.ExpertGains(), env.config.dt, lead=delay + 0.5)
    actions = LimitCycleExpert(env, predictive=True, across_delay=True, clip=False).act(observations)
    np.testing.assert_array_equal(actions, expected)
    assert not np.allclose(actions, LimitCycleExpert(env, predictive=True, clip=False).act(observations))


def test_bad_leads_are_named():
    env = fm.batched_env(1, formation="paper-1")
    observations, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^lead must be a finite number of control periods >= 0, got -1$"):
        predictive_expert_action(observations, env.layout, fm.ExpertGains(), 0.05, lead=-1)
    with pytest.raises(ValueError, match=r"^lead must be a finite number of control periods >= 0, got nan$"):
        LimitCycleExpert(env, predictive=True, lead=math.nan)
    with pytest.raises(ValueError, match=r"^lead and across_delay set how far the predictive expert predicts: "
                                         r"they need predictive=True$"):
        LimitCycleExpert(env, across_delay=True)
    with pytest.raises(TypeError, match=r"^across_delay must be a bool, got 'yes'$"):
        LimitCycleExpert(env, predictive=True, across_delay="yes")
