"""Bad-input catalogue: every public entry point, fed wrong types, wrong shapes, NaN/inf,
empty and huge values, gives a clear error that names the field (the exact fragment is
asserted). Cases already covered in test_spec.py, test_simulator.py, test_pettingzoo.py and
test_eval.py are not repeated here.

A known unclear error is marked ``xfail(strict=True)`` with a reason that says the fix; it
turns into a failure (XPASS) once fixed, so the marker goes. None is open at present.
"""

from __future__ import annotations

import math
import os
import re
from typing import Any, Callable, Dict, List, Tuple

import numpy as np
import pytest

import formation_marl as fm
from baselines import LimitCycleExpert, RandomPolicy
from baselines.checkpoints import PolicyLoadError, save_mlp_checkpoint
from baselines.networks import build_mlp
from eval.policies import make_policy
from eval.report_files import write_report
from formation_marl.io import atomic_write_text
from formation_marl.spec import FormationSpec
from formation_marl.vec_env import sb3_vec_env
from formation_marl_cli.main import main

PI = math.pi
NAN, INF = float("nan"), float("inf")


def raises(error: type, fragment: str, call: Callable[[], Any]) -> None:
    with pytest.raises(error, match=re.escape(fragment)):
        call()


# ---------------------------------------------------------------- FormationSpec and its constructors
SPEC_CASES: List[Tuple[str, Callable[[], Any], type, str]] = [
    ("R string", lambda: FormationSpec(R="ab", d=[PI, PI], omega=0), TypeError, "FormationSpec.R must be a sequence of numbers, got 'ab'"),
    ("R dict", lambda: FormationSpec(R={1: 2}, d=[PI, PI], omega=0), TypeError, "FormationSpec.R must be a sequence of numbers"),
    ("R complex", lambda: FormationSpec(R=[1j, 1], d=[PI, PI], omega=0), TypeError, "FormationSpec.R must be a sequence of numbers"),
    ("R ragged", lambda: FormationSpec(R=[1, [1, 2]], d=[PI, PI], omega=0), TypeError, "FormationSpec.R must be a sequence of numbers"),
    ("R None", lambda: FormationSpec(R=None, d=[PI, PI], omega=0), ValueError, "FormationSpec.R must be one-dimensional, got shape ()"),
    ("R empty", lambda: FormationSpec(R=[], d=[], omega=0), ValueError, "FormationSpec needs N >= 2 agents, got N = 0"),
    ("R inf", lambda: FormationSpec(R=[1, INF], d=[PI, PI], omega=0), ValueError, "FormationSpec.R must be finite, got [1.0, inf]"),
    ("d inf", lambda: FormationSpec(R=[1, 1], d=[INF, 1], omega=0), ValueError, "FormationSpec.d must be finite, got [inf, 1.0]"),
    ("d nan", lambda: FormationSpec(R=[1, 1], d=[NAN, PI], omega=0), ValueError, "FormationSpec.d must be finite"),
    ("d huge", lambda: FormationSpec(R=[1, 1], d=[1e300, 1.0], omega=0), ValueError, "FormationSpec.d must sum to 2π"),
    ("d string", lambda: FormationSpec(R=[1, 1], d="ab", omega=0), TypeError, "FormationSpec.d must be a sequence of numbers"),
    ("omega string", lambda: FormationSpec(R=[1, 1], d=[PI, PI], omega="fast"), TypeError, "FormationSpec.omega must be a number, got 'fast'"),
    ("omega array", lambda: FormationSpec(R=[1, 1], d=[PI, PI], omega=[1, 2]), TypeError, "FormationSpec.omega must be a number, got [1, 2]"),
    ("omega None", lambda: FormationSpec(R=[1, 1], d=[PI, PI], omega=None), TypeError, "FormationSpec.omega must be a number, got None"),
    ("omega nan", lambda: FormationSpec(R=[1, 1], d=[PI, PI], omega=NAN), ValueError, "FormationSpec.omega must be finite, got nan"),
    ("polygon float count", lambda: FormationSpec.regular_polygon(3.0), TypeError, "num_agents must be an integer, got 3.0"),
    ("polygon bool count", lambda: FormationSpec.regular_polygon(True), TypeError, "num_agents must be an integer, got True"),
    ("polygon one agent", lambda: FormationSpec.regular_polygon(1), ValueError, "num_agents must be >= 2, got 1"),
    ("polygon radius nan", lambda: FormationSpec.regular_polygon(3, radius=NAN), ValueError, "FormationSpec.R must be finite"),
    ("polygon radius zero", lambda: FormationSpec.regular_polygon(3, radius=0), ValueError, "FormationSpec.R[0] must be > 0, got 0.0"),
    ("polygon omega inf", lambda: FormationSpec.regular_polygon(3, omega=INF), ValueError, "FormationSpec.omega must be finite, got inf"),
    ("concentric empty", lambda: FormationSpec.concentric(4, radii=()), ValueError, "FormationSpec.concentric radii must not be empty"),
    ("concentric string", lambda: FormationSpec.concentric(4, radii="ab"), TypeError, "FormationSpec.R must be a sequence of numbers"),
    ("concentric negative", lambda: FormationSpec.concentric(4, radii=(1, -1)), ValueError, "FormationSpec.R[1] must be > 0, got -1.0"),
    ("concentric 2-D", lambda: FormationSpec.concentric(4, radii=[[1.0]]), ValueError, "FormationSpec.R must be one-dimensional, got shape (1, 1)"),
    ("concentric count", lambda: FormationSpec.concentric("4"), TypeError, "num_agents must be an integer, got '4'"),
    ("points 1-D", lambda: FormationSpec.from_points([1, 2, 3]), ValueError, "from_points points must have shape (N, 2), got (3,)"),
    ("points empty", lambda: FormationSpec.from_points([]), ValueError, "from_points points must have shape (N, 2), got (0,)"),
    ("points None", lambda: FormationSpec.from_points(None), ValueError, "from_points points must have shape (N, 2), got ()"),
    ("points three columns", lambda: FormationSpec.from_points([[1, 0, 0], [0, 1, 0]]), ValueError, "got (2, 3)"),
    ("points single", lambda: FormationSpec.from_points([[1, 0]]), ValueError, "FormationSpec needs N >= 2 agents, got N = 1"),
    ("points on target", lambda: FormationSpec.from_points([[0, 0], [1, 0], [0, 1]]), ValueError, "FormationSpec.R[0] must be > 0, got 0.0"),
    ("points inf", lambda: FormationSpec.from_points([[INF, 0], [0, 1]]), ValueError, "from_points points must be finite"),
    ("make_formation int", lambda: fm.make_formation(3), TypeError, "formation must be a FormationSpec or a preset name, got 3"),
]


