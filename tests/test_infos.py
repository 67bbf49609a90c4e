"""Per-agent infos keep one layout (keys, shapes, Python types) over a whole episode.

Array-based wrappers (TorchRL's ``PettingZooWrapper``) build their info specs from the
infos of ``reset()`` and write every later step into them, so a key, a shape or a type that
appears only on some steps breaks them.
"""

import numpy as np
import pytest

import formation_marl as fm
from formation_marl.pettingzoo_env import INFO_KEYS, TerminationCause

# Small bound and horizon so that both episode ends come within a few steps.
CONFIG = {"formation": "paper-1", "bound": 5.0, "max_steps": 40}
OUTWARD = np.array([20.0, 0.0])  # the largest radial (Frenet x) acceleration: straight away from the target


def layout(info):
    """An info dict's keys with each value's Python type and shape."""
    return {key: (type(value), np.shape(value)) for key, value in info.items()}


def expected_layout():
    floats = {key: (float, ()) for key in INFO_KEYS[:5]}
    return {**floats, "out_of_bounds": (bool, ()), "non_finite": (bool, ()), "termination": (int, ())}


def run_parallel(action, seed=0, **config):
    """Infos of the reset and of every step of one episode, and the last step's flags."""
    env = fm.parallel_env(**{**CONFIG, **config})
    _, infos = env.reset(seed=seed)
    records = [infos]
    while env.agents:
        _, _, terminations, truncations, infos = env.step({agent: action for agent in env.agents})
        records.append(infos)
    return env, records, terminations, truncations


def test_infos_layout_is_fixed_from_reset_to_termination_parallel():
    env, records, terminations, truncations = run_parallel(OUTWARD)
    assert all(terminations.values()) and not any(truncations.values())
    assert len(records) < CONFIG["max_steps"] + 1
    for infos in records:
        assert set(infos) == set(env.possible_agents)
        for info in infos.values():
            assert layout(info) == expected_layout()
    last = records[-1]
    assert {info["termination"] for info in last.values()} == {TerminationCause.OUT_OF_BOUNDS}
    assert any(info["out_of_bounds"] for info in last.values())
    assert not any(info["non_finite"] for info in last.values())
    for infos in records[:-1]:
        assert {info["termination"] for info in infos.values()} == {TerminationCause.NOT_TERMINATED}
        assert not any(info["out_of_bounds"] for info in infos.values())


def test_infos_layout_is_fixed_from_reset_to_truncation_parallel():
    env, records, terminations, truncations = run_parallel(np.zeros(2))
    assert all(truncations.values()) and not any(terminations.values())
    assert len(records) == CONFIG["max_steps"] + 1
    for infos in records:
        assert set(infos) == set(env.possible_agents)
        for info in infos.values():
            assert layout(info) == expected_layout()
            assert info["termination"] == TerminationCause.NOT_TERMINATED


def test_overflow_is_termination_code_non_finite():
    overflow = {"formation": "paper-3", "dt": 1e200, "max_acceleration": 1e200}
    env, records, terminations, _ = run_parallel(np.array([1e200, -1e200]), seed=1, **overflow)
    assert all(terminations.values()) and len(records) == 2
    for info in records[-1].values():
        assert layout(info) == expected_layout()
        assert info["termination"] == TerminationCause.NON_FINITE and info["non_finite"]


def test_infos_match_the_batched_simulator():
    env = fm.parallel_env(**CONFIG)
    batched = fm.batched_env(1, **CONFIG)
    _, infos = env.reset(seed=3)
    _, batched_infos = batched.reset(seed=3)
    while True:
        for index, agent in enumerate(env.possible_agents):
            for key in INFO_KEYS[:6]:
                assert infos[agent][key] == batched_infos[key][0, index], key
            assert infos[agent]["non_finite"] == batched_infos["non_finite"][0]
        if not env.agents:
            break
        _, _, terminations, _, infos = env.step({agent: OUTWARD for agent in env.agents})
        _, _, terminated, _, batched_infos = batched.step(np.broadcast_to(OUTWARD, (1, 6, 2)))
        assert terminations["agent_0"] == terminated[0]


@pytest.mark.parametrize("action, end", [(OUTWARD, "terminations"), (np.zeros(2), "truncations")])
def test_infos_layout_is_fixed_over_an_episode_aec(action, end):
    env = fm.env(**CONFIG)
    env.reset(seed=0)
    records = [dict(env.infos)]
    assert set(env.infos) == set(env.possible_agents)
    ended = {"terminations": set(), "truncations": set()}
    for agent in env.agent_iter():
        _, _, termination, truncation, info = env.last()
        records.append({agent: info})
        if termination:
            ended["terminations"].add(agent)
        if truncation:
            ended["truncations"].add(agent)
        env.step(None if termination or truncation else action)
        # After each full cycle the parallel step has written every agent's infos.
        if env.agents and env.agent_selection == env.agents[0]:
            records.append(dict(env.infos))
    assert ended[end] == set(env.possible_agents)
    other_end = "truncations" if end == "terminations" else "terminations"
    assert not ended[other_end]
    codes = set()
    for infos in records:
        for info in infos.values():
            assert layout(info) == expected_layout()
            codes.add(info["termination"])
    expected_codes = {TerminationCause.NOT_TERMINATED}
    if end == "terminations":
        expected_codes.add(TerminationCause.OUT_OF_BOUNDS)
    assert codes == expected_codes
