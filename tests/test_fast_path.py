"""The fused numba kernel against the numpy fallback, float32 against float64, and the
batched env against the PettingZoo env (one physics path)."""

import numpy as np
import pytest

import formation_marl as fm
from baselines.policies import LimitCycleExpert
from formation_marl import fused, jit
from formation_marl.simulator import BACKEND_VARIABLE, FormationSimulator, resolve_backend

pytest.importorskip("numba")

# float64: the two paths share every formula; only libm rounding and the order of a
# team reward's sum may differ.
FLOAT64_TOLERANCE = 1e-12
# float32 against float64 over FLOAT32_STEPS steps (documented in docs/performance.md),
# relative to 1 + max|x| of each output. Measured worst case over every output: 6.4e-7
# (rate_error) for float32 against float64, 4.3e-7 for the numba against the numpy float32
# path (paper-2, circle target, expert); the tolerance is about 10x that.
FLOAT32_STEPS = 50
FLOAT32_TOLERANCE = 6e-6


@pytest.fixture(autouse=True)
def _no_backend_override(monkeypatch):
    # These tests choose backends themselves; FORMATION_MARL_BACKEND would turn off the
    # compiled expert inside them.
    monkeypatch.delenv(BACKEND_VARIABLE, raising=False)


def run(backend, steps=40, num_envs=3, seed=0, policy="random", **config):
    """Observations, rewards, flags and infos of `steps` steps, stacked."""
    env = fm.batched_env(num_envs, backend=backend, **config)
    assert env.backend == backend
    observations, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    expert = LimitCycleExpert(env)
    record = {"observations": [observations.copy()], "rewards": [], "terminated": [], "truncated": [], "state": []}
    for _ in range(steps):
        if policy == "random":
            actions = rng.uniform(-25.0, 25.0, size=(num_envs, env.num_agents, 2))  # some clipped
        else:
            actions = expert.act(observations)
        observations, rewards, terminated, truncated, infos = env.step(actions)
        record["observations"].append(observations.copy())
        record["rewards"].append(rewards)
        record["terminated"].append(terminated)
        record["truncated"].append(truncated)
        record["state"].append(np.concatenate([env.positions, env.velocities], axis=-1))
        for key in ("radial_error", "gap_error", "prev_gap_error", "rate_error", "speed_error", "out_of_bounds"):
            record.setdefault(key, []).append(infos[key])
        if "final_observation" in infos:
            record.setdefault("final_observation", []).append(infos["final_observation"])
    return {key: np.stack(value) for key, value in record.items()}


def assert_runs_agree(first, second, tolerance):
    assert first.keys() == second.keys()
    for key in first:
        if first[key].dtype == bool:
            np.testing.assert_array_equal(first[key], second[key], err_msg=key)
        else:
            scale = 1.0 + np.abs(first[key]).max()
            np.testing.assert_allclose(first[key], second[key], rtol=0, atol=tolerance * scale, err_msg=key)


@pytest.mark.parametrize(
    "config",
    [
        dict(formation="paper-1", target="static"),
        dict(formation="paper-2", target="circle", reward="team", max_steps=15),
        dict(formation="paper-3", target="figure-eight", action_frame="world", reward="imitation"),
        dict(formation="paper-2", target="constant-velocity", action_frame="world", bound=4.0),
        # Every perturbation knob (docs/challenges.md): both backends get the same draws.
        dict(formation="paper-1", max_acceleration=[0.3, 0.5, 1.0, 2.0, 20.0, 0.8]),
        dict(formation="paper-2", target="circle", observation_noise=0.05, max_steps=15),
        dict(formation="paper-3", target="figure-eight", action_frame="world", observation_noise=0.1, reward="imitation"),
        dict(formation="paper-1", action_noise=0.5, reward="team"),
        dict(formation="paper-2", observation_delay=3, max_steps=12),
        dict(formation="paper-3", observation_delay=2, observation_noise=0.02, reward="imitation", max_steps=25),
        dict(formation="paper-1", disturbance={"kind": "constant", "acceleration": [0.2, -0.1]}),
        dict(formation="paper-2", disturbance={"kind": "gusts", "scale": 0.5, "correlation_time": 1.0}, max_steps=15),
        dict(formation="paper-1", disturbance={"kind": "gusts", "scale": 0.5, "correlation_time": 0.5, "per_agent": True}),
    ],
)
@pytest.mark.parametrize("policy", ["random", "expert"])
def test_numba_and_numpy_paths_agree_in_float64(config, policy):
    numba_run = run("numba", policy=policy, **config)
    numpy_run = run("numpy", policy=policy, **config)
    assert_runs_agree(numba_run, numpy_run, FLOAT64_TOLERANCE)


