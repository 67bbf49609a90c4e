"""``formation-marl train offline``: every algorithm writes a ``.pt`` that ``eval`` scores, a
seed fixes the weights, a killed run resumes to the same weights, the exported policy acts
like the trained actor in action units, and foreign or truncated data sets are refused."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from baselines.checkpoints import read_mlp_checkpoint
from baselines.learned import TorchMLPPolicy
from tests.test_train import log_rows, run_cli
from train.data.datasets import NATIVE_FILE, collect_dataset, load_native, write_native
from train.data.family import task_scenario
from train.offline.trainer import OfflineConfig, train

TINY = dict(steps=40, hidden_sizes=[16, 16], batch_size=64, checkpoint_every_minibatches=10, log_every_minibatches=10, seed=2)


@pytest.fixture(scope="module")
def medium_dataset(tmp_path_factory) -> str:
    folder = tmp_path_factory.mktemp("medium")
    dataset = collect_dataset("paper-1", [task_scenario("paper-1")], episodes=2, seed=1, horizon=30, quality="medium")
    write_native(str(folder / NATIVE_FILE), dataset)
    return str(folder)


def state_dict(folder: str) -> dict:
    return read_mlp_checkpoint(os.path.join(folder, "policy.pt"))["state_dict"]


def test_iql_from_the_command_line_writes_a_policy_that_eval_scores(capsys, tmp_path, medium_dataset):
    out = str(tmp_path / "iql")
    code, error = run_cli(["train", "offline", "--algorithm", "iql", "--dataset", medium_dataset, "--steps", "30",
                           "--seed", "0", "--hidden-sizes", "16", "16", "--batch-size", "64", "--log-every-minibatches", "10",
                           "--no-progress", "--out", out], capsys)
    assert code == 0, error
    assert sorted(os.listdir(out)) == ["config.json", "log.csv", "policy.pt", "run.json", "state.pt", "tensorboard"]
    rows = log_rows(out)
    assert [row["step"] for row in rows] == ["10", "20", "30"]
    assert {"losses/actor_loss", "losses/critic_loss", "losses/value_loss", "charts/q_mean"} <= set(rows[0])
    assert all(np.isfinite(float(row["losses/critic_loss"])) for row in rows)
    assert rows[0]["agent_steps"] == str(2 * 30 * 6)
    extra = read_mlp_checkpoint(os.path.join(out, "policy.pt"))["extra"]
    assert extra["algorithm"] == "iql" and extra["quality"] == "medium"
    assert extra["dataset_id"] == "formation/paper-1/medium-v0" and 0.0 < extra["behaviour_score"] < 1.0
    evaluation = str(tmp_path / "eval")
    code, error = run_cli(["eval", "--policy", out, "--task", "paper-1-v1", "--episodes", "2", "--horizon", "20",
                           "--no-plots", "--no-progress", "--out", evaluation], capsys)
    assert code == 0, error
    report = json.load(open(os.path.join(evaluation, "scores.json")))
    assert "score" in json.dumps(report) and out in json.dumps(report)


@pytest.mark.parametrize("algorithm", ["bc", "td3+bc", "iql"])
def test_a_seed_fixes_the_weights(tmp_path, medium_dataset, algorithm):
    import torch

    config = dict(TINY, algorithm=algorithm, dataset=medium_dataset, steps=12)
    for name, seed in (("a", 2), ("b", 2), ("c", 3)):
        train(OfflineConfig(**dict(config, seed=seed)).validate(), str(tmp_path / name))
    first, again, other = (state_dict(str(tmp_path / name)) for name in "abc")
    assert all(torch.equal(first[key], again[key]) for key in first)
    assert not all(torch.equal(first[key], other[key]) for key in first)


@pytest.mark.parametrize("algorithm, stop", [("td3+bc", 25), ("iql", 15)])
def test_killed_and_resumed_run_ends_with_the_same_weights(tmp_path, medium_dataset, algorithm, stop):
    import torch

    config = OfflineConfig(**dict(TINY, algorithm=algorithm, dataset=medium_dataset)).validate()
    train(config, str(tmp_path / "whole"))
    assert train(config, str(tmp_path / "killed"), stop_at_step=stop) is None
    train(config, str(tmp_path / "killed"), resume=True)
    whole, resumed = state_dict(str(tmp_path / "whole")), state_dict(str(tmp_path / "killed"))
    assert all(torch.equal(whole[key], resumed[key]) for key in whole)
    assert [row["step"] for row in log_rows(str(tmp_path / "killed"))] == [
        row["step"] for row in log_rows(str(tmp_path / "whole"))]


def test_bc_on_executed_actions_exports_the_actor_in_action_units(tmp_path, medium_dataset):
    config = OfflineConfig(**dict(TINY, algorithm="bc", dataset=medium_dataset, steps=300, learning_rate=3e-3)).validate()
    path = train(config, str(tmp_path / "bc"))
    transitions = load_native(medium_dataset).transitions(np.float64)
    policy = TorchMLPPolicy(path, transitions.observations.shape[1])
    predicted = policy.act(transitions.observations)
    # The medium behaviour's mean action is 0.6 · expert: BC on the executed actions learns that, not the expert.
    scaled_expert = 0.6 * transitions.expert_actions
    assert np.mean((predicted - scaled_expert) ** 2) < np.mean((predicted - transitions.expert_actions) ** 2)
    assert np.mean((predicted - transitions.actions) ** 2) < np.mean(transitions.actions ** 2)
    assert read_mlp_checkpoint(path)["extra"]["action_scale"] == pytest.approx(
        np.abs(np.clip(transitions.actions, -20, 20)).max(axis=0).tolist(), rel=1e-6)


def test_foreign_truncated_and_missing_data_sets_are_refused_naming_the_file(capsys, tmp_path, medium_dataset):
    foreign = tmp_path / "foreign.hdf5"
    foreign.write_bytes(b"\x89HDF\r\n" + bytes(40))
    source = open(os.path.join(medium_dataset, NATIVE_FILE), "rb").read()
    truncated = tmp_path / "cut.hdf5"
    truncated.write_bytes(source[: len(source) // 2])
    for path, fragment in ((foreign, f"cannot read data set {foreign}"),
                           (truncated, f"cannot read data set {truncated}: not an HDF5 file or truncated"),
                           (tmp_path / "none", f"data set not found: {tmp_path / 'none'}")):
        code, error = run_cli(["train", "offline", "--dataset", str(path), "--out", str(tmp_path / "run")], capsys)
        assert code == 2 and fragment in error, error
    code, error = run_cli(["train", "offline", "--out", str(tmp_path / "run")], capsys)
    assert code == 2 and "give dataset" in error
    code, error = run_cli(["train", "offline", "--algorithm", "sac", "--dataset", medium_dataset,
                           "--out", str(tmp_path / "run")], capsys)
    assert code == 2 and "algorithm must be one of ['bc', 'td3+bc', 'iql'], got 'sac'" in error
    assert not (tmp_path / "run").exists()
