"""Theory tools against the paper's closed-form results (formation_marl.theory)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_marl as fm
from formation_marl import theory
from formation_marl.controller import ExpertGains
from formation_marl_cli.analyze import run_analyze

TWO_PI = 2 * math.pi


@st.composite
def admissible_gaps(draw, min_agents=2, max_agents=12):
    count = draw(st.integers(min_agents, max_agents))
    weights = np.array(draw(st.lists(st.floats(0.05, 1.0), min_size=count, max_size=count)))
    return TWO_PI * weights / weights.sum()


def match_as_multisets(first, second, tol):
    """Every value of each set lies within tol of some value of the other."""
    first, second = np.asarray(first), np.asarray(second)
    distances = np.abs(first[:, None] - second[None, :])
    return distances.min(axis=1).max() < tol and distances.min(axis=0).max() < tol


# ---------------------------------------------------------------------------- L(d)
def test_ring_laplacian_matches_the_paper_printed_n4_matrix():
    d1, d2, d3, d4 = 0.5, 1.0, 2.0, TWO_PI - 3.5
    # eq. (Laplacian) of the paper with N = 4, written out row by row (1-based names).
    printed = np.array(
        [
            [d2 / (d2 + d1) + d4 / (d1 + d4), -d1 / (d2 + d1), 0.0, -d1 / (d1 + d4)],
            [-d2 / (d2 + d1), d3 / (d3 + d2) + d1 / (d2 + d1), -d2 / (d3 + d2), 0.0],
            [0.0, -d3 / (d3 + d2), d4 / (d4 + d3) + d2 / (d3 + d2), -d3 / (d4 + d3)],
            [-d4 / (d1 + d4), 0.0, -d4 / (d4 + d3), d1 / (d1 + d4) + d3 / (d4 + d3)],
        ]
    )
    np.testing.assert_allclose(theory.ring_laplacian([d1, d2, d3, d4]), printed, rtol=0, atol=1e-15)


@settings(max_examples=60, deadline=None)
@given(admissible_gaps())
def test_laplacian_lemma_over_random_admissible_gaps(gaps):
    laplacian = theory.ring_laplacian(gaps)
    count = gaps.size
    # General solver on purpose: realness is part of what the lemma claims.
    eigenvalues = np.linalg.eigvals(laplacian)
    assert np.abs(eigenvalues.imag).max() < 1e-9
    eta = np.sort(eigenvalues.real)
    assert eta[0] > -1e-9 and eta[-1] < 2 + 1e-9
    assert abs(eta[0]) < 1e-9 and eta[1] > 1e-6, "0 must be a simple eigenvalue"
    if count % 2 == 0:
        assert abs(eta[-1] - 2.0) < 1e-9
    else:
        assert eta[-1] < 2.0 - 1e-6
    diagonal = np.diag(gaps)
    np.testing.assert_allclose(np.linalg.inv(diagonal) @ laplacian @ diagonal, laplacian.T, atol=1e-12)
    np.testing.assert_allclose(laplacian @ gaps, 0.0, atol=1e-12)
    np.testing.assert_allclose(theory.laplacian_eigenvalues(gaps), eta, atol=1e-9)


def test_ring_laplacian_rejects_bad_gaps():
    with pytest.raises(ValueError, match="d must be finite and > 0"):
        theory.ring_laplacian([1.0, -1.0, 2.0])
    with pytest.raises(ValueError, match="at least 2"):
        theory.ring_laplacian([TWO_PI])


# ---------------------------------------------------------------------------- Φ(d)
@settings(max_examples=40, deadline=None)
@given(admissible_gaps(), st.floats(0.1, 5.0), st.floats(0.1, 5.0))
def test_layout_eigenvalues_follow_the_paper_formula(gaps, lam1, lam2):
    eta = np.sort(np.linalg.eigvals(theory.ring_laplacian(gaps)).real)
    damping = lam2 * eta + 1.0
    root = np.sqrt((damping**2 - 4 * lam1 * eta).astype(complex))
    formula = np.concatenate([(-damping + root) / 2, (-damping - root) / 2])
    numeric = np.linalg.eigvals(theory.layout_matrix(gaps, lam1, lam2))
    # Double roots (discriminant zero) are defective: the numeric error is ~sqrt(eps).
    assert match_as_multisets(numeric, formula, tol=1e-5)
    assert match_as_multisets(theory.layout_eigenvalues_closed_form(gaps, lam1, lam2), formula, tol=1e-6)
    # Exactly one zero eigenvalue, every other one in the open left half plane.
    by_size = numeric[np.argsort(np.abs(numeric))]
    assert abs(by_size[0]) < 1e-8 and by_size[1:].real.max() < 0
    # Over every nonzero eigenvalue the rate is capped by ζ = -1, the second root of η = 0.
    rate = theory.layout_decay_rate(gaps, lam1, lam2)
    assert min(rate, 1.0) == pytest.approx(-by_size[1:].real.max(), abs=1e-5)
    # Gap errors live in {1ᵀα̂ = 0, 1ᵀ dα̂/dt = 0}, invariant because 1ᵀ L = 0; restricted
    # to it, Φ has exactly the eigenvalues of the nonzero η, whose slowest gives the rate.
    count = gaps.size
    basis = np.linalg.svd(np.ones((1, count)))[2][1:].T  # orthonormal basis of 1-perp, (N, N-1)
    block = np.kron(np.eye(2), basis)
    restricted = block.T @ theory.layout_matrix(gaps, lam1, lam2) @ block
    assert rate == pytest.approx(-np.linalg.eigvals(restricted).real.max(), abs=1e-5)


def test_layout_matrix_block_structure():
    gaps = fm.FORMATION_PRESETS["paper-3"].d
    matrix = theory.layout_matrix(gaps, 2.0, 3.0)
    count = gaps.size
    laplacian = theory.ring_laplacian(gaps)
    np.testing.assert_array_equal(matrix[:count, :count], 0.0)
    np.testing.assert_array_equal(matrix[:count, count:], np.eye(count))
    np.testing.assert_allclose(matrix[count:, :count], -2.0 * laplacian)
    np.testing.assert_allclose(matrix[count:, count:], -3.0 * laplacian - np.eye(count))


def test_equal_gaps_have_the_cycle_spectrum():
    # Equal gaps make L the ring graph's Laplacian over 2, with η_k = 1 - cos(2πk/N).
    count = 7
    eta = theory.laplacian_eigenvalues(np.full(count, TWO_PI / count))
    expected = np.sort(1 - np.cos(TWO_PI * np.arange(count) / count))
    np.testing.assert_allclose(eta, expected, atol=1e-12)


# ---------------------------------------------------------------------------- single agent
@pytest.mark.parametrize(
    "radius, omega, mu, sigma",
    [(1.0, -0.2, 1.0, -1.0), (0.6, 1.0, 1.0, -1.0), (1.5, 2.0, 0.5, 0.0), (2.0, 0.3, 2.0, 1.0), (0.8, -1.5, 3.0, -0.5)],
)
def test_characteristic_polynomial_matches_numerical_linearisation(radius, omega, mu, sigma):
    gains = ExpertGains(mu=mu, sigma=sigma)
    jacobian = theory.single_agent_jacobian(radius, omega, gains)
    eigenvalues = np.linalg.eigvals(jacobian)
    by_size = eigenvalues[np.argsort(np.abs(eigenvalues))]
    assert abs(by_size[0]) < 1e-6, "the phase on the circle is a zero eigenvalue"
    stiffness = mu * radius ** (sigma + 1)
    coefficients = [1.0, 2.0, (2 * omega - 1) ** 2 + 1 + stiffness, stiffness]
    np.testing.assert_allclose(theory.single_agent_characteristic_polynomial(radius, omega, mu, sigma), coefficients)
    assert match_as_multisets(by_size[1:], np.roots(coefficients), tol=1e-6)
    # Coefficients of the Jacobian without its zero root, compared directly.
    np.testing.assert_allclose(np.poly(by_size[1:]).real, coefficients, atol=1e-6)


def test_cartesian_linearisation_keeps_the_cubic_at_omega_zero():
    # The paper's Ω = 0 polynomial (λ+1)(λ²+λ+μR^(σ+1)) comes from polar coordinates,
    # singular at rest; in Cartesian coordinates the Ω ≠ 0 cubic holds at Ω = 0 as well.
    eigenvalues = np.linalg.eigvals(theory.single_agent_jacobian(1.3, 0.0, ExpertGains(mu=2.0, sigma=0.0)))
    nonzero = eigenvalues[np.argsort(np.abs(eigenvalues))][1:]
    assert match_as_multisets(nonzero, np.roots(theory.single_agent_characteristic_polynomial(1.3, 0.0, 2.0, 0.0)), 1e-6)


def test_routh_hurwitz_agrees_with_the_roots():
    rng = np.random.default_rng(3)
    for _ in range(200):
        degree = int(rng.integers(2, 6))
        coefficients = np.concatenate([[1.0], rng.uniform(-1.0, 3.0, degree)])
        verdict = theory.routh_hurwitz(coefficients)
        right_half = int(np.sum(np.roots(coefficients).real > 0))
        assert verdict.stable == (right_half == 0 and np.roots(coefficients).real.max() < 0)
        if np.all(np.abs(verdict.first_column) > 1e-9):
            assert verdict.sign_changes == right_half
    # a1 a2 < a0 a3: the cubic criterion fails, two roots in the right half plane.
    unstable = theory.routh_hurwitz([1.0, 1.0, 1.0, 2.0])
    assert not unstable.stable and unstable.sign_changes == 2
    with pytest.raises(ValueError, match="leading"):
        theory.routh_hurwitz([-1.0, 1.0])


@pytest.mark.parametrize("name", ["paper-1", "paper-2", "paper-3"])
def test_paper_single_agent_equilibria_pass_routh_hurwitz(name):
    spec = fm.FORMATION_PRESETS[name]
    for radius in spec.R:
        assert theory.routh_hurwitz(theory.single_agent_characteristic_polynomial(radius, spec.omega)).stable


@pytest.mark.parametrize("name", ["paper-1", "paper-2", "paper-3"])
def test_full_linearisation_has_one_zero_and_is_otherwise_stable(name):
    spec = fm.FORMATION_PRESETS[name]
    eigenvalues = np.linalg.eigvals(theory.formation_jacobian(spec))
    by_size = eigenvalues[np.argsort(np.abs(eigenvalues))]
    assert abs(by_size[0]) < 1e-6 and abs(by_size[1]) > 1e-3
    rate = theory.decay_rate(eigenvalues)
    # Coupling of gaps and radii can only slow the loop down relative to the reduced models.
    reduced = min(
        theory.layout_decay_rate(spec.d),
        min(-np.roots(theory.single_agent_characteristic_polynomial(r, spec.omega)).real.max() for r in spec.R),
    )
    assert 0 < rate <= reduced + 1e-9


def test_linear_convergence_time():
    assert theory.linear_convergence_time(0.5, 100.0) == pytest.approx(math.log(100) / 0.5)
    assert theory.linear_convergence_time(-0.1) == math.inf
    with pytest.raises(ValueError, match="factor"):
        theory.linear_convergence_time(1.0, 0.5)


# ---------------------------------------------------------------------------- gain tuning
@pytest.mark.parametrize("name", ["paper-1", "paper-2", "paper-3"])
def test_tuned_layout_gains_beat_the_default(name):
    gaps = fm.FORMATION_PRESETS[name].d
    tuned = theory.tune_layout_gains(gaps)
    assert 0.05 <= tuned.lam1 <= 5.0 and 0.05 <= tuned.lam2 <= 5.0
    assert tuned.decay_rate == pytest.approx(theory.layout_decay_rate(gaps, tuned.lam1, tuned.lam2), rel=1e-9)
    assert tuned.decay_rate > 1.5 * theory.layout_decay_rate(gaps, 1.0, 1.0)
    # No grid point of a finer independent search does better.
    grid = np.geomspace(0.05, 5.0, 40)
    best = max(theory.layout_decay_rate(gaps, a, b) for a in grid for b in grid)
    assert tuned.decay_rate >= best - 1e-9


def test_tuned_gains_also_speed_up_the_full_loop_on_paper_2():
    spec = fm.FORMATION_PRESETS["paper-2"]
    tuned = theory.tune_layout_gains(spec.d)
    default_rate = theory.decay_rate(np.linalg.eigvals(theory.formation_jacobian(spec)))
    tuned_rate = theory.decay_rate(
        np.linalg.eigvals(theory.formation_jacobian(spec, ExpertGains(lam1=tuned.lam1, lam2=tuned.lam2)))
    )
    assert tuned_rate > 1.2 * default_rate


def test_tune_rejects_bad_bounds():
    with pytest.raises(ValueError, match="lam1_bounds"):
        theory.tune_layout_gains(np.full(4, TWO_PI / 4), lam1_bounds=(2.0, 1.0))


# ---------------------------------------------------------------------------- equilibria
def circling_state(spec, gaps, first_angle=0.3):
    angles = first_angle + np.concatenate([[0.0], np.cumsum(gaps[:-1])])
    positions = spec.R[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    velocities = spec.omega * np.stack([-positions[:, 1], positions[:, 0]], axis=-1)
    return positions, velocities


def test_equilibrium_predicates_on_constructed_states():
    spec = fm.FORMATION_PRESETS["paper-2"]
    desired = circling_state(spec, spec.d)
    wound = circling_state(spec, 2 * spec.d)
    assert theory.is_desired_formation(desired, spec, tol=1e-9)
    assert not theory.is_wound_formation(desired, spec, tol=1e-9)
    assert theory.state_winding_number(wound) == 2
    assert theory.is_wound_formation(wound, spec, tol=1e-9) and not theory.is_desired_formation(wound, spec)
    moved = (desired[0] * 1.05, desired[1])
    assert not theory.is_desired_formation(moved, spec, tol=1e-2)
    # A batch (2, N, 2) gives one answer per env.
    batch = (np.stack([desired[0], moved[0]]), np.stack([desired[1], moved[1]]))
    np.testing.assert_array_equal(theory.is_desired_formation(batch, spec), [True, False])

    at_target = (np.zeros((6, 2)), np.zeros((6, 2)))
    assert theory.is_rest_at_target(at_target) and not theory.is_partial_collapse(at_target, spec)
    collapsed_positions = desired[0].copy()
    collapsed_positions[2] = 0.0
    partial = (collapsed_positions, np.zeros((6, 2)))  # Ω = 1: agents at rest rest at R
    assert theory.is_partial_collapse(partial, spec) and not theory.is_rest_at_target(partial)
    assert not theory.is_partial_collapse((desired[0], np.zeros((6, 2))), spec)


def test_rest_radius_balances_the_radial_term():
    for omega, sigma in [(-0.2, -1.0), (0.5, 0.0), (0.5, 1.0)]:
        rho = theory.rest_radius(1.0, omega, 1.0, sigma)
        assert -(rho - 1.0) * rho**sigma - omega * (omega - 1) == pytest.approx(0.0, abs=1e-10)
    assert theory.rest_radius(1.0, -0.2) == pytest.approx(1.0 / 1.24)
    assert theory.rest_radius(0.7, 1.0) == 0.7
    # (ρ - 1) ρ = -2 has no positive root: no agent can rest away from the target.
    assert math.isnan(theory.rest_radius(1.0, 2.0, 1.0, 1.0))


def test_desired_formation_is_an_equilibrium_of_the_controller():
    spec = fm.FORMATION_PRESETS["paper-1"]
    env = fm.batched_env(1, formation=spec, target="static", dt=0.001, max_steps=10)
    positions, velocities = circling_state(spec, spec.d)
    env.reset(options={"positions": positions, "velocities": velocities})
    assert theory.is_desired_formation(env, spec, tol=1e-9)
    # The law's acceleration is exactly the centripetal one that keeps the circle.
    world = fm.geometry.from_frenet(env.expert_actions(), env.geometry.heading)
    np.testing.assert_allclose(world, -spec.omega**2 * positions[None], atol=1e-12)


def test_predicates_reject_bad_input():
    spec = fm.FORMATION_PRESETS["paper-1"]
    with pytest.raises(ValueError, match="agents"):
        theory.is_desired_formation((np.zeros((4, 2)), np.zeros((4, 2))), spec)
    with pytest.raises(ValueError, match="tol"):
        theory.is_rest_at_target((np.zeros((6, 2)), np.zeros((6, 2))), tol=-1.0)
    with pytest.raises(TypeError, match="state"):
        theory.is_rest_at_target(42)


# ---------------------------------------------------------------------------- command line
def test_analyze_cli_prints_verdicts(capsys):
    assert run_analyze(["--formation", "paper-2"]) == 0
    out = capsys.readouterr().out
    assert "slowest gap decay rate 0.5000" in out
    assert "time to shrink gap errors 100x: 9.21" in out
    assert "-> stable" in out and "full loop locally stable" in out


def test_analyze_cli_polygon_and_tuning(capsys):
    assert run_analyze(["--formation", "polygon:5:2:0.5", "--tune"]) == 0
    out = capsys.readouterr().out
    assert "N=5" in out and "tuned layout gains" in out


def test_analyze_cli_errors(capsys):
    assert run_analyze(["--formation", "hexagon"]) == 2
    assert "unknown formation 'hexagon'" in capsys.readouterr().err
    assert run_analyze(["--formation", "polygon:x"]) == 2
    assert run_analyze(["--formation", "paper-1", "--lam1", "-1"]) == 2
    assert "lam1" in capsys.readouterr().err
    assert run_analyze([]) == 2