@pytest.mark.parametrize("call, error, fragment", [case[1:] for case in SPEC_CASES], ids=[case[0] for case in SPEC_CASES])
def test_formation_spec_bad_input(call, error, fragment):
    raises(error, fragment, call)


@pytest.mark.parametrize("points", ["ab", [[1, 0], [1]]], ids=["string", "ragged"])
def test_from_points_names_the_field_for_non_numeric_points(points):
    message = f"FormationSpec.from_points points must be an (N, 2) array of numbers, got {points!r}"
    raises(TypeError, message, lambda: FormationSpec.from_points(points))


def test_regular_polygon_names_the_radius():
    raises(TypeError, "FormationSpec.regular_polygon radius must be a number, got 'x'",
           lambda: FormationSpec.regular_polygon(3, radius="x"))


# ---------------------------------------------------------------- config keys of parallel_env / batched_env
CONFIG_CASES: List[Tuple[Dict[str, Any], type, str]] = [
    (dict(dt="0.1"), TypeError, "dt must be a number, got '0.1'"),
    (dict(dt=None), TypeError, "dt must be a number, got None"),
    (dict(dt=NAN), ValueError, "dt must be a finite number > 0, got nan"),
    (dict(dt=INF), ValueError, "dt must be a finite number > 0, got inf"),
    (dict(dt=True), TypeError, "dt must be a number, got True"),
    (dict(dt=[0.1]), TypeError, "dt must be a number, got [0.1]"),
    (dict(max_steps=1.5), TypeError, "max_steps must be an integer, got 1.5"),
    (dict(max_steps="10"), TypeError, "max_steps must be an integer, got '10'"),
    (dict(max_steps=-1), ValueError, "max_steps must be >= 1, got -1"),
    (dict(max_acceleration=0), ValueError, "max_acceleration must be a finite number > 0, got 0.0"),
    (dict(max_acceleration=INF), ValueError, "max_acceleration must be a finite number > 0, got inf"),
    (dict(radial_weight=-1), ValueError, "radial_weight must be a finite number >= 0, got -1.0"),
    (dict(gap_weight=NAN), ValueError, "gap_weight must be a finite number >= 0, got nan"),
    (dict(rate_weight=INF), ValueError, "rate_weight must be a finite number >= 0, got inf"),
    (dict(effort_weight="x"), TypeError, "effort_weight must be a number, got 'x'"),
    (dict(initial_speed=-1), ValueError, "initial_speed must be a finite number >= 0, got -1.0"),
    (dict(bound=0), ValueError, "bound must be a finite number > 0, got 0.0"),
    (dict(bound="x"), TypeError, "bound must be a number, got 'x'"),
    (dict(spawn_radius=5), ValueError, "spawn_radius must be a pair (min, max), got 5"),
    (dict(spawn_radius=()), ValueError, "spawn_radius must be a pair (min, max), got ()"),
    (dict(spawn_radius=(1, 2, 3)), ValueError, "spawn_radius must be a pair (min, max), got (1, 2, 3)"),
    (dict(spawn_radius=(NAN, 1)), ValueError, "spawn_radius must satisfy 0 < min <= max (finite), got (nan, 1)"),
    (dict(spawn_radius=(2, 1)), ValueError, "spawn_radius must satisfy 0 < min <= max (finite), got (2, 1)"),
    (dict(spawn_radius=(1, 60)), ValueError, "spawn_radius max 60.0 must be smaller than bound 50.0"),
    (dict(spawn_radius=(1, 1e300)), ValueError, "spawn_radius max 1e+300 must be smaller than bound 50.0"),
    (dict(render_mode="x"), ValueError, "render_mode must be one of [None, 'human', 'rgb_array'], got 'x'"),
    (dict(dtype="float16"), ValueError, "dtype must be one of ['float64', 'float32'], got 'float16'"),
    (dict(dtype=np.float32), ValueError, "dtype must be one of ['float64', 'float32']"),
    (dict(reward=None), ValueError, "reward must be one of ['local', 'team', 'imitation'], got None"),
    (dict(action_frame=None), ValueError, "action_frame must be one of ['frenet', 'world'], got None"),
    (dict(target=3), TypeError, "target must be a preset name, a Target or a callable t -> (p, v, a), got 3"),
    (dict(target=None), TypeError, "target must be a preset name, a Target or a callable"),
    (dict(formation=None), TypeError, "formation must be a FormationSpec or a preset name, got None"),
    (dict(formation=[1, 2]), TypeError, "formation must be a FormationSpec or a preset name, got [1, 2]"),
    (dict(formation=""), ValueError, "formation: unknown preset ''"),
    (dict(spec=fm.FORMATION_PRESETS["paper-1"]), TypeError, "unknown config key(s) ['spec']"),
    (dict(Dt=0.1, num_agents=3), TypeError, "unknown config key(s) ['Dt', 'num_agents']"),
]


