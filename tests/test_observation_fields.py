"""An observation field is its entry in OBSERVATION_FIELDS and the line of
formulas.local_observation that writes it: the fused kernel, the numpy builder, the expert
and the prediction find it by name, so none of them can miss a field or write it to
another field's columns."""

import inspect
import math
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import formation_marl as fm
from formation_marl import formulas, fused, jit
from formation_marl.controller import ExpertGains, expert_action
from formation_marl.geometry import compute_geometry
from formation_marl.observation import (
    OBSERVATION_FIELDS,
    WORLD_HEADING_FIELD,
    FieldColumns,
    ObservationLayout,
    build_observations,
)
from formation_marl.prediction import predict_observations
from tests.test_observation import RELATIVE, SPEC, TARGET, VELOCITIES, hand_observation, target_state

FIELD_NAMES = tuple(name for name, _, _ in OBSERVATION_FIELDS)
WORLD = ObservationLayout.for_action_frame("world")
# The fields in the opposite order: no field keeps its columns, so a value written or read
# by position instead of by name lands in another field.
REVERSED = ObservationLayout(tuple(reversed(OBSERVATION_FIELDS)))


def formula_inputs(rng):
    """Random finite keyword inputs of ``local_observation`` for one agent."""
    angle = rng.uniform(-math.pi, math.pi)
    names = list(inspect.signature(formulas.local_observation).parameters)[2:]  # after out, columns
    inputs = {name: float(rng.normal()) for name in names}
    inputs.update(cos=math.cos(angle), sin=math.sin(angle), distance=float(rng.uniform(0.5, 2.0)))
    return inputs


def columns_of(layout, names):
    return {column for name in names for column in range(layout[name].start, layout[name].stop)}


class RecordingRow:
    """A row that records every column written to it."""

    def __init__(self):
        self.writes = []

    def __setitem__(self, column, value):
        self.writes.append(column)


def test_field_columns_are_the_field_list():
    assert FieldColumns._fields == FIELD_NAMES
    assert WORLD.field_columns == ObservationLayout.for_action_frame("frenet").field_columns == fused.FIELD_COLUMNS
    assert REVERSED.field_columns == tuple(REVERSED[name].start for name in FIELD_NAMES)
    with pytest.raises(KeyError, match="unknown observation field 'angular_rate'"):
        _ = ObservationLayout(OBSERVATION_FIELDS[:-1]).field_columns


@pytest.mark.parametrize("layout", [WORLD, REVERSED], ids=["world", "reversed"])
def test_the_formula_writes_every_column_of_every_field_once_and_nothing_else(layout):
    row = RecordingRow()
    formulas.local_observation(row, layout.field_columns, **formula_inputs(np.random.default_rng(0)))
    assert sorted(row.writes) == sorted(columns_of(layout, FIELD_NAMES))


@pytest.mark.parametrize("layout", [WORLD, REVERSED], ids=["world", "reversed"])
def test_the_compiled_formula_writes_the_same_row_as_the_numpy_one(layout):
    pytest.importorskip("numba")
    rng = np.random.default_rng(1)
    for _ in range(5):
        inputs = formula_inputs(rng)
        compiled, reference = np.full(layout.size, np.nan), np.full(layout.size, np.nan)
        fused._local_observation(compiled, layout.field_columns, **inputs)
        formulas.local_observation(reference, layout.field_columns, **inputs)
        np.testing.assert_allclose(compiled, reference, rtol=0, atol=1e-12)
        written = np.flatnonzero(~np.isnan(compiled))
        np.testing.assert_array_equal(written, sorted(columns_of(layout, FIELD_NAMES)))


