"""The committed training configs: each is named by a documented command, validates through its
trainer's config class, and points to no file outside the repository."""

import glob
import json
import os
import re

import pytest

from formation_marl_cli.main import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG_FOLDER = os.path.join(ROOT, "train", "configs")
CONFIGS = sorted(os.path.basename(path) for path in glob.glob(os.path.join(CONFIG_FOLDER, "*.json")))
# Pages a user reads commands from: the front page, the model cards and the docs.
PAGES = [os.path.join(ROOT, "README.md"), os.path.join(ROOT, "checkpoints", "README.md"),
         *sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))]  # fmt: skip
COMMAND = re.compile(r"formation-marl train (\w+)\b[^\n`|]*?--config train/configs/([\w.+-]+\.json)")
# A config value that names a file, as the trainers read it (relative to the checkout).
FILE_SUFFIXES = (".pt", ".zip", ".json", ".h5", ".hdf5", ".pkl", ".npz")


def _train_api():
    """The trainer registry and the config reader: the one place this file imports ``train``."""
    from train.common.config import config_from_values, read_config_file
    from train.registry import loaded_trainers

    return loaded_trainers, read_config_file, config_from_values


def documented_commands():
    """``{config file name: {trainer names}}`` from every ``formation-marl train T ... --config`` in the pages."""
    named = {}
    for page in PAGES:
        with open(page, encoding="utf-8") as stream:
            text = stream.read()
        for trainer, config in COMMAND.findall(text.replace("\\\n", " ")):
            named.setdefault(config, set()).add(trainer)
    return named


def test_every_config_is_named_by_a_documented_command_of_one_trainer():
    named = documented_commands()
    trainers = set(_train_api()[0]())
    assert not sorted(set(CONFIGS) - set(named)), "configs no card or doc names"
    assert not sorted(set(named) - set(CONFIGS)), "documented configs that do not exist"
    for config, used_by in named.items():
        assert len(used_by) == 1 and used_by <= trainers, (config, used_by)


def string_values(value):
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from string_values(item)
    elif isinstance(value, list):
        for item in value:
            yield from string_values(item)


@pytest.mark.parametrize("config", CONFIGS)
def test_a_config_points_to_no_file_outside_the_repository(config):
    with open(os.path.join(CONFIG_FOLDER, config), encoding="utf-8") as stream:
        values = json.load(stream)
    for text in string_values(values):
        if "=" in text or not (os.sep in text or text.endswith(FILE_SUFFIXES)):
            continue  # an env field (``observation_delay=5``) or a name (a task, a law)
        path = os.path.normpath(os.path.join(ROOT, text))
        assert not os.path.isabs(text) and os.path.commonpath([ROOT, path]) == ROOT, (config, text)
        assert os.path.isfile(path), (config, text)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """A data set for the offline configs, which name their data set on the command line."""
    folder = str(tmp_path_factory.mktemp("data") / "paper-1")
    assert main(["dataset", "--task", "paper-1", "--episodes", "2", "--horizon", "20", "--seed", "0",
                 "--out", folder, "--no-progress"]) == 0  # fmt: skip
    return folder


@pytest.mark.parametrize("config", CONFIGS)
def test_a_config_validates_through_its_trainers_config_class(config, tiny_dataset):
    trainers, read_config_file, config_from_values = _train_api()
    (trainer_name,) = documented_commands()[config]
    trainer = trainers([trainer_name])[trainer_name]
    values = read_config_file(os.path.join(CONFIG_FOLDER, config), trainer.config_class)
    values.update(trainer.fixed)
    if trainer_name == "offline":
        values.setdefault("dataset", tiny_dataset)
    assert isinstance(config_from_values(trainer.config_class, values), trainer.config_class)