@pytest.mark.parametrize("config, error, fragment", CONFIG_CASES, ids=lambda value: repr(value)[:40])
def test_config_bad_input(config, error, fragment):
    raises(error, fragment, lambda: fm.parallel_env(**config))
    raises(error, fragment, lambda: fm.batched_env(2, **config))


@pytest.mark.parametrize(
    "num_envs, error, fragment",
    [(0, ValueError, "num_envs must be an integer >= 1, got 0"), ("2", ValueError, "got '2'"),
     (2.0, ValueError, "got 2.0"), (None, ValueError, "got None"), (True, ValueError, "got True")],
)
def test_num_envs_bad_input(num_envs, error, fragment):
    raises(error, fragment, lambda: fm.batched_env(num_envs))
    raises(error, fragment, lambda: sb3_vec_env(num_envs))


# ---------------------------------------------------------------- reset options and seeds
POINTS = fm.FORMATION_PRESETS["paper-1"].desired_points()
RESET_CASES: List[Tuple[Any, Any, type, str]] = [
    (None, "x", TypeError, "reset options must be a dict or None, got 'x'"),
    (None, [1], TypeError, "reset options must be a dict or None, got [1]"),
    (None, {"positions": "ab"}, ValueError, "reset options['positions'] must be a numeric array, got 'ab'"),
    (None, {"positions": None}, ValueError, "reset options['positions'] must have shape (6, 2) or (2, 6, 2), got ()"),
    (None, {"positions": []}, ValueError, "must have shape (6, 2) or (2, 6, 2), got (0,)"),
    (None, {"positions": np.ones((3, 6, 2))}, ValueError, "must have shape (6, 2) or (2, 6, 2), got (3, 6, 2)"),
    (None, {"positions": np.full((6, 2), np.inf)}, ValueError, "reset options['positions'] must be finite"),
    (None, {"positions": POINTS + 0j}, TypeError, "reset options['positions'] must be real"),
    (None, {"positions": POINTS, "velocities": np.zeros((5, 2))}, ValueError,
     "reset options['velocities'] must have shape (6, 2) or (2, 6, 2), got (5, 2)"),
    (None, {"positions": POINTS, "velocities": np.full((6, 2), np.nan)}, ValueError,
     "reset options['velocities'] must be finite"),
    (None, {"positions": POINTS, "velocities": [["a", "b"]] * 6}, ValueError,
     "reset options['velocities'] must be a numeric array"),
    (None, {"velocities": np.zeros((6, 2))}, ValueError, "reset options['velocities'] needs options['positions'] as well"),
    (None, {"positions": POINTS * 1e300, "velocities": POINTS * 1e300}, ValueError,
     "the start of env 0 is too large to represent"),
    ("1", None, TypeError, "seed must be an integer or None, got '1'"),
    (1.5, None, TypeError, "seed must be an integer or None, got 1.5"),
    (True, None, TypeError, "seed must be an integer or None, got True"),
    (-1, None, ValueError, "seed must be >= 0, got -1"),
]


