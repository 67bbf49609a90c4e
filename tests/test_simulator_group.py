"""SimulatorGroup: several formations of one agent count as one batch, row for row the same as
its members stepped alone."""

import numpy as np
import pytest

import formation_marl as fm
from formation_marl.simulator_group import SimulatorGroup, member_seed


def _configs(**fields):
    regular = fm.FormationSpec(R=[1.0, 1.5, 2.0, 1.2, 1.0, 1.0], d=np.full(6, 2 * np.pi / 6), omega=-0.5)
    return [fm.EnvConfig.from_kwargs({"formation": "paper-1", "target": "static", **fields}),
            fm.EnvConfig.from_kwargs({"formation": "paper-1", "target": "circle", **fields}),
            fm.EnvConfig.from_kwargs({"formation": regular, "target": "figure-eight", **fields})]


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_rows_are_the_members_rows_stepped_alone(backend):
    configs = _configs(max_steps=12, backend=backend)
    group = SimulatorGroup(7, configs, autoreset=False)  # rows 3, 2, 2
    alone = [fm.FormationSimulator(rows, config, autoreset=False) for rows, config in zip((3, 2, 2), configs)]
    observations, _ = group.reset(seed=5)
    expected = np.concatenate([simulator.reset(seed=member_seed(5, k))[0] for k, simulator in enumerate(alone)])
    np.testing.assert_array_equal(observations, expected)
    rng = np.random.default_rng(0)
    for _ in range(12):
        actions = rng.normal(size=(7, 6, 2))
        outputs = group.step_validated(actions)
        parts = [simulator.step_validated(actions[start:stop])
                 for simulator, start, stop in zip(alone, (0, 3, 5), (3, 5, 7))]
        for index in range(4):
            np.testing.assert_array_equal(outputs[index], np.concatenate([part[index] for part in parts]))
    np.testing.assert_array_equal(group.global_state(), np.concatenate([s.global_state() for s in alone]))
    assert outputs[3].all()  # every row reached max_steps together


def test_reset_envs_resets_only_the_masked_rows_of_each_member():
    group = SimulatorGroup(6, _configs(max_steps=50), autoreset=False)
    group.reset(seed=1)
    group.step_validated(np.zeros((6, 6, 2)))
    before = group.observations
    mask = np.array([False, True, False, False, True, False])
    group.reset_envs(mask)
    after = group.observations
    np.testing.assert_array_equal(after[~mask], before[~mask])
    assert not np.allclose(after[mask], before[mask])
    assert [simulator.steps.tolist() for simulator in group.simulators] == [[1, 0], [1, 1], [0, 1]]


def test_fewer_rows_than_configs_uses_the_first_configs():
    group = SimulatorGroup(2, _configs(), autoreset=False)
    assert [simulator.config.target for simulator in group.simulators] == ["static", "circle"]
    assert group.reset(seed=0)[0].shape == (2, 6, 23)


def test_bad_groups_are_refused_naming_the_field():
    five = fm.EnvConfig.from_kwargs({"formation": fm.FormationSpec(R=np.ones(5), d=np.full(5, 2 * np.pi / 5), omega=0.5)})
    configs = _configs()
    with pytest.raises(ValueError, match="configs must hold at least one EnvConfig"):
        SimulatorGroup(4, [])
    with pytest.raises(TypeError, match=r"configs\[1\] must be an EnvConfig, got 'paper-1'"):
        SimulatorGroup(4, [configs[0], "paper-1"])
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1, got 0"):
        SimulatorGroup(0, configs)
    with pytest.raises(ValueError, match=r"configs\[1\].num_agents must equal configs\[0\].num_agents \(6\), got 5"):
        SimulatorGroup(4, [configs[0], five])
    faster = fm.EnvConfig.from_kwargs({"formation": "paper-1", "max_acceleration": 5.0})
    with pytest.raises(ValueError, match=r"configs\[1\].max_acceleration must equal"):
        SimulatorGroup(4, [configs[0], faster])
    with pytest.raises(ValueError, match=r"env_mask must have shape \(4,\)"):
        SimulatorGroup(4, configs).reset_envs(np.ones(3, dtype=bool))
