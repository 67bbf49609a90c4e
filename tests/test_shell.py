"""The trainer shell: every config field is a flag of its trainer's --help, bool fields are
switches, flags override --config, one --resume for every trainer, the run folder refuses an
existing run, every run folder holds TensorBoard events and a CSV with the shared columns,
seed streams are disjoint, and the SB3 private attributes the PPO resume reads still exist."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from typing import List

import numpy as np
import pytest

from formation_marl_cli.main import main
from train.common.config import NetworkConfig, TrainerConfig
from train.common.run_logger import COMMON_COLUMNS
from train.common.shell import ConfigError, RunFolder, parse_trainer_command
from train.data.family import FORMATION_BLOCKS, SEED_TAGS, START_ROUNDS
from train.registry import TRAINERS, load_trainer, trainer_names

TINY_BC = ["--task", "paper-1", "--episodes", "2", "--horizon", "5", "--hidden-sizes", "8", "--batch-size", "16",
           "--steps", "20", "--log-every-minibatches", "5", "--checkpoint-every-minibatches", "5", "--seed", "1", "--no-progress"]
TINY_PPO = ["--task", "paper-1", "--timesteps", "768", "--num-envs", "2", "--n-steps", "32", "--batch-size", "128",
            "--n-epochs", "1", "--hidden-sizes", "8", "--horizon", "40", "--checkpoint-every-agent-steps", "384",
            "--snapshot-every-agent-steps", "0", "--seed", "3", "--no-progress"]


def run(argv: List[str], capsys) -> tuple:
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize("name", trainer_names())
def test_help_lists_every_config_field_with_its_doc(name, capsys):
    code, out, _ = run(["train", name, "--help"], capsys)
    assert code == 0
    text = " ".join(out.split())
    for field in dataclasses.fields(load_trainer(name).config_class):
        if field.name in load_trainer(name).fixed:
            continue
        flag = "--" + field.name.replace("_", "-")
        assert flag in text, (name, flag)
    for option in ("--out", "--config", "--force"):
        assert option in text


@pytest.mark.parametrize("arguments", [["--help"], ["train", "--help"]])
def test_the_help_texts_list_every_registered_trainer(arguments, capsys):
    code, out, _ = run(arguments, capsys)
    assert code == 0
    for entry in TRAINERS:
        assert entry.name in out, (arguments, entry.name)
    if arguments[0] == "train":
        for entry in TRAINERS:
            assert f"  {entry.name} " in out and entry.summary.split()[0] in out


@pytest.mark.parametrize("name", trainer_names())
def test_every_trainer_config_derives_from_the_one_base(name):
    config_class = load_trainer(name).config_class
    assert issubclass(config_class, TrainerConfig), config_class
    names = {field.name for field in dataclasses.fields(config_class)}
    assert "seed" in names
    if issubclass(config_class, NetworkConfig):
        assert {"hidden_sizes", "activation", "obs_std_floor", "threads"} <= names


def test_a_renamed_key_in_a_config_file_is_refused_with_its_new_name(tmp_path, capsys):
    config = tmp_path / "old.json"
    config.write_text('{"task": "paper-1", "checkpoint_every": 5}')
    code, _, error = run(["train", "bc", "--config", str(config), "--out", str(tmp_path / "run")], capsys)
    assert code == 2
    assert "unknown key(s) ['checkpoint_every']; checkpoint_every is now checkpoint_every_minibatches; known keys:" in error


def test_bool_fields_are_switches_and_flags_override_the_config_file(tmp_path):
    @dataclasses.dataclass
    class Toy:
        steps: int = 1
        """Steps."""
        verbose: bool = False
        """A switch."""
        sizes: List[int] = dataclasses.field(default_factory=lambda: [4])
        """Widths."""

        def validate(self):
            if self.steps < 1:
                raise ConfigError(f"steps must be >= 1, got {self.steps}")
            return self

    from train.common.shell import Trainer

    trainer = Trainer("toy", Toy, "A toy.", lambda *args: "", ())
    path = tmp_path / "toy.json"
    path.write_text(json.dumps({"steps": 5, "sizes": [7, 7]}))
    config, out, force, progress = parse_trainer_command(trainer, ["--config", str(path), "--verbose", "--out", "x"])
    assert (config.steps, config.verbose, config.sizes, out, force, progress) == (5, True, [7, 7], "x", False, True)
    config, *_ = parse_trainer_command(trainer, ["--config", str(path), "--steps", "9", "--out", "x", "--no-progress"])
    assert config.steps == 9 and config.verbose is False
    with pytest.raises(ConfigError, match="steps must be >= 1, got 0"):
        parse_trainer_command(trainer, ["--steps", "0", "--out", "x"])
    path.write_text(json.dumps({"stepz": 5}))
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['stepz'\]"):
        parse_trainer_command(trainer, ["--config", str(path), "--out", "x"])


def test_force_removes_the_runs_files_and_nothing_else(tmp_path):
    folder = RunFolder(str(tmp_path), ("policy.pt", "round_*.pt"))
    (tmp_path / "notes.txt").write_text("mine")
    assert not folder.holds_run()
    (tmp_path / "round_3.pt").write_bytes(b"x")
    assert folder.holds_run()
    folder.clear()
    assert sorted(os.listdir(tmp_path)) == ["notes.txt"]


def _columns(folder: str) -> List[str]:
    with open(os.path.join(folder, "log.csv"), newline="", encoding="utf-8") as stream:
        return next(csv.reader(stream))


@pytest.mark.parametrize("trainer, flags", [("bc", TINY_BC), ("dagger", TINY_BC + ["--rounds", "1", "--steps-per-round", "5"]),
                                            ("ppo", TINY_PPO)])
def test_run_folders_hold_tensorboard_events_and_the_shared_columns(trainer, flags, tmp_path, capsys):
    out = str(tmp_path / trainer)
    code, _, err = run(["train", trainer, *flags, "--out", out], capsys)
    assert code == 0, err
    columns = _columns(out)
    assert tuple(columns[:3]) == COMMON_COLUMNS
    assert all(name.startswith(("losses/", "charts/")) or name in ("iteration", "round") for name in columns[3:])
    assert any(name.startswith("losses/") for name in columns)
    events = os.listdir(os.path.join(out, "tensorboard"))
    assert any(name.startswith("events.out.tfevents") for name in events)
    run_record = json.load(open(os.path.join(out, "run.json")))
    assert run_record["trainer"] == trainer and run_record["command"][:3] == ["formation-marl", "train", trainer]
    # config.json is a config file of the same trainer: the run can be made again from it.
    again = str(tmp_path / (trainer + "-again"))
    code, _, err = run(["train", trainer, "--config", os.path.join(out, "config.json"), "--no-progress", "--out", again],
                       capsys)
    assert code == 0, err
    import torch

    first = torch.load(os.path.join(out, "policy.pt"), weights_only=True)["state_dict"]
    second = torch.load(os.path.join(again, "policy.pt"), weights_only=True)["state_dict"]
    assert all(torch.equal(first[key], second[key]) for key in first)


def test_resume_of_a_folder_without_a_run_names_the_missing_file(tmp_path, capsys):
    code, _, err = run(["train", "--resume", str(tmp_path)], capsys)
    assert code == 2 and f"cannot resume: {tmp_path} holds no run.json of a training run" in err
    code, _, err = run(["train", "--resume", str(tmp_path), "--seed", "3"], capsys)
    assert code == 2 and "give no other option but --no-progress" in err


def test_ppo_resume_continues_bit_exactly_through_the_one_resume_command(tmp_path, capsys):
    from train.ppo.config import PPOConfig
    from train.ppo.trainer import train_ppo

    config, *_ = parse_trainer_command(load_trainer("ppo"), TINY_PPO + ["--out", "x"])
    whole, killed = str(tmp_path / "whole"), str(tmp_path / "killed")
    train_ppo(config, whole, show_progress=False)
    train_ppo(PPOConfig(**dataclasses.asdict(config)), killed, stop_at_step=500, show_progress=False)
    assert not os.path.exists(os.path.join(killed, "policy.pt"))
    code, out, err = run(["train", "--resume", killed, "--no-progress"], capsys)
    assert code == 0, err
    assert f"resuming {killed} from agent-step 384 of 768" in out
    import torch

    first = torch.load(os.path.join(whole, "policy.pt"), weights_only=True)["state_dict"]
    second = torch.load(os.path.join(killed, "policy.pt"), weights_only=True)["state_dict"]
    assert all(torch.equal(first[key], second[key]) for key in first)


def test_sb3_still_has_the_private_attributes_the_resume_state_reads():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from formation_marl import sb3_vec_env
    from train.ppo.trainer import sb3_rollout_state

    rows = VecNormalize(sb3_vec_env(1, formation="paper-1", max_steps=10))
    model = PPO("MlpPolicy", rows, n_steps=8, batch_size=8, n_epochs=1, device="cpu")
    model.learn(8)
    # A rename in SB3 fails here, loudly, rather than in a resumed run.
    state = sb3_rollout_state(model)
    assert np.shape(state["last_obs"]) == (6, 23) and np.shape(state["last_episode_starts"]) == (6,)
    assert np.shape(state["old_obs"]) == (6, 23)


def test_named_seed_streams_and_blocks_are_disjoint():
    assert len(set(SEED_TAGS.values())) == len(SEED_TAGS)
    rounds = sorted(START_ROUNDS.values())
    # DAgger counts rounds up from 0 and stays below the validation round.
    assert rounds[0] == START_ROUNDS["dagger"] == 0 and START_ROUNDS["validation"] < START_ROUNDS["rllib_normaliser"]
    assert START_ROUNDS["rllib_normaliser"] < START_ROUNDS["benchmarl_normaliser"] < START_ROUNDS["rllib_training"]
    assert FORMATION_BLOCKS["training"] == 0 < FORMATION_BLOCKS["ppo_pool"]