@pytest.mark.parametrize("seed, options, error, fragment", RESET_CASES, ids=lambda value: repr(value)[:30])
def test_reset_bad_input(seed, options, error, fragment):
    raises(error, fragment, lambda: fm.batched_env(2, formation="paper-1").reset(seed=seed, options=options))
    if not (isinstance(options, dict) and np.shape(options.get("positions")) == (3, 6, 2)):
        # PettingZoo passes seed and options straight through (B = 1 there).
        fragment = fragment.replace("(6, 2) or (2, 6, 2)", "(6, 2) or (1, 6, 2)")
        raises(error, fragment, lambda: fm.parallel_env(formation="paper-1").reset(seed=seed, options=options))


def test_huge_seed_is_accepted_and_deterministic():
    env = fm.batched_env(2, formation="paper-1")
    first, _ = env.reset(seed=10**40)
    again, _ = env.reset(seed=10**40)
    np.testing.assert_array_equal(first, again)


# ---------------------------------------------------------------- step actions
BATCHED_ACTION_CASES: List[Tuple[Any, type, str]] = [
    ("abc", ValueError, "actions must be a numeric array of shape (2, 6, 2), got 'abc'"),
    (object(), ValueError, "actions must be a numeric array of shape (2, 6, 2)"),
    ([[1], [1, 2]], ValueError, "actions must be a numeric array of shape (2, 6, 2)"),
    (None, ValueError, "actions must have shape (2, 6, 2), got ()"),
    (np.zeros(0), ValueError, "actions must have shape (2, 6, 2), got (0,)"),
    (np.zeros((2, 6, 3)), ValueError, "actions must have shape (2, 6, 2), got (2, 6, 3)"),
    (np.zeros((2, 6, 2)) + 1j, TypeError, "actions must be real, got a complex array of shape (2, 6, 2)"),
    (np.full((2, 6, 2), -np.inf), ValueError, "action for agent_0 (env 0) must be finite, got [-inf, -inf]"),
]


@pytest.mark.parametrize("actions, error, fragment", BATCHED_ACTION_CASES, ids=lambda value: repr(value)[:30])
def test_batched_step_bad_actions(actions, error, fragment):
    env = fm.batched_env(2, formation="paper-1")
    env.reset(seed=0)
    raises(error, fragment, lambda: env.step(actions))


def test_huge_finite_actions_are_clipped_to_the_box():
    env = fm.batched_env(2, formation="paper-1", action_frame="world")
    env.reset(seed=0)
    before = env.velocities.copy()
    env.step(np.full((2, 6, 2), 1e308))
    np.testing.assert_allclose(env.velocities - before, env.config.max_acceleration * env.config.dt, rtol=1e-12)


DICT_ACTION_CASES: List[Tuple[Callable[[Dict[str, np.ndarray]], Any], type, str]] = [
    (lambda actions: list(actions.values()), TypeError, "actions must be a dict {agent: action of shape (2,)}, got list"),
    (lambda actions: None, TypeError, "actions must be a dict {agent: action of shape (2,)}, got NoneType"),
    (lambda actions: np.zeros((6, 2)), TypeError, "got ndarray"),
    (lambda actions: {}, ValueError, "actions are missing for agent(s) ['agent_0', 'agent_1'"),
    (lambda actions: {**actions, "agent_0": "ab"}, ValueError, "action for agent_0 must be a numeric array of shape (2,), got 'ab'"),
    (lambda actions: {**actions, "agent_0": [1, [2, 3]]}, ValueError, "action for agent_0 must be a numeric array of shape (2,)"),
    (lambda actions: {**actions, "agent_3": None}, ValueError, "action for agent_3 must have shape (2,), got ()"),
    (lambda actions: {**actions, "agent_3": 1.0}, ValueError, "action for agent_3 must have shape (2,), got ()"),
    (lambda actions: {**actions, "agent_3": np.zeros(0)}, ValueError, "action for agent_3 must have shape (2,), got (0,)"),
    (lambda actions: {**actions, "agent_5": np.array([1j, 0])}, TypeError, "action for agent_5 must be real"),
    (lambda actions: {**actions, "agent_5": [np.inf, 0]}, ValueError, "action for agent_5 must be finite, got [inf, 0.0]"),
    (lambda actions: {**actions, 0: np.zeros(2)}, ValueError, "actions given for unknown agent(s) [0]"),
]


