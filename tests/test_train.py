"""Behaviour cloning and DAgger: the loss falls, checkpoints reload and act identically,
DAgger relabels the learner's states with the expert, a killed run resumes to the same
weights, and bad flags or files exit 2 without overwriting anything."""

from __future__ import annotations

import csv
import dataclasses
import glob
import importlib.util
import json
import os
from typing import Any, List, Tuple

import numpy as np
import pytest

from baselines import LimitCycleExpert
from baselines.checkpoints import read_mlp_checkpoint
from baselines.learned import TorchMLPPolicy
from baselines.normaliser import ObservationNormaliser
from baselines.residual import ResidualPolicy, load_torch_policy
from formation_marl import FormationSimulator, ObservationLayout
from formation_marl.controller import ExpertGains, expert_action
from formation_marl.prediction import predictive_expert_action
from formation_marl_cli.curves import run_curves
from formation_marl_cli.main import main
from train.common.curves import load_curves
from train.common.shell import ConfigError, RunFolder, config_from_values, read_config_file
from train.data.collect import FRENET_LAYOUT, collect, teacher_actions
from train.data.datasets import NATIVE_FILE, collect_dataset, write_native
from train.data.family import START_ROUNDS, alternating_radii_scenarios, task_scenario
from train.data.scoring import score_learners
from train.imitation.round_selection import selection_scenarios
from train.imitation.trainer import (
    ImitationConfig,
    _ImitationRun,
    collect_rows,
    rate_jittered_rows,
    sampling_weights,
    train,
    training_scenarios,
)

TINY = dict(task="paper-1", episodes=2, horizon=10, hidden_sizes=[16], batch_size=64, steps=30,
            checkpoint_every_minibatches=10, log_every_minibatches=10, seed=3)


def log_rows(folder: str) -> List[dict]:
    with open(os.path.join(folder, "log.csv"), newline="") as stream:
        return list(csv.DictReader(stream))


def run_cli(argv: List[str], capsys: pytest.CaptureFixture) -> Tuple[Any, str]:
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> str:
    folder = tmp_path_factory.mktemp("data")
    dataset = collect_dataset("paper-1", [task_scenario("paper-1")], episodes=2, seed=1, horizon=10)
    write_native(str(folder / NATIVE_FILE), dataset)
    return str(folder)


def test_bc_lowers_its_loss_and_its_checkpoint_acts_like_the_trained_network(tmp_path, tiny_dataset):
    import torch

    config = ImitationConfig(**{**TINY, "task": None, "dataset": tiny_dataset, "steps": 100, "learning_rate": 1e-2})
    path = train(config, str(tmp_path), show_progress=False)
    assert path == str(tmp_path / "policy.pt")
    rows = log_rows(str(tmp_path))
    assert float(rows[-1]["losses/imitation_loss"]) < 0.5 * float(rows[0]["losses/imitation_loss"])
    # Two of the data set's episodes are held out as validation rows.
    assert all(float(row["losses/validation_loss"]) > 0 for row in rows)
    payload = read_mlp_checkpoint(path)
    assert payload["extra"]["algorithm"] == "bc" and payload["extra"]["package_version"]
    simulator = FormationSimulator(4, task_scenario("paper-1").env_config(10))
    observations, _ = simulator.reset(seed=0)
    policy = TorchMLPPolicy(path, simulator.layout.size)
    state = torch.load(str(tmp_path / "state.pt"), weights_only=True)
    from baselines.networks import build_mlp

    network = build_mlp(simulator.layout.size, [16])
    network.load_state_dict(state["network"])
    normalised = (observations - state["obs_mean"].numpy()) / state["obs_std"].numpy()
    with torch.no_grad():
        expected = network(torch.as_tensor(normalised, dtype=torch.float32)).numpy()
    np.testing.assert_array_equal(policy.act(observations), expected.astype(np.float64))