@pytest.mark.parametrize("action_frame", ["frenet", "world"])
def test_the_fused_kernel_writes_every_field_of_the_layout_by_name(action_frame):
    """The kernel writes into a NaN-filled observation array (a masked in-place refresh):
    every column of each refreshed environment is written, to the value of its field
    computed by hand, and the other environment is left alone."""
    pytest.importorskip("numba")
    layout = ObservationLayout.for_action_frame(action_frame)
    config = fm.EnvConfig.from_kwargs(dict(formation=SPEC, target=TARGET, action_frame=action_frame, backend="numba"))
    num_envs, num_agents = 3, len(RELATIVE)
    gains = ExpertGains()
    kernels = fused.FusedKernels(
        config, num_envs, layout, (gains.lam1, gains.lam2, gains.mu, gains.sigma), SPEC.R.copy(), SPEC.d.copy()
    )
    target = tuple(np.repeat(part[None], num_envs, axis=0) for part in target_state(0.0))
    positions = np.repeat((RELATIVE + target[0][0])[None], num_envs, axis=0)
    velocities = np.repeat(VELOCITIES[None], num_envs, axis=0).copy()
    observations = np.full((num_envs, num_agents, layout.size), np.nan)
    errors = tuple(np.zeros((num_envs, num_agents)) for _ in formulas.ERROR_NAMES)
    current = (observations, errors, np.zeros((num_envs, num_agents), dtype=bool), np.zeros(num_envs, dtype=bool))
    mask = np.array([True, False, True])
    kernels.refresh(
        positions, velocities, np.zeros(num_envs, dtype=np.int64), np.zeros((num_envs, num_agents, 2)), target,
        mask, current, in_place=True,
    )  # fmt: skip
    assert np.isnan(observations[1]).all()
    assert not np.isnan(observations[mask]).any()
    for agent in range(num_agents):
        expected = hand_observation(positions[0], velocities[0], 0.0, agent)
        for name, _, _ in layout.fields:
            np.testing.assert_allclose(
                np.atleast_1d(layout.get(observations[0, agent], name)), expected[name], rtol=1e-10, atol=1e-12,
                err_msg=f"agent {agent} {name}",
            )  # fmt: skip
    np.testing.assert_array_equal(observations[0], observations[2])


def reversed_observations(observations, layout):
    """``observations`` of ``layout`` rewritten in the :data:`REVERSED` layout, field by field."""
    out = np.empty(observations.shape[:-1] + (REVERSED.size,))
    for name in layout.slices:
        if name in REVERSED.slices:
            out[..., REVERSED[name]] = observations[..., layout[name]]
    return out


def test_builder_expert_and_prediction_read_and_write_by_name():
    env = fm.batched_env(4, formation="paper-3", target="figure-eight", backend="numpy")
    observations, _ = env.reset(seed=3)
    layout = env.layout
    target_position, target_velocity, target_acceleration = env.target_state
    built = np.full(observations.shape[:-1] + (REVERSED.size,), np.nan)
    build_observations(
        REVERSED, compute_geometry(env.positions, env.velocities, target_position, target_velocity),
        target_acceleration, env.radii, env.gaps, env.omega, built,
    )  # fmt: skip
    np.testing.assert_array_equal(built, reversed_observations(observations, layout))
    gains = ExpertGains(lam1=0.7, lam2=1.3, mu=2.0, sigma=-0.5)
    np.testing.assert_array_equal(expert_action(built, REVERSED, gains), expert_action(observations, layout, gains))
    action = np.random.default_rng(4).normal(size=observations.shape[:-1] + (2,))
    predicted, turn = predict_observations(observations, layout, action, 0.05)
    predicted_reversed, turn_reversed = predict_observations(built, REVERSED, action, 0.05)
    np.testing.assert_array_equal(turn_reversed, turn)
    np.testing.assert_array_equal(predicted_reversed, reversed_observations(predicted, layout))


def test_the_kernel_refuses_layouts_whose_fields_or_columns_differ():
    with pytest.raises(ValueError, match=r"unknown \['extra'\]"):
        fused.layout_offsets(ObservationLayout(OBSERVATION_FIELDS + (("extra", 1, "?"),)))
    with pytest.raises(ValueError, match=r"missing \['angular_rate'\]"):
        fused.layout_offsets(ObservationLayout(OBSERVATION_FIELDS[:-1]))
    assert fused.layout_offsets(WORLD) == (fused.FIELD_COLUMNS, WORLD[WORLD_HEADING_FIELD[0]].start)
    assert fused.compiled_expert_action(np.zeros((2, REVERSED.size)), REVERSED, np.ones(4)) is None


