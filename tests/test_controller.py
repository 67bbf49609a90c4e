"""The controller module on its own: ``limit_cycle_frenet_acceleration`` and ``expert_action``
against the paper's world-frame law of ``tests/helpers.py`` with non-default gains, and the
validation of :class:`ExpertGains` with its exact messages."""

import math

import numpy as np
import pytest

import formation_marl as fm
from formation_marl.controller import ExpertGains, expert_action, limit_cycle_frenet_acceleration
from formation_marl.spec import FormationSpec
from tests.helpers import paper_world_frame_control

TWO_PI = 2.0 * math.pi
SPEC = FormationSpec(R=[0.9, 1.7, 1.2, 0.6], d=[1.3, 1.9, 1.1, TWO_PI - 4.3], omega=0.45)
POSITIONS = np.array([[1.6, 0.4], [-0.2, 1.3], [-1.4, -0.3], [0.5, -0.8]])
VELOCITIES = np.array([[0.2, 0.7], [-0.6, -0.1], [0.1, -0.9], [0.8, 0.3]])
TARGET = (np.array([0.1, -0.2]), np.array([0.3, 0.1]), np.array([-0.05, 0.2]))
GAINS = dict(lam1=0.7, lam2=1.6, mu=2.3, sigma=-0.5)


def hand_inputs():
    """ρ, Frenet v̄ and a0, gaps and gap rates of every agent (N,), by hand."""
    target_position, target_velocity, target_acceleration = TARGET
    relative = POSITIONS - target_position
    relative_velocity = VELOCITIES - target_velocity
    rho = np.hypot(relative[:, 0], relative[:, 1])
    heading = relative / rho[:, None]
    normal = np.stack([-heading[:, 1], heading[:, 0]], axis=1)
    frenet_velocity = np.stack([(relative_velocity * heading).sum(1), (relative_velocity * normal).sum(1)], axis=1)
    frenet_acceleration = np.stack([heading @ target_acceleration, normal @ target_acceleration], axis=1)
    angles = np.arctan2(relative[:, 1], relative[:, 0])
    rates = (relative[:, 0] * relative_velocity[:, 1] - relative[:, 1] * relative_velocity[:, 0]) / rho**2
    gap_next = (np.roll(angles, -1) - angles) % TWO_PI
    gap_rate_next = np.roll(rates, -1) - rates
    return rho, heading, frenet_velocity, frenet_acceleration, gap_next, gap_rate_next


def world_law():
    target_position, target_velocity, target_acceleration = TARGET
    return paper_world_frame_control(POSITIONS, VELOCITIES, target_position, target_velocity, target_acceleration, SPEC,
                                     **GAINS)  # fmt: skip


def to_world(frenet, heading):
    return np.stack(
        [heading[:, 0] * frenet[:, 0] - heading[:, 1] * frenet[:, 1], heading[:, 1] * frenet[:, 0] + heading[:, 0] * frenet[:, 1]],
        axis=1,
    )


def test_limit_cycle_frenet_acceleration_is_the_papers_law_in_the_frenet_frame():
    rho, heading, velocity, acceleration, gap_next, gap_rate_next = hand_inputs()
    frenet = limit_cycle_frenet_acceleration(
        rho, velocity, acceleration, SPEC.R, SPEC.d, np.roll(SPEC.d, 1), np.full(4, SPEC.omega),
        gap_next, np.roll(gap_next, 1), gap_rate_next, np.roll(gap_rate_next, 1), ExpertGains(**GAINS),
    )  # fmt: skip
    assert frenet.shape == (4, 2)
    np.testing.assert_allclose(to_world(frenet, heading), world_law(), rtol=1e-12, atol=1e-12)
    # Any leading shape: a (2, N) batch, the second row the agents in reverse, gives (2, N, 2).
    def both(values):
        return np.stack([values, values[::-1]])

    batched = limit_cycle_frenet_acceleration(
        both(rho), both(velocity), both(acceleration), both(SPEC.R), both(SPEC.d), both(np.roll(SPEC.d, 1)),
        np.full((2, 4), SPEC.omega), both(gap_next), both(np.roll(gap_next, 1)), both(gap_rate_next),
        both(np.roll(gap_rate_next, 1)), ExpertGains(**GAINS),
    )  # fmt: skip
    assert batched.shape == (2, 4, 2)
    np.testing.assert_allclose(batched[0], frenet, rtol=1e-15)
    np.testing.assert_allclose(batched[1], frenet[::-1], rtol=1e-15)


def test_expert_action_on_observations_uses_the_given_gains():
    env = fm.parallel_env(formation=SPEC, target=lambda t: TARGET, max_acceleration=1e6, space_dtype="float64")
    observations, _ = env.reset(options={"positions": POSITIONS, "velocities": VELOCITIES})
    batch = np.stack([observations[agent] for agent in env.possible_agents])
    heading = hand_inputs()[1]
    np.testing.assert_allclose(
        to_world(expert_action(batch, env.layout, ExpertGains(**GAINS)), heading), world_law(), rtol=1e-12, atol=1e-12
    )
    # Leading dimensions are kept: (2, N, obs) in, (2, N, 2) out, each row its own answer.
    twice = expert_action(np.stack([batch, batch[::-1]]), env.layout, ExpertGains(**GAINS))
    assert twice.shape == (2, 4, 2)
    np.testing.assert_allclose(twice[1], twice[0][::-1], rtol=1e-15)
    # The default gains are the paper's: λ1 = λ2 = μ = 1, σ = -1.
    assert ExpertGains() == ExpertGains(lam1=1.0, lam2=1.0, mu=1.0, sigma=-1.0)
    target_position, target_velocity, target_acceleration = TARGET
    default = paper_world_frame_control(POSITIONS, VELOCITIES, target_position, target_velocity, target_acceleration, SPEC)
    np.testing.assert_allclose(to_world(expert_action(batch, env.layout, ExpertGains()), heading), default, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(lam1="1"), TypeError, "expert gain lam1 must be a number, got '1'"),
        (dict(sigma=None), TypeError, "expert gain sigma must be a number, got None"),
        (dict(lam2=math.nan), ValueError, "expert gain lam2 must be finite, got nan"),
        (dict(sigma=-math.inf), ValueError, "expert gain sigma must be finite, got -inf"),
        (dict(lam1=0), ValueError, "expert gain lam1 must be > 0, got 0.0"),
        (dict(lam2=-0.5), ValueError, "expert gain lam2 must be > 0, got -0.5"),
        (dict(mu=0.0), ValueError, "expert gain mu must be > 0, got 0.0"),
    ],
)
def test_expert_gains_are_validated_with_exact_messages(kwargs, error, message):
    with pytest.raises(error) as raised:
        ExpertGains(**kwargs)
    assert str(raised.value) == message


def test_expert_gains_accept_any_finite_sigma_and_store_floats():
    gains = ExpertGains(lam1=2, lam2=3, mu=1, sigma=0)
    assert (gains.lam1, gains.lam2, gains.mu, gains.sigma) == (2.0, 3.0, 1.0, 0.0)
    assert all(type(value) is float for value in (gains.lam1, gains.lam2, gains.mu, gains.sigma))
    assert ExpertGains(sigma=-3.5).sigma == -3.5 and ExpertGains(sigma=2.0).sigma == 2.0