def test_a_dagger_round_relabels_learner_visited_states_with_the_expert():
    scenario = task_scenario("paper-1")

    def learner(observations: np.ndarray) -> np.ndarray:
        return np.full(observations.shape[:-1] + (2,), 0.5)

    episodes = collect(scenario, 15, 3, seed=2, round_index=1, learner=learner, beta=0.0)
    expert_episodes = collect(scenario, 15, 3, seed=2, round_index=1)
    expert = LimitCycleExpert(FormationSimulator(1, scenario.env_config(15)))
    for episode, expert_episode in zip(episodes, expert_episodes):
        # The learner drove: its actions were executed, so other states were visited ...
        np.testing.assert_array_equal(episode.executed_actions, 0.5)
        assert np.abs(episode.observations[5:] - expert_episode.observations[5:]).max() > 1e-3
        # ... and every visited state carries the expert's label.
        np.testing.assert_allclose(episode.actions, expert.act(episode.observations[:-1]), rtol=0, atol=1e-12)


def test_dagger_run_adds_expert_labelled_rounds(tmp_path):
    config = ImitationConfig(**{**TINY, "algorithm": "dagger", "rounds": 2, "steps_per_round": 10, "beta": 0.5})
    train(config, str(tmp_path), show_progress=False)
    assert sorted(name for name in os.listdir(tmp_path) if name.endswith(".pt")) == [
        "policy.pt", "round_0.pt", "round_1.pt", "round_2.pt", "state.pt"]
    expert = LimitCycleExpert(FormationSimulator(1, task_scenario("paper-1").env_config(10)))
    with np.load(tmp_path / "data" / "round_1.npz") as data:
        np.testing.assert_allclose(data["labels"], expert.act(data["observations"].astype(np.float64)), atol=1e-5)
    labels = [int(row["agent_steps"]) for row in log_rows(str(tmp_path))]
    assert labels[0] == 2 * 10 * 6 and labels[-1] == 3 * labels[0]


RESIDUAL_STUDENT = dict(TINY, algorithm="dagger", rounds=1, steps_per_round=40, steps=120, learning_rate=1e-2,
                        law="predictive-expert", law_lam1=6.0, law_lam2=10.0, residual_gate_scale=0.02)


def test_a_residual_student_is_the_expert_before_training(tmp_path):
    config = ImitationConfig(**RESIDUAL_STUDENT).validate()
    run = _ImitationRun(config, RunFolder(str(tmp_path), ()))
    observations = np.concatenate([episode.observations for episode in collect(task_scenario("paper-1"), 20, 2, seed=4)])
    observations = observations.reshape(-1, FRENET_LAYOUT.size)
    run.normaliser = ObservationNormaliser.fit(observations)
    run.build(FRENET_LAYOUT.size)
    run.add_data(observations.astype(np.float32), np.zeros((observations.shape[0], 2), np.float32))
    expert = expert_action(observations, FRENET_LAYOUT, ExpertGains())
    np.testing.assert_allclose(run.policy(observations), expert, rtol=1e-6, atol=1e-6)
    # The file written before any step acts as the expert exactly.
    policy = load_torch_policy(run.save_policy("before.pt"), FRENET_LAYOUT.size)
    assert isinstance(policy, ResidualPolicy)
    np.testing.assert_array_equal(policy.act(observations), expert)