def test_every_cached_kernel_is_named_by_the_sources_it_compiles():
    """numba invalidates a kernel's disk cache only when fused.py changes; the digest in each
    cached kernel's name covers the formulas and the layout compiled into it."""
    numba = pytest.importorskip("numba")
    dispatchers = [value for value in vars(fused).values() if isinstance(value, numba.core.dispatcher.Dispatcher)]
    dispatchers += [*fused._SERIAL, *fused._PARALLEL, fused._EXPERT_SERIAL, fused._EXPERT_PARALLEL]
    digested = {Path(module.__file__) for module in jit.KERNEL_SOURCES}
    assert {Path(formulas.__file__), Path(fm.geometry.__file__), Path(fm.observation.__file__)} <= digested
    for dispatcher in dispatchers:
        function = dispatcher.py_func
        if dispatcher.targetoptions.get("inline") == "always":
            # A formula: compiled into the kernels, never cached on its own.
            assert Path(function.__code__.co_filename) in digested, function.__qualname__
            assert isinstance(dispatcher._cache, numba.core.caching.NullCache), function.__qualname__
        else:
            assert function.__qualname__.endswith("_" + jit.SOURCES_DIGEST), function.__qualname__


NEW_FIELD_SCRIPT = textwrap.dedent(
    """
    import os
    import sys
    import numpy as np
    import formation_marl as fm
    from baselines.policies import LimitCycleExpert

    assert fm.__file__.startswith(os.getcwd()), fm.__file__
    results = {}
    for backend in ("numba", "numpy"):
        env = fm.batched_env(3, formation="paper-2", target="circle", backend=backend, reward="imitation")
        observations, _ = env.reset(seed=0)
        for _ in range(3):
            observations, *_ = env.step(LimitCycleExpert(env).act(observations))
        results[backend] = observations
    np.testing.assert_allclose(results["numba"], results["numpy"], rtol=0, atol=1e-12)
    if sys.argv[1] == "with-speed":
        speed = np.linalg.norm(env.layout.get(observations, "target_velocity"), axis=-1)
        np.testing.assert_allclose(env.layout.get(results["numba"], "speed"), speed, rtol=0, atol=1e-12)
    print(results["numba"].shape[-1])
    """
)


@pytest.mark.slow
def test_a_new_field_needs_its_entry_and_its_formula_only(tmp_path):
    """Adds a field to a copy of the package (the entry and one formula line) and runs both
    backends, on a numba cache that holds the same kernels compiled for the old layout."""
    root = Path(__file__).resolve().parents[1]
    for package in ("formation_marl", "baselines"):
        shutil.copytree(root / package, tmp_path / package, ignore=shutil.ignore_patterns("*.nbi", "*.nbc"))
    environment = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"), PYTHONPATH=str(tmp_path))
    environment.pop("FORMATION_MARL_BACKEND", None)

    def run(argument):
        done = subprocess.run(
            [sys.executable, "-c", NEW_FIELD_SCRIPT, argument], cwd=tmp_path, env=environment, capture_output=True,
            text=True,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]
        return int(done.stdout)

    def edit(path, anchor, addition):
        text = path.read_text(encoding="utf-8")
        assert text.count(anchor) == 1, f"{path.name}: anchor {anchor!r} not found once"
        path.write_text(text.replace(anchor, anchor + addition), encoding="utf-8")

    size = run("as-is")
    edit(tmp_path / "formation_marl" / "observation.py", '    ("angular_rate", 1, "dα_i/dt = (p̄ × v̄) / ρ²"),\n',
         '    ("speed", 1, "‖v̄_i‖"),\n')  # fmt: skip
    edit(tmp_path / "formation_marl" / "formulas.py", "    out[columns.angular_rate] = angular_rate\n",
         "    out[columns.speed] = vector_norm(velocity_x, velocity_y)\n")  # fmt: skip
    # The formula line uses vector_norm, which formulas.py imports already.
    assert "    vector_norm,\n" in (tmp_path / "formation_marl" / "formulas.py").read_text(encoding="utf-8")
    assert run("with-speed") == size + 1