@pytest.mark.parametrize("make, error, fragment", DICT_ACTION_CASES, ids=[case[2][:40] for case in DICT_ACTION_CASES])
def test_pettingzoo_step_bad_actions(make, error, fragment):
    env = fm.parallel_env(formation="paper-1")
    env.reset(seed=0)
    actions = {agent: np.zeros(2) for agent in env.agents}
    raises(error, fragment, lambda: env.step(make(actions)))


def test_sb3_adapter_bad_actions():
    venv = sb3_vec_env(2, formation="paper-1")
    venv.seed(0)
    venv.reset()
    raises(ValueError, "actions must have shape (12, 2), got (12, 3)", lambda: venv.step(np.zeros((12, 3))))
    raises(ValueError, "actions must have shape (12, 2), got ()", lambda: venv.step("a"))
    bad = np.zeros((12, 2))
    bad[7] = np.nan
    raises(ValueError, "action for agent_1 (env 1) must be finite", lambda: venv.step(bad))


# ---------------------------------------------------------------- target callables returning garbage
def zeros() -> np.ndarray:
    return np.zeros(2)


TARGET_CASES: List[Tuple[Callable[..., Any], type, str]] = [
    (lambda t: None, ValueError, "target: callable must return (position, velocity, acceleration), got None"),
    (lambda t: (zeros(), zeros()), ValueError, "target: callable must return (position, velocity, acceleration)"),
    (lambda t: {"p": 1}, ValueError, "target: callable must return (position, velocity, acceleration), got {'p': 1}"),
    (lambda t: (np.zeros(3), zeros(), zeros()), ValueError, "target: position must have shape (2,), got (3,) at t=0.0"),
    (lambda t: (zeros(), 1.0, zeros()), ValueError, "target: velocity must have shape (2,), got () at t=0.0"),
    (lambda t: (zeros(), zeros(), [[0, 0]]), ValueError, "target: acceleration must have shape (2,), got (1, 2) at t=0.0"),
    (lambda t: (np.full(2, np.nan), zeros(), zeros()), ValueError, "target: position must be finite, got [nan, nan] at t=0.0"),
    (lambda t: (zeros(), zeros() if t < 0.01 else np.full(2, np.inf), zeros()), ValueError,
     "target: velocity must be finite, got [inf, inf] at t=0.05"),
]


@pytest.mark.parametrize("trajectory, error, fragment", TARGET_CASES, ids=[case[2][:45] for case in TARGET_CASES])
def test_target_callables_returning_garbage(trajectory, error, fragment):
    def run() -> None:
        env = fm.batched_env(1, target=trajectory)
        env.reset(seed=0)
        env.step(np.zeros((1, 6, 2)))

    raises(error, fragment, run)


def test_target_callable_returning_strings_names_the_component():
    raises(ValueError, "target: position", lambda: fm.batched_env(1, target=lambda t: ("ab", zeros(), zeros())).reset())


# ---------------------------------------------------------------- policies
@pytest.fixture(scope="module")
def simulator() -> Any:
    env = fm.batched_env(2, formation="paper-1")
    env.reset(seed=0)
    return env


@pytest.mark.parametrize(
    "observations, fragment",
    [(np.zeros((2, 6, 5)), "observations must have last dimension 23, got shape (2, 6, 5)"),
     (np.zeros(27), "got shape (27,)"),
     (np.zeros((0, 5)), "got shape (0, 5)"),
     ({"agent_0": np.zeros(3)}, "observations must have last dimension 23, got shape (1, 3)")],
    ids=["wrong last dim", "1-D wrong", "empty wrong", "dict wrong"],
)
def test_expert_act_wrong_shapes(simulator, observations, fragment):
    fragment = fragment.replace("23", str(simulator.layout.size))
    raises(ValueError, fragment, lambda: LimitCycleExpert(simulator).act(observations))


def test_expert_act_accepts_empty_batches(simulator):
    size = simulator.layout.size
    assert LimitCycleExpert(simulator).act(np.zeros((0, size))).shape == (0, 2)
    assert LimitCycleExpert(simulator).act({}) == {}


@pytest.mark.parametrize(
    "kwargs, error, fragment",
    [(dict(sigma="x"), TypeError, "expert gain sigma must be a number, got 'x'"),
     (dict(mu=0), ValueError, "expert gain mu must be > 0, got 0.0"),
     (dict(lam1=NAN), ValueError, "expert gain lam1 must be finite, got nan"),
     (dict(lam2=INF), ValueError, "expert gain lam2 must be finite, got inf"),
     (dict(predictive="yes"), TypeError, "predictive must be a bool, got 'yes'"),
     (dict(iterations=0), ValueError, "iterations must be an integer >= 1, got 0")],
)
def test_expert_bad_gains(simulator, kwargs, error, fragment):
    raises(error, fragment, lambda: LimitCycleExpert(simulator, **kwargs))