def test_a_residual_student_learns_the_teachers_correction_and_ships_the_learner_it_rolled_out(tmp_path):
    import torch

    config = ImitationConfig(**RESIDUAL_STUDENT).validate()
    train(config, str(tmp_path), show_progress=False)
    payload = read_mlp_checkpoint(str(tmp_path / "policy.pt"))
    assert payload["format"] == "formation-marl-residual-v2"
    assert payload["config"]["residual"] == {"gate_scale": 0.02, "expert_gains": dataclasses.asdict(ExpertGains()),
                                             "law": "expert", "dt": None}
    policy = load_torch_policy(str(tmp_path / "policy.pt"), FRENET_LAYOUT.size)
    with np.load(tmp_path / "data" / "round_1.npz") as data:
        observations, teacher = data["observations"].astype(np.float64), data["labels"].astype(np.float64)
    expert = expert_action(observations, FRENET_LAYOUT, ExpertGains())
    # On the states its own rollouts reached, the correction brings the paper's law most of the way to the teacher.
    assert np.mean((policy.act(observations) - teacher) ** 2) < 0.25 * np.mean((expert - teacher) ** 2)
    # policy.pt computes what the learner computed in training: the law plus the gated network.
    state = torch.load(str(tmp_path / "state.pt"), weights_only=True)
    run = _ImitationRun(config, RunFolder(str(tmp_path / "scratch"), ()))
    run.normaliser = ObservationNormaliser(state["obs_mean"].numpy(), state["obs_std"].numpy())
    run.build(FRENET_LAYOUT.size)
    run.network.load_state_dict(state["network"])
    np.testing.assert_allclose(policy.act(observations), run.policy(observations), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("values, message", [
    ({"residual_gate_scale": 0}, "residual_gate_scale must be a number > 0 or null, got 0"),
    ({"residual_gate_scale": "wide"}, "residual_gate_scale must be a number > 0 or null, got 'wide'"),
    ({"residual_gate_scale": 0.02, "architecture": "gap-scaled"},
     "residual_gate_scale needs architecture 'mlp' (a residual policy's network is an MLP), got 'gap-scaled'"),
])
def test_a_residual_student_refuses_a_bad_gate_or_network(values, message):
    with pytest.raises(ConfigError) as error:
        ImitationConfig(**TINY, **values).validate()
    assert str(error.value) == message


def test_rings_of_chosen_sizes_join_the_family_in_every_round(tmp_path):
    config = ImitationConfig(algorithm="dagger", family="small", formations=2, large_agent_counts=[16, 14],
                         rings_per_agent_count=2, episodes=1, near_ring_episodes=1, horizon=4, hidden_sizes=[8],
                         batch_size=32, steps=2, rounds=1, steps_per_round=2, log_every_minibatches=1).validate()
    assert config.large_agent_counts == [14, 16]
    scenarios = training_scenarios(config)
    assert [s.formation.num_agents for s in scenarios[2:]] == [14, 14, 16, 16]
    assert all(s.start_spread is not None for s in scenarios[2:])
    family_rows = sum(s.formation.num_agents for s in scenarios[:2]) * 4
    train(config, str(tmp_path), show_progress=False)
    with np.load(tmp_path / "data" / "round_1.npz") as data:
        assert data["observations"].shape[0] == family_rows + (14 + 14 + 16 + 16) * 4


def test_alternating_radii_formations_join_the_family_in_every_round(tmp_path):
    config = ImitationConfig(algorithm="dagger", family="small", formations=1, alternating_formations=2, episodes=1,
                         horizon=4, hidden_sizes=[8], batch_size=32, steps=2, rounds=1, steps_per_round=2,
                         log_every_minibatches=1).validate()
    scenarios = training_scenarios(config)
    assert [s.name for s in scenarios] == ["small/0", "alternating/0", "alternating/1"]
    for scenario in scenarios[1:]:
        radii = scenario.formation.R
        # Two levels, alternating around the ring: even slots low, odd slots high.
        assert 4 <= radii.size <= 12 and scenario.start_spread is None
        assert np.all(radii[0::2] == radii[0]) and np.all(radii[1::2] == radii[1])
        assert 0.5 <= radii[0] <= 0.9 and 1.3 <= radii[1] <= 2.2
    train(config, str(tmp_path), show_progress=False)
    with np.load(tmp_path / "data" / "round_1.npz") as data:
        assert data["observations"].shape[0] == sum(s.formation.num_agents for s in scenarios) * 4


def test_alternating_radii_formations_are_the_same_whatever_their_count():
    many = alternating_radii_scenarios(6)
    later = alternating_radii_scenarios(3, first=3)
    for first, second in zip(many[3:], later):
        assert first.name == second.name and first.target == second.target
        np.testing.assert_array_equal(first.formation.R, second.formation.R)
        np.testing.assert_array_equal(first.formation.d, second.formation.d)
        assert first.formation.omega == second.formation.omega


def test_alternating_radii_formations_need_a_family():
    with pytest.raises(ConfigError, match=r"^alternating_formations needs a family \(its formations join the "
                                          r"family's\), got 3 without one$"):
        ImitationConfig(task="paper-1", alternating_formations=3).validate()


def regular_ring_rows(num_agents: int) -> np.ndarray:
    """Frenet rows of a regular ring's agents: every desired gap 2π/N, the other fields 0."""
    rows = np.zeros((num_agents, FRENET_LAYOUT.size))
    rows[:, FRENET_LAYOUT["desired_gap_next"]] = rows[:, FRENET_LAYOUT["desired_gap_prev"]] = 2 * np.pi / num_agents
    return rows


@pytest.mark.parametrize("num_agents", [3, 7, 12, 50, 200])
def test_gap_weights_grow_with_a_rings_agent_count_beyond_twelve(num_agents):
    for power in (0.5, 1.0, 2.0):
        np.testing.assert_allclose(sampling_weights(regular_ring_rows(num_agents), power),
                                   max(num_agents / 12, 1.0) ** power)


@pytest.mark.parametrize("num_agents", [3, 7, 12, 50, 200])
def test_formation_balance_offsets_a_rings_agent_count(num_agents):
    # q = 1 alone: each step of a regular ring weighs 12 in all, whatever its N.
    balanced = sampling_weights(regular_ring_rows(num_agents), 0.0, 1.0)
    assert balanced.sum() == pytest.approx(12.0)
    # With p = q = 1 the large rings keep one unit per agent row and the small ones weigh 12 per step.
    both = sampling_weights(regular_ring_rows(num_agents), 1.0, 1.0)
    assert both.sum() == pytest.approx(max(num_agents, 12))


def test_minibatches_draw_rows_in_proportion_to_their_weights(tmp_path):
    small, large = regular_ring_rows(3), regular_ring_rows(48)
    rows = np.concatenate([small, large])
    run = _ImitationRun(ImitationConfig(**TINY, gap_weight_power=1.0, formation_balance_power=1.0),
                        RunFolder(str(tmp_path), ()))
    run.normaliser = ObservationNormaliser.fit(rows)
    run.add_data(rows, np.zeros((rows.shape[0], 2)))
    drawn = run.sample(200_000).numpy()
    # The 3-agent ring's rows weigh 12 in all and the 48-agent ring's 48: a fifth of the draws.
    assert np.mean(drawn < 3) == pytest.approx(12 / 60, abs=0.005)
    uniform = _ImitationRun(ImitationConfig(**TINY), RunFolder(str(tmp_path), ()))
    uniform.normaliser = run.normaliser
    uniform.add_data(rows, np.zeros((rows.shape[0], 2)))
    assert np.mean(uniform.sample(200_000).numpy() < 3) == pytest.approx(3 / 51, abs=0.005)


def load_example(name: str) -> Any:
    """``examples/{name}.py`` as a module (examples/ is not a package)."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", name + ".py")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_minibatch_shares_example_moves_draws_to_small_formations_as_the_balance_grows(tmp_path, capsys):
    example = load_example("minibatch_shares")
    config = ImitationConfig(family="general", formations=12, alternating_formations=2, gap_weight_power=1.0).validate()
    shares = [example.agent_count_shares(config, power) for power in (0.0, 0.5, 1.0)]
    small = [sum(share[name] for name in ("3", "4-6", "7-12")) for share in shares]
    for share in shares:
        assert sum(share.values()) == pytest.approx(1.0)
    assert small[0] < small[1] < small[2]
    path = tmp_path / "config.json"
    path.write_text(json.dumps(dict(family="general", formations=12, formation_balance_power=0.5)))
    example.main([str(path), "--powers", "0", "1"])
    table = capsys.readouterr().out.splitlines()
    assert [row.split(" | ")[0] for row in table[2:]] == ["| 0", "| 0.5", "| 1"]


def test_formation_balance_power_must_be_a_number_in_range():
    with pytest.raises(ConfigError, match=r"^formation_balance_power must be a number in \[0.0, 4.0\], got -1$"):
        ImitationConfig(**TINY, formation_balance_power=-1).validate()


def test_label_scale_weighs_each_row_by_its_label_size(tmp_path):
    import torch

    labels = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    actions = labels + torch.tensor([[0.1, 0.0], [0.0, 1.0]])
    plain = _ImitationRun(ImitationConfig(**TINY), RunFolder(str(tmp_path), ()))
    assert float(plain.loss(actions, labels)) == pytest.approx((0.01 + 1.0) / 4)
    relative = _ImitationRun(ImitationConfig(**TINY, label_scale=5.0), RunFolder(str(tmp_path), ()))
    # |label|² = 25 = label_scale²: the second row weighs half.
    assert float(relative.loss(actions, labels)) == pytest.approx((0.01 + 0.5) / 4)


def test_rate_jitter_refuses_a_data_set_alone(tiny_dataset):
    with pytest.raises(ConfigError, match=r"rate_jitter needs a task or a family \(it relabels the rows it collects\), "
                                          r"got 0.1 with a data set alone"):
        ImitationConfig(dataset=tiny_dataset, rate_jitter=0.1).validate()


def test_rate_jittered_rows_move_only_the_rate_and_carry_the_experts_labels():
    episodes = collect(task_scenario("paper-2"), 20, 2, seed=4)
    rows, labels = np.concatenate([e.observations[:-1].reshape(-1, 23) for e in episodes]), np.concatenate(
        [e.actions.reshape(-1, 2) for e in episodes])
    layout = ObservationLayout.for_action_frame("frenet")
    rate = layout["desired_rate"]
    # A vanishing move reproduces the collected labels: the relabelling is the expert's own label.
    same, same_labels = rate_jittered_rows(rows, 1e-300, np.random.default_rng(0), 20.0)
    np.testing.assert_allclose(same_labels, labels, rtol=0, atol=1e-12)
    moved, moved_labels = rate_jittered_rows(rows, 0.3, np.random.default_rng(0), 20.0)
    others = np.ones(rows.shape[1], dtype=bool)
    others[rate] = False
    np.testing.assert_array_equal(moved[:, others], rows[:, others])
    shift = moved[:, rate] - rows[:, rate]
    assert np.abs(shift).max() <= 0.3 and np.abs(shift).min() > 0 and np.std(shift) > 0.1
    np.testing.assert_allclose(moved_labels, np.clip(expert_action(moved, layout, ExpertGains()), -20, 20))
    assert np.abs(moved_labels - labels).max() > 0.01


def test_the_predictive_teacher_labels_and_drives_the_collection():
    scenario = task_scenario("paper-2")
    dt = scenario.env_config(20).dt
    taught = collect(scenario, 20, 2, seed=4, teacher="predictive-expert")
    plain = collect(scenario, 20, 2, seed=4)
    layout = ObservationLayout.for_action_frame("frenet")
    for episode, reference in zip(taught, plain):
        rows = episode.observations[:-1]
        np.testing.assert_allclose(episode.actions, np.clip(predictive_expert_action(rows, layout, ExpertGains(), dt),
                                                            -20, 20), rtol=0, atol=1e-12)
        # The teacher also acts: the executed actions are its labels, and it visits other states.
        np.testing.assert_array_equal(episode.executed_actions, episode.actions)
        np.testing.assert_array_equal(episode.observations[0], reference.observations[0])
        assert np.abs(episode.observations[-1] - reference.observations[-1]).max() > 1e-4
        assert np.abs(episode.actions[0] - reference.actions[0]).max() > 1e-4


def test_rate_jittered_rows_carry_the_predictive_teachers_labels():
    config = ImitationConfig(task="paper-2", episodes=2, horizon=20, seed=4, law="predictive-expert",
                         rate_jitter=1e-300).validate()
    rows, labels = collect_rows(config, [task_scenario("paper-2")], 0)
    half = rows.shape[0] // 2
    # The relabelled copy at a vanishing move: the teacher of the rows it copies, at the same control period.
    np.testing.assert_array_equal(rows[half:], rows[:half])
    np.testing.assert_allclose(labels[half:], labels[:half], rtol=0, atol=1e-5)
    assert np.abs(labels[:half] - np.clip(teacher_actions(rows[:half].astype(np.float64), "expert", 0.05), -20, 20)
                  ).max() > 1e-3


def test_a_teacher_with_other_gains_labels_every_row_with_them():
    gains = ExpertGains(lam1=2.0, lam2=1.5, mu=0.7)
    config = ImitationConfig(task="paper-2", episodes=2, horizon=20, seed=4, law="predictive-expert",
                         law_lam1=2.0, law_lam2=1.5, law_mu=0.7, rate_jitter=0.2).validate()
    assert config.gains == gains
    rows, labels = collect_rows(config, [task_scenario("paper-2")], 0)
    layout = ObservationLayout.for_action_frame("frenet")
    # Collected rows and rate-jittered copies alike carry the teacher's labels with its gains.
    expected = np.clip(predictive_expert_action(rows.astype(np.float64), layout, gains, 0.05), -20, 20)
    np.testing.assert_allclose(labels, expected, rtol=0, atol=1e-5)
    papers = np.clip(predictive_expert_action(rows.astype(np.float64), layout, ExpertGains(), 0.05), -20, 20)
    assert np.abs(labels - papers).max() > 1e-2


def test_teacher_gains_are_checked_and_refused_with_a_data_set(tiny_dataset):
    with pytest.raises(ConfigError, match=r"^law_mu must be a number > 0, got -1.0$"):
        ImitationConfig(task="paper-1", law_mu=-1.0).validate()
    with pytest.raises(ConfigError, match=r"^law 'expert' with gains other than the paper's needs a task or a "
                                          r"family to collect from \(a data set's labels are the expert's\)"):
        ImitationConfig(dataset=tiny_dataset, law_lam1=2.0).validate()


def test_teacher_refuses_a_data_set(tiny_dataset):
    with pytest.raises(ConfigError, match=r"law 'predictive-expert' needs a task or a family to collect from "
                                          r"\(a data set's labels are the expert's\), got dataset "):
        ImitationConfig(dataset=tiny_dataset, law="predictive-expert").validate()
    with pytest.raises(ValueError, match=r"teacher must be one of \['expert', 'predictive-expert'\], got 'oracle'"):
        collect(task_scenario("paper-1"), 2, 1, seed=0, teacher="oracle")


REPOSITORY = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IMITATION_CONFIGS = sorted(glob.glob(os.path.join(REPOSITORY, "train", "configs", "bc-*.json"))
                           + glob.glob(os.path.join(REPOSITORY, "train", "configs", "dagger-*.json")))


@pytest.mark.parametrize("path", IMITATION_CONFIGS, ids=os.path.basename)
def test_the_shipped_imitation_configs_validate(path):
    algorithm = os.path.basename(path).split("-")[0]
    config = config_from_values(ImitationConfig, {"algorithm": algorithm, **read_config_file(path, ImitationConfig)})
    assert config.algorithm == algorithm and (config.family or config.task or config.dataset)


SELECTION = dict(algorithm="dagger", family="small", formations=2, selection_agent_counts=[14], selection_episodes=1,
                 episodes=1, near_ring_episodes=1, horizon=6, hidden_sizes=[8], batch_size=32, steps=3, rounds=2,
                 steps_per_round=3, log_every_minibatches=1, seed=1)


def test_the_selection_formations_score_the_paper_law_one_and_no_action_below_it():
    config = ImitationConfig(**{**SELECTION, "horizon": 100}).validate()
    layout = ObservationLayout.for_action_frame("frenet")

    def expert(observations: np.ndarray) -> np.ndarray:
        return expert_action(observations, layout, ExpertGains())

    def zero(observations: np.ndarray) -> np.ndarray:
        return np.zeros(observations.shape[:-1] + (2,))

    scenarios = selection_scenarios(config)
    assert [s.formation.num_agents for s in scenarios][-1] == 14
    (expert_row, zero_row), _ = score_learners([expert, zero], scenarios, config.horizon, config.selection_episodes,
                                              config.seed, START_ROUNDS["validation"])
    assert expert_row["objective"] == 1.0 and zero_row["objective"] < 0.5


def test_round_selection_ships_the_round_with_the_highest_score(tmp_path):
    train(ImitationConfig(**{**SELECTION, "horizon": 100}, select_round=True), str(tmp_path), show_progress=False)
    with open(tmp_path / "round_selection.json") as stream:
        report = json.load(stream)
    objectives = {name: row["objective"] for name, row in report["candidates"].items()}
    assert sorted(objectives) == ["round_0.pt", "round_1.pt", "round_2.pt"]
    assert report["selected"] == max(objectives, key=objectives.get)
    assert len(set(objectives.values())) == 3
    assert (tmp_path / "policy.pt").read_bytes() == (tmp_path / report["selected"]).read_bytes()


@pytest.mark.parametrize("algorithm, stop, residual_gate_scale", [("bc", 25, None), ("dagger", 45, None), ("dagger", 45, 0.02)])
def test_killed_and_resumed_run_ends_with_the_same_weights(tmp_path, algorithm, stop, residual_gate_scale):
    import torch

    config = dict(TINY, algorithm=algorithm, rounds=2, steps_per_round=10, residual_gate_scale=residual_gate_scale)
    train(ImitationConfig(**config), str(tmp_path / "whole"), show_progress=False)
    assert train(ImitationConfig(**config), str(tmp_path / "killed"), stop_at_step=stop, show_progress=False) is None
    assert not (tmp_path / "killed" / "policy.pt").exists()
    train(ImitationConfig(**config), str(tmp_path / "killed"), resume=True, show_progress=False)
    whole = read_mlp_checkpoint(str(tmp_path / "whole" / "policy.pt"))["state_dict"]
    resumed = read_mlp_checkpoint(str(tmp_path / "killed" / "policy.pt"))["state_dict"]
    for key in whole:
        assert torch.equal(whole[key], resumed[key]), key
    assert [row["step"] for row in log_rows(str(tmp_path / "killed"))] == [
        row["step"] for row in log_rows(str(tmp_path / "whole"))]


def tiny_flags(out: str) -> List[str]:
    return ["--task", "paper-1", "--episodes", "2", "--horizon", "5", "--hidden-sizes", "8", "--batch-size", "16",
            "--steps", "3", "--no-progress", "--out", out]


@pytest.mark.parametrize("argv, fragment", [
    (["train", "bc", "--steps", "x"], "Error parsing --steps"),
    (["train", "bc", "--steps", "0"], "steps must be an integer >= 1, got 0"),
    (["train", "bc", "--task", "nope"], "unknown training task 'nope'; known tasks: paper-1"),
    (["train", "bc", "--family", "nope"], "unknown training family 'nope'; known families: general"),
    (["train", "bc", "--noise", "nan"], "noise must be a number >= 0.0, got nan"),
    (["train", "bc", "--hidden-sizes", "8", "a"], "Error parsing --hidden-sizes"),
    (["train", "bc", "--stepz", "3"], "Unrecognized options: --stepz"),
    (["train", "bc", "--family", "small", "--large-agent-counts", "12"],
     "large_agent_counts must be a list of integers >= 13, got [12]"),
    (["train", "bc", "--large-agent-counts", "20"],
     "large_agent_counts needs a family (its rings join the family's formations), got [20] without one"),
    (["train", "bc", "--family", "small", "--select-round"],
     "select_round needs algorithm dagger on a family (its rounds, scored on the family's validation formations)"),
    (["train", "dagger", "--family", "small", "--selection-agent-counts", "5"],
     "selection_agent_counts must be a list of integers >= 13, got [5]"),
    (["train", "bc", "--label-scale", "0"], "label_scale must be a number > 0 or null, got 0.0"),
    (["train", "bc", "--law", "oracle"], "law must be one of ['expert', 'predictive-expert'], got 'oracle'"),
    (["train", "bc", "--law", "predictive-expert", "--architecture", "gap-scaled"],
     "law 'predictive-expert' needs architecture 'mlp' (the 'gap-scaled' network's own part learns the "
     "expert's own term), got 'gap-scaled'"),
    (["train", "nope"], "unknown trainer 'nope'"),
    (["train", "bc", "--config", "missing.json"], "config file not found: missing.json"),
    (["dataset", "--task", "paper-1", "--episodes", "0", "--seed", "0"], "argument --episodes: must be >= 1, got 0"),
    (["dataset", "--task", "paper-1", "--episodes", "1", "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
    (["dataset", "--task", "paper-1", "--episodes", "1", "--seed", "0", "--noise", "-1"], "argument --noise: must be"),
    (["dataset", "--task", "nope", "--episodes", "1", "--seed", "0"], "unknown training task 'nope'"),
    (["dataset", "--task", "paper-1", "--family", "general", "--episodes", "1", "--seed", "0"], "not allowed with"),
])
def test_bad_flags_exit_2_naming_the_problem(argv, fragment, capsys, tmp_path):
    if argv[0] == "train" and "--task" not in argv and "--family" not in argv and "nope" not in argv:
        argv = argv + ["--task", "paper-1"]
    code, error = run_cli(argv + ["--out", str(tmp_path / "out")], capsys)
    assert code == 2 and fragment in error, error
    assert "Traceback" not in error
    assert not (tmp_path / "out").exists()


def test_bad_files_exit_2_naming_the_file(capsys, tmp_path):
    config = tmp_path / "config.json"
    config.write_text('{"steps": 3, "stepz": 4}')
    code, error = run_cli(["train", "bc", "--config", str(config), "--task", "paper-1", "--out", str(tmp_path / "a")], capsys)
    assert code == 2 and f"config file {config}: unknown key(s) ['stepz']" in error
    config.write_text("{not json")
    code, error = run_cli(["train", "bc", "--config", str(config), "--out", str(tmp_path / "a")], capsys)
    assert code == 2 and f"cannot read config file {config}" in error
    foreign = tmp_path / "foreign.hdf5"
    foreign.write_bytes(b"\x89HDF\r\n" + bytes(40))
    code, error = run_cli(["train", "bc", "--dataset", str(foreign), "--out", str(tmp_path / "b")], capsys)
    assert code == 2 and f"cannot read data set {foreign}" in error
    code, error = run_cli(["train", "--resume", str(tmp_path)], capsys)
    assert code == 2 and f"cannot resume: {tmp_path} holds no run.json of a training run" in error
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_existing_outputs_are_never_overwritten_without_force(capsys, tmp_path):
    out = str(tmp_path / "run")
    assert run_cli(["train", "bc", *tiny_flags(out)], capsys)[0] == 0
    before = open(os.path.join(out, "policy.pt"), "rb").read()
    code, error = run_cli(["train", "bc", *tiny_flags(out), "--seed", "9"], capsys)
    assert code == 2 and f"{out} already holds a training run; pass --force" in error
    assert open(os.path.join(out, "policy.pt"), "rb").read() == before
    assert run_cli(["train", "bc", *tiny_flags(out), "--seed", "9", "--force"], capsys)[0] == 0
    assert open(os.path.join(out, "policy.pt"), "rb").read() != before
    data = str(tmp_path / "data")
    flags = ["dataset", "--task", "paper-1", "--episodes", "1", "--horizon", "3", "--seed", "0", "--out", data, "--no-progress"]
    assert run_cli(flags, capsys)[0] == 0
    written = open(os.path.join(data, NATIVE_FILE), "rb").read()
    code, error = run_cli(flags[:-1] + ["--seed", "1", "--no-progress"], capsys)
    assert code == 2 and "already exists; pass --force to overwrite it" in error
    assert open(os.path.join(data, NATIVE_FILE), "rb").read() == written
    assert run_cli(flags + ["--force"], capsys)[0] == 0


def test_eval_scores_a_training_output_folder(capsys, tmp_path):
    out = str(tmp_path / "run")
    assert run_cli(["train", "bc", *tiny_flags(out)], capsys)[0] == 0
    code, error = run_cli(["eval", "--policy", out, "--task", "paper-1-v1", "--episodes", "1", "--horizon", "3",
                           "--no-plots", "--no-progress", "--out", str(tmp_path / "eval")], capsys)
    assert code == 0, error
    assert (tmp_path / "eval" / "scores.json").exists()


def test_curves_of_a_dagger_run_have_one_point_per_round_against_expert_labels(tmp_path):
    config = ImitationConfig(**{**TINY, "algorithm": "dagger", "rounds": 2, "steps_per_round": 10, "beta": 0.5})
    train(config, str(tmp_path / "run"), show_progress=False)
    out = str(tmp_path / "dagger")
    assert run_curves(["--run", f"dagger={tmp_path / 'run'}", "--task", "paper-1-v1", "--episodes", "1",
                       "--out", out]) == 0
    (curve,) = load_curves(out + ".curves.json")
    labels = [int(read_mlp_checkpoint(str(tmp_path / "run" / f"round_{k}.pt"))["extra"]["expert_labels"])
              for k in range(3)]
    assert curve.step_unit == "expert_labels" and [point.step for point in curve.points] == labels
    assert labels[0] < labels[1] < labels[2]