def test_parallel_and_serial_kernels_agree():
    num_envs = fused.PARALLEL_MIN_AGENTS // 6
    parallel = fm.batched_env(num_envs, formation="paper-2", target="circle")
    serial = fm.batched_env(num_envs, formation="paper-2", target="circle")
    assert parallel._kernels.first_pass is fused._PARALLEL[0]
    serial._kernels.first_pass, serial._kernels.second_pass = fused._SERIAL
    parallel.reset(seed=3)
    serial.reset(seed=3)
    actions = np.random.default_rng(3).uniform(-3.0, 3.0, size=(num_envs, 6, 2))
    for _ in range(5):
        first = parallel.step(actions)
        second = serial.step(actions)
        for a, b in zip(first[:4], second[:4]):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("num_envs, noise", [(2, 0.0), (fused.PARALLEL_MIN_AGENTS // 6 + 1, 0.0), (80, 0.01)])
def test_the_kernel_s_angles_are_numpy_s_arctan2_bit_for_bit(num_envs, noise):
    # Whether the kernel's threads compute the angles or numpy does between the passes
    # (fused.kernel_angles_are_numpys), the angle planes are np.arctan2 of the relative positions.
    env = fm.batched_env(num_envs, formation="paper-3", target="circle", observation_noise=noise)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(30):  # random accelerations end episodes: the auto-reset's refresh is covered too
        env.step(rng.uniform(-4.0, 4.0, size=(num_envs, env.num_agents, 2)))
        work = env._kernels.work
        np.testing.assert_array_equal(work[fused._ANGLE], np.arctan2(work[fused._REL_Y], work[fused._REL_X]))
        if noise:
            for x, y, angle in zip(fused._MEASURED_X, fused._MEASURED_Y, fused._MEASURED_ANGLE):
                np.testing.assert_array_equal(work[angle], np.arctan2(work[y], work[x]))


def test_float32_agrees_with_float64_within_the_stated_tolerance():
    config = dict(formation="paper-2", target="circle")
    wide = run("numba", steps=FLOAT32_STEPS, policy="expert", **config)
    narrow = run("numba", steps=FLOAT32_STEPS, policy="expert", dtype="float32", **config)
    assert narrow["observations"].dtype == np.float32 and narrow["rewards"].dtype == np.float32
    assert_runs_agree(wide, narrow, FLOAT32_TOLERANCE)
    numpy_narrow = run("numpy", steps=FLOAT32_STEPS, policy="expert", dtype="float32", **config)
    assert_runs_agree(narrow, numpy_narrow, FLOAT32_TOLERANCE)


def test_non_finite_outputs_are_caught_by_both_paths():
    # A finite state whose observations and rewards overflow on the next step.
    results = []
    for backend in ("numba", "numpy"):
        env = fm.batched_env(2, backend=backend, bound=1e308)
        env.reset(seed=0)
        env.velocities[1] = 1e300  # one env blows up, the other does not
        env._refresh()
        observations, rewards, terminated, _, infos = env.step(np.zeros((2, 6, 2)))
        results.append((observations, rewards, terminated, infos["non_finite"]))
        assert np.all(np.isfinite(observations)) and np.all(np.isfinite(rewards))
    for first, second in zip(*results):
        np.testing.assert_array_equal(first, second)
    np.testing.assert_array_equal(results[0][3], [False, True])


def test_batched_env_equals_the_pettingzoo_env_step_by_step():
    config = dict(formation="paper-2", target="circle", max_steps=30)
    parallel = fm.parallel_env(**config, space_dtype="float64")
    batched = fm.batched_env(1, **config)
    observations, _ = parallel.reset(seed=42)
    batched_observations, _ = batched.reset(seed=42)
    expert = LimitCycleExpert(parallel)
    for _ in range(30):
        for i, agent in enumerate(parallel.possible_agents):
            np.testing.assert_array_equal(observations[agent], batched_observations[0, i])
        actions = expert.act(observations)
        observations, rewards, terminated, truncated, infos = parallel.step(actions)
        batch = np.stack([actions[agent] for agent in parallel.possible_agents])[None]
        batched_observations, batched_rewards, batched_terminated, batched_truncated, batched_infos = batched.step(
            batch
        )
        for i, agent in enumerate(parallel.possible_agents):
            assert rewards[agent] == batched_rewards[0, i]
            assert terminated[agent] == batched_terminated[0] and truncated[agent] == batched_truncated[0]
            assert infos[agent]["radial_error"] == batched_infos["radial_error"][0, i]
        if truncated["agent_0"]:
            # The batched env auto-resets; compare the last observation of the episode.
            batched_observations = batched_infos["final_observation"]
    assert truncated["agent_0"] and parallel.agents == []


def test_backend_selection(monkeypatch):
    monkeypatch.delenv(BACKEND_VARIABLE, raising=False)
    assert fm.batched_env(1).backend == "numba"
    assert fm.batched_env(1, backend="numpy").backend == "numpy"
    monkeypatch.setenv(BACKEND_VARIABLE, "numpy")
    assert fm.batched_env(1).backend == "numpy"
    assert fm.batched_env(1, backend="numba").backend == "numba"  # an explicit choice wins
    monkeypatch.setenv(BACKEND_VARIABLE, "fortran")
    with pytest.raises(ValueError, match=BACKEND_VARIABLE):
        fm.batched_env(1)
    monkeypatch.delenv(BACKEND_VARIABLE)
    with pytest.raises(ValueError, match="backend"):
        fm.batched_env(1, backend="cuda")
    monkeypatch.setattr(jit, "numba", None)
    monkeypatch.setattr(fused, "numba", None)
    assert resolve_backend("auto") == "numpy"
    with pytest.raises(ImportError, match="fast"):
        resolve_backend("numba")
    with pytest.raises(ImportError, match="fast"):
        FormationSimulator(1, fm.EnvConfig(backend="numba"))


def test_kernel_refuses_a_layout_it_does_not_write():
    layout = fm.ObservationLayout(fm.ObservationLayout.for_action_frame("frenet").fields + (("extra", 1, "?"),))
    with pytest.raises(ValueError, match="extra"):
        fused.layout_offsets(layout)


def test_compiled_expert_equals_the_numpy_expert(monkeypatch):
    from formation_marl.controller import ExpertGains, expert_action

    gains = ExpertGains(lam1=0.7, lam2=1.3, mu=2.0, sigma=-0.5)
    for frame in ("frenet", "world"):
        env = fm.batched_env(70, formation="paper-3", target="figure-eight", action_frame=frame)  # parallel loop
        observations, _ = env.reset(seed=5)
        for batch in (observations, observations[0], observations[0, 0], observations.astype(np.float32)):
            compiled = fused.compiled_expert_action(batch, env.layout, np.array([0.7, 1.3, 2.0, -0.5]))
            assert compiled is not None and compiled.shape == batch.shape[:-1] + (2,) and compiled.dtype == batch.dtype
            monkeypatch.setenv(BACKEND_VARIABLE, "numpy")
            reference = expert_action(batch, env.layout, gains)
            monkeypatch.delenv(BACKEND_VARIABLE)
            # In float32 the compiled loop rounds once at the end, numpy at every operation.
            tolerance = FLOAT64_TOLERANCE if batch.dtype == np.float64 else 1e-5
            np.testing.assert_allclose(compiled, reference, rtol=0, atol=tolerance * (1 + np.abs(reference).max()))
            np.testing.assert_array_equal(expert_action(batch, env.layout, gains), compiled)
    # Not the kernel's layout, or not a float array: the numpy path runs.
    assert fused.compiled_expert_action(observations.tolist(), env.layout, np.ones(4)) is None
    assert fused.compiled_expert_action(observations.astype(np.int64), env.layout, np.ones(4)) is None