def test_policies_need_a_formation_env():
    raises(TypeError, "expected a formation-marl environment, got None", lambda: LimitCycleExpert(None))
    raises(TypeError, "expected a formation-marl environment, got 3", lambda: RandomPolicy(3))


@pytest.mark.parametrize(
    "observations, error, fragment",
    [
        # A number is numeric but has no observation axis: a shape error.
        (np.float64(1.0), ValueError, "observations must have shape (..., obs_dim), got a scalar"),
        ("abc", TypeError, "observations must be a numeric array (..., obs_dim), got 'abc'"),
        (None, TypeError, "observations must be a numeric array (..., obs_dim), got None"),
    ],
    ids=["scalar", "string", "None"],
)
def test_expert_act_names_non_array_input(simulator, observations, error, fragment):
    raises(error, fragment, lambda: LimitCycleExpert(simulator).act(observations))


def test_random_policy_rejects_wrong_observation_size(simulator):
    raises(ValueError, "observations must have last dimension", lambda: RandomPolicy(simulator).act(np.zeros((2, 6, 5))))


# ---------------------------------------------------------------- CLI (formation_marl_cli main, in process)
QUICK = ["--task", "paper-1-v1", "--episodes", "1", "--horizon", "2", "--no-plots", "--no-progress", "--resamples", "10"]

