"""The counter-based standard normals of the sensing noise (formation_marl.normals): their
distribution, the scalar formula against the array one, and the compiled kernel's draws
against the numpy path's."""

import math

import numpy as np
import pytest

import formation_marl as fm
from formation_marl import normals

COUNT = 2_000_000


def normal_cdf(x):
    return 0.5 * (1.0 + np.vectorize(math.erf)(np.asarray(x) / math.sqrt(2.0)))


@pytest.fixture(scope="module")
def draws():
    return normals.standard_normals(20261216, COUNT)


def test_the_draws_have_the_moments_of_a_standard_normal(draws):
    error = 1.0 / math.sqrt(COUNT)
    assert abs(draws.mean()) < 5 * error
    # Var(s²) = 2 for a standard normal; the kurtosis E[x⁴] = 3 (Var(x⁴) = 96).
    assert abs(draws.var() - 1.0) < 5 * math.sqrt(2.0) * error
    assert abs((draws**4).mean() - 3.0) < 5 * math.sqrt(96.0) * error
    assert abs((draws**3).mean()) < 5 * math.sqrt(15.0) * error


def test_the_draws_follow_the_normal_cdf_through_the_wedges_and_the_tail(draws):
    # Kolmogorov-Smirnov distance against Φ (critical value 1.63 / sqrt(n) at 1%).
    ordered = np.sort(draws[:200_000])
    cdf = normal_cdf(ordered)
    n = ordered.size
    distance = max((np.arange(1, n + 1) / n - cdf).max(), (cdf - np.arange(n) / n).max())
    assert distance < 1.63 / math.sqrt(n)
    # The tail beyond the ziggurat's right edge r comes from its own sampler, retried
    # until accepted: its mass is erfc(r / sqrt 2) (a sampler that gave up on a rejected
    # try and started over would lose 7% of it) and its mean excess that of the normal tail.
    r = normals.TAIL_START
    chunks = [normals.standard_normals(key, 4_000_000) for key in range(10)]
    beyond = np.concatenate([np.abs(chunk)[np.abs(chunk) > r] for chunk in chunks])
    total = 10 * 4_000_000
    mass = math.erfc(r / math.sqrt(2.0))
    assert abs(beyond.size / total - mass) < 4.5 * math.sqrt(mass / total)
    density = math.exp(-0.5 * r * r) / math.sqrt(2.0 * math.pi)
    mean_excess = density / (0.5 * mass) - r  # E[X - r | X > r] = φ(r) / (1 - Φ(r)) - r
    assert beyond.mean() - r == pytest.approx(mean_excess, rel=0.05)


def test_neighbouring_draws_are_uncorrelated(draws):
    # The two halves of one 64-bit word, and draws one word apart.
    bound = 5.0 / math.sqrt(COUNT / 2)
    assert abs(np.corrcoef(draws[0::2], draws[1::2])[0, 1]) < bound
    assert abs(np.corrcoef(draws[:-2:2], draws[2::2])[0, 1]) < bound
    assert abs(np.corrcoef(normals.standard_normals(1, 200_000), normals.standard_normals(2, 200_000))[0, 1]) < 5.0 / math.sqrt(200_000)


def test_a_draw_depends_only_on_its_key_and_index():
    whole = normals.standard_normals(7, 1000)
    np.testing.assert_array_equal(normals.standard_normals(7, 100, start=400), whole[400:500])
    assert not np.array_equal(normals.standard_normals(8, 1000), whole)


def test_the_scalar_formula_equals_the_array_one_on_the_fast_and_the_slow_path():
    key = 99
    values = normals.standard_normals(key, 20_000)
    key2 = normals.derived_key(key)
    with np.errstate(over="ignore"):
        words = normals.pair_bits(np.uint64(key), np.arange(10_000, dtype=np.uint64))
    halves = np.stack([words & np.uint64(0xFFFFFFFF), words >> np.uint64(32)], axis=1).reshape(-1).astype(np.uint32)
    slow = np.flatnonzero((halves >> np.uint32(9)) >= normals.INNER_LIMIT[halves & np.uint32(255)])
    layers = halves[slow] & np.uint32(255)
    assert slow.size > 100 and (layers == 0).any() and (layers > 0).any()  # wedges and the tail
    checked = np.concatenate([np.arange(50), slow])
    with np.errstate(over="ignore"):
        scalar = [normals.normal_of_bits(halves[i], key2, np.uint64(i)) for i in checked]
    np.testing.assert_array_equal(np.array(scalar), values[checked])


def test_odd_counts_are_refused():
    with pytest.raises(ValueError, match="count and start must be even, got count=3, start=0"):
        normals.standard_normals(1, 3)


@pytest.mark.skipif(not fm.fused.numba_available(), reason="numba")
def test_the_compiled_kernel_writes_the_draws_of_the_numpy_formula():
    draws = {}
    for backend in ("numba", "numpy"):
        env = fm.batched_env(70, backend=backend, observation_noise=0.02)
        env.reset(seed=4)
        env.step(np.zeros((70, 6, 2)))
        draws[backend] = env.perturbations._draws.copy()
    np.testing.assert_array_equal(draws["numba"], draws["numpy"])
    assert draws["numpy"].std() == pytest.approx(1.0, rel=0.05)
