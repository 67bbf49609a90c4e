"""Data sets: the native HDF5 round trip, DART noise, atomic writes, refused files, the
Minari export, the quality tiers' behaviour scores in order, and training seeds disjoint
from the evaluation suite."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

from baselines import LimitCycleExpert
from formation_marl import FormationSimulator
from train.data.collect import collect
from train.data.datasets import (
    DATASET_FORMAT_VERSION,
    NATIVE_FILE,
    DatasetError,
    collect_dataset,
    load_minari,
    load_native,
    write_minari,
    write_native,
)
from train.data.family import (
    SEED_TAGS,
    alternating_radii_scenarios,
    family_scenarios,
    reset_seed,
    scenario_starts,
    snapshot_selection_scenarios,
    task_scenario,
)
from train.data.tiers import QUALITIES, REPLAY_ROUNDS

HORIZON = 12


@pytest.fixture(scope="module")
def noisy_dataset():
    return collect_dataset("paper-1", [task_scenario("paper-1")], episodes=3, seed=5, horizon=HORIZON, noise=0.3)


@pytest.fixture()
def written(tmp_path, noisy_dataset):
    path = str(tmp_path / NATIVE_FILE)
    write_native(path, noisy_dataset)
    return path


def test_native_round_trip_keeps_shapes_labels_and_metadata(written, noisy_dataset):
    loaded = load_native(os.path.dirname(written))
    assert len(loaded.episodes) == 3
    episode = loaded.episodes[0]
    num_agents, obs_dim = 6, episode.observations.shape[-1]
    assert episode.observations.shape == (HORIZON + 1, num_agents, obs_dim)
    assert episode.actions.shape == episode.executed_actions.shape == (HORIZON, num_agents, 2)
    assert episode.rewards.shape == episode.terminations.shape == episode.truncations.shape == (HORIZON, num_agents)
    assert episode.state.shape == (HORIZON + 1, 6 * num_agents + 3)
    assert episode.truncations[-1].all() and not episode.terminations.any()
    expert = LimitCycleExpert(FormationSimulator(1, task_scenario("paper-1").env_config(HORIZON)))
    for stored in loaded.episodes:
        np.testing.assert_allclose(stored.actions, expert.act(stored.observations[:-1]), rtol=0, atol=1e-12)
    metadata = loaded.metadata
    assert metadata["dataset_id"] == "formation/paper-1/expert-v0"
    assert metadata["format_version"] == DATASET_FORMAT_VERSION
    assert metadata["formation"]["R"] == [1.0] * 6 and metadata["seed"] == 5 and metadata["noise"] == 0.3
    assert metadata["expert_gains"] == {"lam1": 1.0, "lam2": 1.0, "mu": 1.0, "sigma": -1.0}
    assert metadata["dt"] == 0.05 and metadata["package_version"]
    assert np.isfinite(metadata["ref_min_score"]) and np.isfinite(metadata["ref_max_score"])
    assert metadata["ref_max_score"] > metadata["ref_min_score"]
    observations, actions = loaded.flat()
    assert observations.shape == (3 * HORIZON * num_agents, obs_dim) and actions.shape == (3 * HORIZON * num_agents, 2)
    np.testing.assert_array_equal(actions, noisy_dataset.flat()[1])


def test_dart_noise_is_executed_while_the_labels_stay_clean(written):
    episode = load_native(written).episodes[0]
    noise = episode.executed_actions - episode.actions
    assert 0.2 < noise.std() < 0.4 and abs(noise.mean()) < 0.1
    # Replaying the executed actions from the stored start reproduces the stored observations.
    config = task_scenario("paper-1").env_config(HORIZON)
    simulator = FormationSimulator(1, config, autoreset=False)
    num_agents = 6
    positions = episode.state[0, : 2 * num_agents].reshape(num_agents, 2)  # static target at the origin
    velocities = episode.state[0, 2 * num_agents : 4 * num_agents].reshape(num_agents, 2)
    observations, _ = simulator.reset(options={"positions": positions, "velocities": velocities})
    np.testing.assert_allclose(observations[0], episode.observations[0], atol=1e-12)
    for step in range(HORIZON):
        observations, *_ = simulator.step(episode.executed_actions[step][None])
        np.testing.assert_allclose(observations[0], episode.observations[step + 1], atol=1e-9)


def test_interrupted_write_leaves_nothing_that_loads(tmp_path, noisy_dataset, monkeypatch):
    import h5py

    real_create = h5py.Group.create_dataset
    calls = {"count": 0}

    def failing_create(self, *args, **kwargs):
        calls["count"] += 1
        if calls["count"] == 5:
            raise OSError(28, "No space left on device")
        return real_create(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing_create)
    path = tmp_path / NATIVE_FILE
    with pytest.raises(OSError, match="No space left"):
        write_native(str(path), noisy_dataset)
    assert os.listdir(tmp_path) == []
    with pytest.raises(DatasetError, match=f"data set not found: {path}"):
        load_native(str(tmp_path))


def test_truncated_foreign_and_wrong_version_files_are_refused_naming_the_file(tmp_path, written):
    import h5py

    data = open(written, "rb").read()
    truncated = tmp_path / "cut.hdf5"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=f"cannot read data set {truncated}: not an HDF5 file or truncated"):
        load_native(str(truncated))
    text = tmp_path / "notes.hdf5"
    text.write_text("hello")
    with pytest.raises(DatasetError, match=f"cannot read data set {text}"):
        load_native(str(text))
    foreign = tmp_path / "foreign.hdf5"
    with h5py.File(foreign, "w") as handle:
        handle.create_dataset("x", data=np.zeros(3))
    with pytest.raises(DatasetError, match=f"cannot read data set {foreign}: not a formation-marl data set"):
        load_native(str(foreign))
    old = tmp_path / "old.hdf5"
    with open(written, "rb") as source, open(old, "wb") as target:
        target.write(source.read())
    with h5py.File(old, "a") as handle:
        metadata = json.loads(handle.attrs["metadata"])
        handle.attrs["metadata"] = json.dumps({**metadata, "format_version": 99})
    with pytest.raises(DatasetError, match=f"cannot read data set {old}: format version 99"):
        load_native(str(old))
    incomplete = tmp_path / "incomplete.hdf5"
    with open(written, "rb") as source, open(incomplete, "wb") as target:
        target.write(source.read())
    with h5py.File(incomplete, "a") as handle:
        del handle.attrs["complete"]
    with pytest.raises(DatasetError, match=f"cannot read data set {incomplete}: incomplete"):
        load_native(str(incomplete))


def test_minari_export_loads_with_minari_and_keeps_reference_scores(tmp_path, noisy_dataset, monkeypatch):
    minari = pytest.importorskip("minari")
    folder = write_minari(str(tmp_path), noisy_dataset)
    assert folder == os.path.join(str(tmp_path), "formation", "paper-1", "expert-v0")
    assert sorted(os.listdir(tmp_path)) == ["formation"]
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    loaded = minari.load_dataset("formation/paper-1/expert-v0")
    assert loaded.total_episodes == 3 * 6 and loaded.total_steps == 3 * 6 * HORIZON
    assert loaded.storage.metadata["ref_max_score"] == noisy_dataset.metadata["ref_max_score"]
    assert loaded.storage.metadata["ref_min_score"] == noisy_dataset.metadata["ref_min_score"]
    assert loaded.storage.metadata["quality"] == "expert"
    # DART noise: the executed actions score a little below the clean expert they are scored against.
    assert loaded.storage.metadata["behaviour_score"] == noisy_dataset.metadata["behaviour_score"] < 1.0
    first = next(loaded.iterate_episodes())
    # Minari's actions are the executed ones (what produced the next observation); the label is in infos.
    np.testing.assert_array_equal(first.actions, np.clip(noisy_dataset.episodes[0].executed_actions[:, 0], -20, 20))
    np.testing.assert_array_equal(first.infos["expert_action"][:-1], noisy_dataset.episodes[0].actions[:, 0])
    assert np.isnan(first.infos["expert_action"][-1]).all()
    assert load_minari(str(tmp_path)).total_episodes == 18


def test_minari_missing_gives_an_error_naming_the_extra(tmp_path, noisy_dataset, monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(DatasetError, match=r"pip install 'formation-marl\[data\]'"):
        write_minari(str(tmp_path), noisy_dataset)


@pytest.mark.parametrize("conditions", [{"observation_delay": 3}, {"observation_noise": 0.05, "action_noise": 0.1}])
def test_a_scenario_under_conditions_keeps_its_starts_and_runs_under_them(conditions):
    scenario = snapshot_selection_scenarios("small", 2, [])[1]
    conditioned = scenario.under(conditions)
    plain, perturbed = (FormationSimulator(4, item.env_config(50), autoreset=False) for item in (scenario, conditioned))
    for simulator, item in ((plain, scenario), (perturbed, conditioned)):
        simulator.reset(seed=reset_seed(item, 0, 7))
    np.testing.assert_array_equal(plain.positions, perturbed.positions)
    np.testing.assert_array_equal(plain.velocities, perturbed.velocities)
    assert all(getattr(perturbed.config, name) == value for name, value in conditions.items())
    assert conditioned.describe()["conditions"] == conditions and "conditions" not in scenario.describe()


def test_training_seeds_are_disjoint_from_the_evaluation_suite():
    from eval.suite import RANDOM_FORMATION_SEED, TASKS, random_formation

    suite_seeds = {task.seed for task in TASKS.values()} | {RANDOM_FORMATION_SEED}
    # Every training generator's first entropy word is a tag the suite never uses.
    assert not suite_seeds & set(SEED_TAGS.values())
    assert max(SEED_TAGS.values()) < min(suite_seeds)
    assert len(set(SEED_TAGS.values())) == len(SEED_TAGS)
    suite_formations = [task.spec for task in TASKS.values()] + [random_formation(n) for n in range(3, 13)]
    scenarios = family_scenarios("general", 400)
    for scenario in scenarios + alternating_radii_scenarios(200):
        for spec in suite_formations:
            same = spec.num_agents == scenario.formation.num_agents and np.allclose(spec.R, scenario.formation.R) \
                and np.allclose(spec.d, scenario.formation.d) and spec.omega == scenario.formation.omega
            assert not same, (scenario.name, spec.name)
    assert max(s.formation.num_agents for s in scenarios) >= 200
    # Training starts of the paper tasks differ from the suite's held-out starts.
    for task_id in ("paper-1-v1", "paper-2-v1", "paper-3-v1"):
        held_out, _ = TASKS[task_id].initial_states(8)
        episodes = collect(task_scenario(task_id), 1, 16, seed=0, record_state=True)
        trained = np.stack([episode.state[0, : 2 * 6] for episode in episodes]).reshape(16, 6, 2)
        distances = np.abs(trained[:, None] - held_out[None]).max(axis=(2, 3))
        assert distances.min() > 1e-3
    near_ring = next(s for s in scenarios if s.start_spread is not None)
    for task_id in ("scale-n50-v1", "scale-n200-v1"):
        assert TASKS[task_id].spec.num_agents != near_ring.formation.num_agents or not np.allclose(
            scenario_starts(near_ring, near_ring.env_config(10), 0, 2)[0], TASKS[task_id].initial_states(2)[0])


TIER_HORIZON = 200


@pytest.fixture(scope="module")
def tiers():
    scenarios = [task_scenario("paper-1")]
    return {quality: collect_dataset("paper-1", scenarios, episodes=3, seed=4, horizon=TIER_HORIZON, quality=quality)
            for quality in QUALITIES}


def test_behaviour_scores_are_in_the_order_of_the_tiers(tiers):
    scores = {quality: dataset.metadata["behaviour_score"] for quality, dataset in tiers.items()}
    assert scores["random"] < 0.1
    assert 0.3 <= scores["medium"] <= 0.8
    assert scores["medium"] < scores["mixed"] < scores["expert"]
    assert abs(scores["expert"] - 1.0) <= 0.02
    by_part = tiers["mixed"].metadata["behaviour_score_by_part"]
    assert by_part["medium"] == pytest.approx(scores["medium"]) and by_part["expert"] == pytest.approx(1.0)
    rounds = tiers["replay"].metadata["behaviour_score_by_part"]
    assert list(rounds) == [f"round {index}" for index in range(REPLAY_ROUNDS)]
    assert rounds["round 0"] < rounds[f"round {REPLAY_ROUNDS - 1}"]
    counts = {quality: dataset.metadata["num_episodes"] for quality, dataset in tiers.items()}
    assert counts == {"expert": 3, "medium": 3, "mixed": 6, "random": 3, "replay": 3 * REPLAY_ROUNDS}


def test_every_tier_labels_its_states_with_the_expert_and_stores_what_it_executed(tiers):
    expert = LimitCycleExpert(FormationSimulator(1, task_scenario("paper-1").env_config(TIER_HORIZON)))
    for quality, dataset in tiers.items():
        assert dataset.metadata["quality"] == quality and dataset.metadata["behaviour_policy"]
        assert dataset.metadata["dataset_id"] == f"formation/paper-1/{quality}-v0"
        episode = dataset.episodes[0]
        np.testing.assert_allclose(episode.actions, expert.act(episode.observations[:-1]), rtol=0, atol=1e-12)
        differs = not np.allclose(episode.executed_actions, episode.actions)
        assert differs == (quality != "expert"), quality
    # The mixed tier's medium and expert halves start from the same states.
    mixed = tiers["mixed"].episodes
    assert [episode.behaviour["policy"] for episode in mixed] == ["medium"] * 3 + ["expert"] * 3
    np.testing.assert_array_equal(mixed[0].observations[0], mixed[3].observations[0])
    transitions = tiers["medium"].transitions()
    episode = tiers["medium"].episodes[0]
    rows = episode.num_steps * episode.num_agents
    np.testing.assert_allclose(transitions.actions[:rows], episode.executed_actions.reshape(-1, 2).astype(np.float32))
    np.testing.assert_allclose(transitions.next_observations[: episode.num_agents], episode.observations[1].astype(np.float32))
    assert not transitions.terminals.any()


def test_tier_metadata_and_episode_behaviour_survive_the_native_round_trip(tmp_path, tiers):
    path = str(tmp_path / NATIVE_FILE)
    write_native(path, tiers["replay"])
    loaded = load_native(path)
    for key in ("quality", "behaviour_policy", "behaviour_score", "behaviour_score_by_part", "ref_min_score"):
        assert loaded.metadata[key] == tiers["replay"].metadata[key], key
    assert [episode.behaviour for episode in loaded.episodes] == [episode.behaviour for episode in tiers["replay"].episodes]
    np.testing.assert_array_equal(loaded.transitions().actions, tiers["replay"].transitions().actions)


def test_the_replay_tier_is_reproducible_from_its_seed():
    scenarios = [task_scenario("paper-1")]
    first, again, other = (collect_dataset("paper-1", scenarios, episodes=1, seed=seed, horizon=20, quality="replay")
                           for seed in (7, 7, 8))
    for one, two in zip(first.episodes, again.episodes):
        np.testing.assert_array_equal(one.executed_actions, two.executed_actions)
    assert not np.array_equal(first.episodes[-1].executed_actions, other.episodes[-1].executed_actions)


def test_the_behaviour_score_is_the_evaluation_score_one_start_at_a_time():
    import eval.scores
    from formation_marl.metrics import log_scores

    assert eval.scores.log_scores is log_scores
    errors = [(0.5, 0.1, 2.0), (0.1, 0.1, 2.0), (2.0, 0.1, 2.0), (3.0, 0.1, 2.0), (0.5, 2.0, 2.0), (0.0, 0.1, 2.0)]
    per_start = log_scores(*np.array(errors).T)
    for (policy, expert, zero), score in zip(errors, per_start):
        np.testing.assert_equal(float(log_scores(policy, expert, zero)), score)


def test_dart_noise_is_refused_outside_the_expert_tier(tmp_path, capsys):
    from formation_marl_cli.main import main

    with pytest.raises(SystemExit) as exit_:
        main(["dataset", "--task", "paper-1", "--episodes", "1", "--seed", "0", "--quality", "medium", "--noise", "0.1",
              "--out", str(tmp_path / "d")])
    assert exit_.value.code == 2 and "DART noise is for --quality expert" in capsys.readouterr().err