CLI_CASES: List[Tuple[List[str], str]] = [
    (["bogus"], "formation-marl: unknown command 'bogus'"),
    (["eval", "--seed", "abc"], "argument --seed: invalid int value: 'abc'"),
    (["eval", "--episodes", "-3"], "argument --episodes: must be >= 1, got -3"),
    (["eval", "--episodes", "nan"], "argument --episodes: invalid int value: 'nan'"),
    (["eval", "--horizon", "1.5"], "argument --horizon: invalid int value: '1.5'"),
    (["eval", "--resamples", "0"], "argument --resamples: must be >= 1, got 0"),
    (["eval", "--policy"], "argument --policy: expected one argument"),
    (["eval", "--task", ""], "formation-marl eval: error: no task given"),
    (["eval", "--task", ","], "formation-marl eval: error: no task given"),
    (["eval", "--policy", "", "--task", "paper-1-v1"], "formation-marl eval: error: unknown policy ''"),
    (["eval", "--policy", "scaled-expert:", "--task", "paper-1-v1"], "scaled-expert needs a number after ':', got ''"),
    (["eval", "--policy", "scaled-expert:x", "--task", "paper-1-v1"], "scaled-expert needs a number after ':', got 'x'"),
    (["tasks", "--bogus"], "formation-marl tasks: error: unrecognized arguments: --bogus"),
    (["paper", "--dt", "0"], "--horizon and --dt must be > 0"),
    (["paper", "--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["analyze"], "the following arguments are required: --formation"),
    (["analyze", "--formation", "polygon:x"], "formation 'polygon:x': expected polygon:N[:R[:omega]] with numbers"),
    (["analyze", "--formation", "polygon:1"], "num_agents must be >= 2, got 1"),
    (["analyze", "--formation", "paper-1", "--mu", "-1"], "expert gain mu must be > 0, got -1.0"),
    (["analyze", "--formation", "paper-1", "--sigma", "nan"], "expert gain sigma must be finite, got nan"),
]


def run_cli(argv: List[str], capsys: pytest.CaptureFixture) -> Tuple[Any, str]:
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("argv, fragment", CLI_CASES, ids=[" ".join(case[0])[:40] for case in CLI_CASES])
def test_cli_bad_flags_exit_2_naming_the_flag(argv, fragment, capsys, tmp_path):
    code, error = run_cli(argv + (["--out", str(tmp_path)] if argv[0] == "eval" else []), capsys)
    assert code == 2
    assert fragment in error
    assert "Traceback" not in error
    assert not (tmp_path / "scores.json").exists()


def test_cli_checkpoint_paths_exit_2(capsys, tmp_path):
    folder = tmp_path / "folder.pt"
    folder.mkdir()
    text = tmp_path / "notes.txt"
    text.write_text("x")
    truncated = tmp_path / "cut.pt"
    truncated.write_bytes(b"\x80\x02")
    for path, fragment in [
        (folder, f"checkpoint not found: {folder}"),
        (text, f"cannot load policy from {text}: expected a .pt or .zip checkpoint"),
        (truncated, f"cannot load policy from {truncated}: not a torch checkpoint"),
    ]:
        code, error = run_cli(["eval", "--policy", str(path), *QUICK, "--out", str(tmp_path / "out")], capsys)
        assert code == 2 and f"formation-marl eval: error: {fragment}" in error


CLI_FINDINGS = [
    (["eval", "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
    (["eval", "--policy", "scaled-expert:nan"], "scaled-expert needs a finite number after ':', got 'nan'"),
    (["eval", "--policy", "scaled-expert:inf"], "scaled-expert needs a finite number after ':', got 'inf'"),
    (["eval", "--episodes", "1000000000000"], "argument --episodes: must be <= 10000, got 1000000000000"),
    (["paper", "--dt", "nan"], "--horizon and --dt must be > 0 and finite"),
]


@pytest.mark.parametrize("argv, fragment", CLI_FINDINGS, ids=[" ".join(case[0]) for case in CLI_FINDINGS])
def test_cli_numeric_edge_values_exit_2_naming_the_flag(argv, fragment, capsys, tmp_path):
    extra = [] if argv[0] == "paper" else [a for a in QUICK if a not in argv[1:]]
    if "--episodes" in argv:
        extra = ["--task", "paper-1-v1", "--horizon", "2", "--no-plots", "--no-progress"]
    elif argv[0] == "eval":
        extra = QUICK
    out = ["--out", str(tmp_path / "out")]
    code, error = run_cli(argv + extra + out, capsys)
    assert code == 2 and fragment in error
    assert "Traceback" not in error


def test_cli_out_naming_a_file_is_a_usage_error(capsys, tmp_path):
    existing = tmp_path / "afile"
    existing.write_text("x")
    code, error = run_cli(["eval", *QUICK, "--out", str(existing)], capsys)
    assert code == 2 and "argument --out" in error and "is not a folder" in error
    code, error = run_cli(["eval", *QUICK, "--out", str(existing / "below")], capsys)
    assert code == 2 and "argument --out: cannot create folder" in error
    assert existing.read_text() == "x"


# ---------------------------------------------------------------- checkpoints for the eval policy loader
@pytest.fixture()
def checkpoint(tmp_path, simulator) -> Tuple[str, bytes]:
    obs_dim = simulator.layout.size
    path = str(tmp_path / "good.pt")
    save_mlp_checkpoint(path, build_mlp(obs_dim, [8]), obs_dim, [8])
    with open(path, "rb") as stream:
        return path, stream.read()


def test_truncated_checkpoints_have_clear_errors(tmp_path, simulator, checkpoint):
    _, data = checkpoint
    for name, payload in [("half.pt", data[: len(data) // 2]), ("empty.pt", b""), ("one.pt", data[:1])]:
        path = tmp_path / name
        path.write_bytes(payload)
        raises(PolicyLoadError, f"cannot load policy from {path}: not a torch checkpoint", lambda path=path: make_policy(str(path), simulator))
    archive = tmp_path / "half.zip"
    archive.write_bytes(b"PK\x03\x04" + bytes(20))
    raises(PolicyLoadError, f"cannot load policy from {archive}: not a Stable-Baselines3 PPO model",
           lambda: make_policy(str(archive), simulator))


def test_foreign_checkpoints_have_clear_errors(tmp_path, simulator):
    import zipfile

    import torch

    obs_dim = simulator.layout.size
    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), str(tensor))
    raises(PolicyLoadError, "not a formation-marl MLP checkpoint", lambda: make_policy(str(tensor), simulator))
    other = tmp_path / "other-size.pt"
    save_mlp_checkpoint(str(other), build_mlp(5, [8]), 5, [8])
    raises(PolicyLoadError, f"it expects observations of size 5, the task has {obs_dim}", lambda: make_policy(str(other), simulator))
    mismatched = tmp_path / "mismatched.pt"
    torch.save({"format": "formation-marl-mlp-v1", "state_dict": build_mlp(obs_dim, [4]).state_dict(),
                "config": {"obs_dim": obs_dim, "hidden_sizes": [8]}}, str(mismatched))
    raises(PolicyLoadError, "state_dict does not match its config", lambda: make_policy(str(mismatched), simulator))
    foreign_zip = tmp_path / "foreign.zip"
    with zipfile.ZipFile(foreign_zip, "w") as archive:
        archive.writestr("hello.txt", "hi")
    raises(PolicyLoadError, "not a Stable-Baselines3 PPO model", lambda: make_policy(str(foreign_zip), simulator))


@pytest.mark.parametrize("case", ["obs_dim string", "nan std", "short mean"])
def test_checkpoint_config_values_are_validated_on_load(tmp_path, simulator, case):
    import torch

    obs_dim = simulator.layout.size
    network = build_mlp(obs_dim, [8])
    path = str(tmp_path / "bad.pt")
    if case == "obs_dim string":
        torch.save({"format": "formation-marl-mlp-v1", "state_dict": network.state_dict(),
                    "config": {"obs_dim": "x", "hidden_sizes": [8]}}, path)
    elif case == "nan std":
        save_mlp_checkpoint(path, network, obs_dim, [8], obs_mean=np.zeros(obs_dim), obs_std=np.full(obs_dim, np.nan))
    else:
        save_mlp_checkpoint(path, network, obs_dim, [8], obs_mean=np.zeros(3), obs_std=np.ones(3))
    message = {
        "obs_dim string": f"cannot load policy from {path}: config obs_dim must be an integer, got 'x'",
        "nan std": f"cannot load policy from {path}: config obs_std must be finite, got {[math.nan] * obs_dim}",
        "short mean": f"cannot load policy from {path}: config obs_mean must have shape ({obs_dim},), got (3,)",
    }[case]
    with pytest.raises(PolicyLoadError) as raised:
        make_policy(path, simulator)
    assert str(raised.value) == message


# ---------------------------------------------------------------- interrupted writes leave the previous file
class FailingStream:
    """A text stream that writes half of what it is given, then fails (a full disk, a kill)."""

    def __init__(self, stream: Any):
        self.stream = stream

    def write(self, text: str) -> int:
        self.stream.write(text[: len(text) // 2])
        self.stream.flush()
        raise OSError(28, "No space left on device")

    def __enter__(self) -> FailingStream:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.stream.close()


def test_interrupted_atomic_write_leaves_the_previous_file(tmp_path, monkeypatch):
    import formation_marl.io

    path = tmp_path / "scores.json"
    atomic_write_text(str(path), '{"previous": true}\n')
    real_open = open
    monkeypatch.setattr(formation_marl.io, "open", lambda *args, **kwargs: FailingStream(real_open(*args, **kwargs)), raising=False)
    with pytest.raises(OSError, match="No space left on device"):
        atomic_write_text(str(path), '{"new": "' + "x" * 1000 + '"}\n')
    assert path.read_text() == '{"previous": true}\n'
    assert os.listdir(tmp_path) == ["scores.json"]


EMPTY_REPORT: Dict[str, Any] = {"version": 1, "aggregate": {}, "tasks": {}}


def test_report_that_cannot_be_serialised_is_refused_and_the_previous_report_kept(tmp_path):
    write_report(EMPTY_REPORT, str(tmp_path))
    before = {name: (tmp_path / name).read_text() for name in ("scores.json", "scores.md")}
    with pytest.raises(TypeError, match="Object of type object is not JSON serializable"):
        write_report({**EMPTY_REPORT, "version": 2, "value": object()}, str(tmp_path))
    assert {name: (tmp_path / name).read_text() for name in before} == before
    assert sorted(os.listdir(tmp_path)) == ["scores.json", "scores.md"]


def test_non_finite_report_values_are_written_as_strict_json_null(tmp_path):
    import json

    write_report({**EMPTY_REPORT, "values": [float("nan"), float("inf"), 1.5]}, str(tmp_path))
    text = (tmp_path / "scores.json").read_text()
    assert json.loads(text, parse_constant=lambda name: pytest.fail(f"non-strict JSON constant {name}"))["values"] == [
        None, None, 1.5]


def test_report_that_fails_to_render_keeps_both_previous_files(tmp_path):
    write_report(EMPTY_REPORT, str(tmp_path))
    before = (tmp_path / "scores.json").read_text()
    with pytest.raises(KeyError):
        write_report({**EMPTY_REPORT, "version": 2, "tasks": {"t": {"policies": {"p": {}}}}}, str(tmp_path))
    assert (tmp_path / "scores.json").read_text() == before


def interrupted_torch_save(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    real_save = torch.save

    def save(payload: Any, destination: Any, *args: Any, **kwargs: Any) -> None:
        # Half the bytes written, then the disk is full: to a file or to an in-memory buffer.
        real_save(payload, destination, *args, **kwargs)
        if hasattr(destination, "truncate"):
            destination.truncate(destination.tell() // 2)
        else:
            with open(destination, "r+b") as stream:
                stream.truncate(os.path.getsize(destination) // 2)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", save)


def test_interrupted_checkpoint_save_leaves_the_previous_checkpoint(tmp_path, simulator, checkpoint, monkeypatch):
    path, data = checkpoint
    obs_dim = simulator.layout.size
    interrupted_torch_save(monkeypatch)
    with pytest.raises(OSError, match="No space left on device"):
        save_mlp_checkpoint(path, build_mlp(obs_dim, [16]), obs_dim, [16])
    with open(path, "rb") as stream:
        assert stream.read() == data
    assert make_policy(path, simulator).act(np.zeros((1, obs_dim))).shape == (1, 2)


def test_interrupted_checkpoint_save_leaves_no_temporary_file(tmp_path, simulator, checkpoint, monkeypatch):
    path, _ = checkpoint
    obs_dim = simulator.layout.size
    interrupted_torch_save(monkeypatch)
    with pytest.raises(OSError):
        save_mlp_checkpoint(path, build_mlp(obs_dim, [16]), obs_dim, [16])
    assert os.listdir(tmp_path) == ["good.pt"]
