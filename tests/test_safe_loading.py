"""Scoring a file from a stranger runs none of its code: SB3 ``.zip`` files and their
``VecNormalize`` statistics are read as data, RLlib checkpoints are refused unless unpickling
is asked for, and ``.pt`` files are read with ``torch.load(weights_only=True)``.

Each hostile file carries a pickle whose loading would create a marker file; every test checks
the marker is absent afterwards.
"""

import base64
import io
import json
import os
import pickle
import re
import zipfile

import numpy as np
import pytest

from baselines.checkpoints import PolicyLoadError
from baselines.sb3_files import DataOnlyUnpickler, read_vecnormalize
from eval.policies import make_policy
from eval.suite import get_task
from formation_marl_cli.main import main

gymnasium = pytest.importorskip("gymnasium")
stable_baselines3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")


class Payload:
    """Unpickling this creates ``marker`` (a stand-in for any code a file could run)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def payload_bytes(marker):
    return pickle.dumps(Payload(marker))


@pytest.fixture
def simulator():
    return get_task("paper-1-v1").make_simulator(2, 5)


def row_env(obs_dim, bound=20.0):
    class RowEnv(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gymnasium.spaces.Box(-bound, bound, (2,), np.float32)

        def reset(self, seed=None, options=None):
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action):
            return np.zeros(obs_dim, np.float32), 0.0, True, False, {}

    return RowEnv()


def saved_model(tmp_path, obs_dim, name="model.zip", **policy_kwargs):
    model = stable_baselines3.PPO("MlpPolicy", row_env(obs_dim, bound=0.7), n_steps=8, batch_size=8, seed=0,
                                  device="cpu", policy_kwargs=policy_kwargs or None)
    with torch.no_grad():  # weights that are not SB3's initialisation, so the action is not near zero
        for parameter in model.policy.parameters():
            parameter.add_(0.3 * torch.randn_like(parameter))
    path = tmp_path / name
    model.save(str(path))
    return model, str(path)


def saved_vecnormalize(tmp_path, obs_dim, name="vecnormalize.pkl", clip_obs=3.0):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    normalizer = VecNormalize(DummyVecEnv([lambda: row_env(obs_dim)]), clip_obs=clip_obs)
    generator = np.random.default_rng(0)
    normalizer.obs_rms.mean = generator.normal(size=obs_dim)
    normalizer.obs_rms.var = generator.uniform(0.1, 4.0, size=obs_dim)
    path = tmp_path / name
    normalizer.save(str(path))
    return normalizer, str(path)


def rewrite_entry(path, entry, content):
    """The archive ``path`` with ``entry`` replaced by ``content`` (bytes)."""
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    entries[entry] = content
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


@pytest.mark.parametrize("policy_kwargs", [{}, {"net_arch": {"pi": [24, 12], "vf": [8]}, "activation_fn": torch.nn.ReLU}])
def test_sb3_model_read_as_data_acts_as_sb3_predict(tmp_path, simulator, policy_kwargs):
    obs_dim = simulator.layout.size
    model, path = saved_model(tmp_path, obs_dim, **policy_kwargs)
    normalizer, _ = saved_vecnormalize(tmp_path, obs_dim)
    observations, _ = simulator.reset(seed=2)
    observations = observations * 3.0  # some components beyond clip_obs standard deviations
    safe = make_policy(path, simulator)
    assert safe.model is None and safe.statistics is not None
    normalizer.training = False
    expected, _ = model.predict(normalizer.normalize_obs(observations.reshape(-1, obs_dim)), deterministic=True)
    np.testing.assert_array_equal(safe.act(observations).reshape(-1, 2), expected.astype(np.float64))
    assert np.abs(expected).max() == pytest.approx(0.7)  # the model's action box clips, as predict does
    trusted = make_policy(path, simulator, allow_pickle=True)
    np.testing.assert_array_equal(trusted.act(observations), safe.act(observations))


def test_pickled_payload_in_sb3_data_is_never_unpickled(tmp_path, simulator):
    marker = tmp_path / "ran"
    _, path = saved_model(tmp_path, simulator.layout.size)
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
    hostile = base64.b64encode(payload_bytes(marker)).decode()
    for value in data.values():
        if isinstance(value, dict) and ":serialized:" in value:
            value[":serialized:"] = hostile
    rewrite_entry(path, "data", json.dumps(data).encode())
    policy = make_policy(path, simulator)  # the weights and the plain JSON fields only
    assert policy.act(simulator.reset(seed=0)[0]).shape == (2, 6, 2)
    assert main(["eval", "--policy", path, "--task", "paper-1-v1", "--episodes", "1", "--horizon", "5",
                 "--out", str(tmp_path / "run"), "--no-progress", "--no-plots", "--resamples", "10"]) == 0
    assert not marker.exists()


def test_pickled_payload_in_sb3_optimizer_is_never_opened(tmp_path, simulator):
    marker = tmp_path / "ran"
    _, path = saved_model(tmp_path, simulator.layout.size)
    rewrite_entry(path, "policy.optimizer.pth", payload_bytes(marker))
    rewrite_entry(path, "pytorch_variables.pth", payload_bytes(marker))
    make_policy(path, simulator)
    assert not marker.exists()


def test_pickled_payload_as_sb3_weights_is_refused(tmp_path, simulator, capsys):
    marker = tmp_path / "ran"
    _, path = saved_model(tmp_path, simulator.layout.size)
    buffer = io.BytesIO()
    torch.save({"action_net.weight": Payload(marker)}, buffer)
    rewrite_entry(path, "policy.pth", buffer.getvalue())
    message = f"cannot load policy from {path}: policy.pth is not a state dict of tensors (UnpicklingError)"
    with pytest.raises(PolicyLoadError, match=f"^{re.escape(message)}$"):
        make_policy(path, simulator)
    assert main(["eval", "--policy", path, "--task", "paper-1-v1", "--out", str(tmp_path / "run")]) == 2
    assert capsys.readouterr().err == f"formation-marl eval: error: {message}\n"
    assert not marker.exists()


def test_custom_policy_class_is_refused_with_the_unpickling_route(tmp_path, simulator):
    _, path = saved_model(tmp_path, simulator.layout.size, activation_fn=torch.nn.ELU)
    with pytest.raises(PolicyLoadError, match=re.escape("activation 'ELU' is not one of ['Tanh', 'ReLU']; if the file "
                                                        "is your own, load it with SB3's loader (formation-marl eval "
                                                        "--allow-pickle")):
        make_policy(path, simulator)
    assert make_policy(path, simulator, allow_pickle=True).act(simulator.reset(seed=0)[0]).shape == (2, 6, 2)


def test_pickled_payload_in_vecnormalize_runs_nothing(tmp_path, simulator):
    marker = tmp_path / "ran"
    obs_dim = simulator.layout.size
    _, path = saved_model(tmp_path, obs_dim)
    statistics = tmp_path / "vecnormalize.pkl"
    statistics.write_bytes(payload_bytes(marker))
    message = (f"cannot load the VecNormalize statistics {statistics}: not a pickled VecNormalize "
               "(its observation statistics obs_rms are missing)")
    with pytest.raises(PolicyLoadError, match=f"^{re.escape(message)}$"):
        make_policy(path, simulator)
    # A payload planted inside real statistics: the rest is read, the payload stays a record.
    normalizer, _ = saved_vecnormalize(tmp_path, obs_dim)
    normalizer.obs_rms.count = Payload(marker)
    normalizer.save(str(statistics))
    read = read_vecnormalize(str(statistics), obs_dim)
    np.testing.assert_array_equal(read.mean, normalizer.obs_rms.mean)
    make_policy(path, simulator)
    assert not marker.exists()


def test_data_only_unpickler_imports_nothing_it_is_told_to():
    loaded = DataOnlyUnpickler(io.BytesIO(pickle.dumps({"array": np.arange(3.0), "call": Payload("/nonexistent/x")}))).load()
    np.testing.assert_array_equal(loaded["array"], np.arange(3.0))
    assert loaded["call"].global_name in ("io.open", "builtins.open")
    assert loaded["call"].args == ("/nonexistent/x", "w")


def test_rllib_checkpoint_is_refused_without_allow_pickle(tmp_path, simulator, capsys):
    marker = tmp_path / "ran"
    folder = tmp_path / "checkpoint"
    module = folder / "learner_group" / "learner" / "rl_module" / "shared"
    module.mkdir(parents=True)
    (folder / "rllib_checkpoint.json").write_text("{}")
    obs_dim = simulator.layout.size
    (folder / "formation_marl_policy.json").write_text(json.dumps(
        {"obs_mean": [0.0] * obs_dim, "obs_std": [1.0] * obs_dim, "policy_id": "shared"}))
    for name in ("module_state.pkl", "class_and_ctor_args.pkl"):
        (module / name).write_bytes(payload_bytes(marker))
    assert main(["eval", "--policy", str(folder), "--task", "paper-1-v1", "--out", str(tmp_path / "run")]) == 2
    error = capsys.readouterr().err
    assert error.startswith(f"formation-marl eval: error: cannot load policy from {folder}: RLlib restores a "
                            "checkpoint by unpickling it, which may run code stored in it; score the policy.pt")
    assert f"formation-marl convert --allow-pickle {folder} --out policy.pt" in error
    assert not marker.exists()


def test_pickled_object_in_pt_file_is_refused(tmp_path, simulator):
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pt"
    torch.save({"format": "formation-marl-mlp-v1", "state_dict": {}, "config": Payload(marker)}, str(path))
    message = f"cannot load policy from {path}: not a torch checkpoint (UnpicklingError)"
    with pytest.raises(PolicyLoadError, match=f"^{re.escape(message)}$"):
        make_policy(str(path), simulator)
    assert not marker.exists()


def test_convert_writes_a_pt_that_acts_as_the_sb3_model(tmp_path, simulator, capsys):
    obs_dim = simulator.layout.size
    _, path = saved_model(tmp_path, obs_dim, net_arch=[16, 8])
    saved_vecnormalize(tmp_path, obs_dim, clip_obs=1e6)  # the trainer's: no observation is clipped
    out = str(tmp_path / "converted.pt")
    assert main(["convert", path, "--out", out]) == 0
    assert capsys.readouterr().out == (f"wrote {out}: SB3 PPO [16, 8] tanh, with VecNormalize statistics; the model "
                                       "clipped normalised observations at ±1e+06, the .pt does not\n")
    observations, _ = simulator.reset(seed=4)
    model_actions = make_policy(path, simulator).act(observations)
    # The .pt has no action clip: the env clips into its box, which here is the model's own.
    np.testing.assert_allclose(np.clip(make_policy(out, simulator).act(observations), -0.7, 0.7), model_actions,
                               rtol=0, atol=1e-6)
    before = os.path.getmtime(out)
    with pytest.raises(SystemExit) as raised:
        main(["convert", path, "--out", out])
    assert raised.value.code == 2
    assert f"argument --out: {out} exists; pass --force to replace it" in capsys.readouterr().err
    assert os.path.getmtime(out) == before


def test_convert_refuses_an_rllib_checkpoint_without_allow_pickle(tmp_path, capsys):
    marker = tmp_path / "ran"
    folder = tmp_path / "checkpoint"
    folder.mkdir()
    (folder / "rllib_checkpoint.json").write_text("{}")
    (folder / "formation_marl_policy.json").write_text("{}")
    (folder / "state.pkl").write_bytes(payload_bytes(marker))
    assert main(["convert", str(folder), "--out", str(tmp_path / "out.pt")]) == 2
    assert capsys.readouterr().err == (f"formation-marl convert: error: cannot convert {folder}: RLlib restores a "
                                       "checkpoint by unpickling it, which may run code stored in it; pass "
                                       "--allow-pickle if the checkpoint is your own\n")
    assert not marker.exists() and not (tmp_path / "out.pt").exists()
