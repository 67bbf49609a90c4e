"""Residual policies on the expert: the gate vanishes at the desired state, step 0 is the
expert exactly, the format round-trips through eval's loader, large-ring slots start near
their ring, and a residual run resumes bit for bit."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import formation_marl as fm  # noqa: E402
from baselines import LimitCycleExpert  # noqa: E402
from baselines.checkpoints import (  # noqa: E402
    RESIDUAL_FORMAT,
    RESIDUAL_FORMAT_V1,
    PolicyLoadError,
    read_mlp_checkpoint,
    save_mlp_checkpoint,
)
from baselines.networks import build_mlp  # noqa: E402
from baselines.residual import ResidualPolicy, correction_gate, load_torch_policy  # noqa: E402
from eval.policies import make_policy  # noqa: E402
from formation_marl import ObservationLayout  # noqa: E402
from train.common.shell import ConfigError  # noqa: E402
from train.data.family import sized_scenarios  # noqa: E402
from train.ppo.config import PPOConfig  # noqa: E402
from train.ppo.envs import ScenarioVecEnv  # noqa: E402
from train.ppo.trainer import selection_scenarios, train_ppo  # noqa: E402

LAYOUT = ObservationLayout.for_action_frame("frenet")
GAINS = {"lam1": 1.0, "lam2": 1.0, "mu": 1.0, "sigma": -1.0}


def tiny_residual(**overrides) -> PPOConfig:
    values = dict(family="small", large_agent_counts=[16], residual_gate_scale=0.05, timesteps=1200, n_steps=4, batch_size=256,
                  n_epochs=1, envs_per_agent_count=1, hidden_sizes=[8], snapshot_every_agent_steps=0, checkpoint_every_agent_steps=600,
                  horizon=20, seed=2)
    values.update(overrides)
    return PPOConfig(**values).validate()


def desired_state_observations() -> np.ndarray:
    """Observations of agents exactly at their desired state (a formation moving as designed)."""
    spec = fm.FormationSpec.regular_polygon(5, radius=1.3, omega=0.4)
    env = fm.batched_env(1, formation=spec)
    angles = np.cumsum(np.r_[0.0, spec.d[:-1]])
    positions = np.stack([spec.R * np.cos(angles), spec.R * np.sin(angles)], axis=-1)
    velocities = spec.omega * np.stack([-positions[:, 1], positions[:, 0]], axis=-1)
    observations, _ = env.reset(options={"positions": positions, "velocities": velocities})
    return observations


def test_gate_is_zero_at_the_desired_state_and_grows_with_the_error():
    observations = desired_state_observations()
    np.testing.assert_allclose(correction_gate(observations, LAYOUT, 0.05), 0.0, atol=1e-12)
    moved = observations.copy()
    moved[..., LAYOUT["radial_error"]] += 0.05
    np.testing.assert_allclose(correction_gate(moved, LAYOUT, 0.05), np.tanh(1.0), rtol=1e-12)


def test_a_residual_checkpoint_is_the_expert_plus_the_gated_correction(tmp_path):
    network = build_mlp(LAYOUT.size, [8])
    path = str(tmp_path / "residual.pt")
    save_mlp_checkpoint(path, network, LAYOUT.size, [8], residual={"gate_scale": 0.1, "expert_gains": GAINS})
    assert read_mlp_checkpoint(path)["format"] == RESIDUAL_FORMAT
    env = fm.batched_env(3, formation="paper-2")
    observations, _ = env.reset(seed=4)
    policy = make_policy(path, env)
    assert isinstance(policy, ResidualPolicy)
    with torch.no_grad():
        correction = network(torch.as_tensor(observations, dtype=torch.float32)).numpy().astype(np.float64)
    expert = LimitCycleExpert(env, clip=False).act(observations)
    expected = expert + correction_gate(observations, LAYOUT, 0.1)[..., None] * correction
    np.testing.assert_allclose(policy.act(observations), expected, rtol=0, atol=1e-12)
    # At the desired state the policy is the expert, whatever the network.
    at_rest = desired_state_observations()
    np.testing.assert_allclose(policy.act(at_rest), LimitCycleExpert(fm.batched_env(1, formation="paper-1"), clip=False)
                               .act(at_rest), atol=1e-12)


def test_bad_residual_fields_are_refused_naming_them(tmp_path):
    path = str(tmp_path / "bad.pt")
    save_mlp_checkpoint(path, build_mlp(LAYOUT.size, [4]), LAYOUT.size, [4], residual={"gate_scale": 0.0, "expert_gains": GAINS})
    with pytest.raises(PolicyLoadError, match="gate_scale must be > 0"):
        load_torch_policy(path, LAYOUT.size)


def test_step_zero_of_a_residual_run_is_the_expert_exactly(tmp_path):
    # The step-0 snapshot is written before the first rollout is trained on.
    config = tiny_residual(timesteps=1, snapshot_every_agent_steps=1, checkpoint_every_agent_steps=10_000)
    out0 = str(tmp_path / "run0")
    train_ppo(config, out0, show_progress=False)
    snapshot = os.path.join(out0, "snapshots", "step_0000000000.pt")
    env = fm.batched_env(4, formation="paper-1", target="circle")
    observations, _ = env.reset(seed=9)
    policy = load_torch_policy(snapshot, LAYOUT.size)
    expert = LimitCycleExpert(env, clip=False).act(observations)
    np.testing.assert_array_equal(policy.act(observations), expert)


def test_large_ring_slots_start_near_their_ring():
    scenario = sized_scenarios(40, 1)[0]
    assert scenario.formation.num_agents == 40 and scenario.start_spread is not None
    rows = ScenarioVecEnv(2, scenario, tiny_residual())
    observations = rows.reset().reshape(2, 40, -1)
    radial = observations[..., LAYOUT["radial_error"]]
    # Near-ring starts move each agent by at most spread · R_i in radius.
    assert np.all(np.abs(radial) <= scenario.start_spread * scenario.formation.R + 1e-9)


def test_a_killed_residual_run_resumes_to_the_same_weights(tmp_path):
    whole, killed = str(tmp_path / "whole"), str(tmp_path / "killed")
    train_ppo(tiny_residual(), whole, show_progress=False)
    train_ppo(tiny_residual(), killed, stop_at_step=1000, show_progress=False)
    assert not os.path.exists(os.path.join(killed, "policy.pt"))
    train_ppo(tiny_residual(), killed, resume=True, show_progress=False)
    first = torch.load(os.path.join(whole, "policy.pt"), weights_only=True)["state_dict"]
    second = torch.load(os.path.join(killed, "policy.pt"), weights_only=True)["state_dict"]
    assert all(torch.equal(first[key], second[key]) for key in first)


FITTED = {"lam1": 2.0, "lam2": 1.5, "mu": 0.7, "sigma": -1.0}


def test_step_zero_of_a_residual_on_the_predictive_law_with_other_gains_is_that_law_exactly(tmp_path):
    config = tiny_residual(timesteps=1, snapshot_every_agent_steps=1, checkpoint_every_agent_steps=10_000, law="predictive-expert",
                           law_lam1=2.0, law_lam2=1.5, law_mu=0.7)
    out = str(tmp_path / "run")
    train_ppo(config, out, show_progress=False)
    env = fm.batched_env(4, formation="paper-2", target="figure-eight")
    observations, _ = env.reset(seed=3)
    law = LimitCycleExpert(env, clip=False, predictive=True, lam1=2.0, lam2=1.5, mu=0.7).act(observations)
    for path in (os.path.join(out, "snapshots", "step_0000000000.pt"), os.path.join(out, "policy.pt")):
        policy = load_torch_policy(path, LAYOUT.size)
        assert (policy.law, policy.dt, policy.gains.lam1, policy.gains.mu) == ("predictive-expert", 0.05, 2.0, 0.7)
    np.testing.assert_array_equal(load_torch_policy(os.path.join(out, "snapshots", "step_0000000000.pt"),
                                                    LAYOUT.size).act(observations), law)
    # The plain law with the paper's gains differs from it by far more than rounding.
    assert np.abs(law - LimitCycleExpert(env, clip=False).act(observations)).max() > 1e-2


def test_a_predictive_residual_checkpoint_is_that_law_plus_the_gated_correction(tmp_path):
    network = build_mlp(LAYOUT.size, [8])
    path = str(tmp_path / "residual.pt")
    save_mlp_checkpoint(path, network, LAYOUT.size, [8],
                        residual={"gate_scale": 0.1, "expert_gains": FITTED, "law": "predictive-expert", "dt": 0.05})
    env = fm.batched_env(3, formation="paper-3", target="constant-velocity")
    observations, _ = env.reset(seed=5)
    with torch.no_grad():
        correction = network(torch.as_tensor(observations, dtype=torch.float32)).numpy().astype(np.float64)
    law = LimitCycleExpert(env, clip=False, predictive=True, lam1=2.0, lam2=1.5, mu=0.7).act(observations)
    expected = law + correction_gate(observations, LAYOUT, 0.1)[..., None] * correction
    np.testing.assert_allclose(make_policy(path, env).act(observations), expected, rtol=0, atol=1e-12)


def test_step_zero_of_a_residual_on_the_predictive_law_with_a_lead_is_that_law_exactly(tmp_path):
    config = tiny_residual(timesteps=1, snapshot_every_agent_steps=1, checkpoint_every_agent_steps=10_000, law="predictive-expert",
                           law_lead=3.5, env_fields=["observation_delay=3"])
    out = str(tmp_path / "run")
    train_ppo(config, out, show_progress=False)
    env = fm.batched_env(4, formation="paper-2", target="figure-eight", observation_delay=3)
    observations, _ = env.reset(seed=3)
    for _ in range(5):
        observations, *_ = env.step(LimitCycleExpert(env).act(observations))
    policy = load_torch_policy(os.path.join(out, "snapshots", "step_0000000000.pt"), LAYOUT.size)
    assert (policy.law, policy.lead) == ("predictive-expert", 3.5)
    lookahead = LimitCycleExpert(env, clip=False, predictive=True, across_delay=True).act(observations)
    np.testing.assert_array_equal(policy.act(observations), lookahead)
    assert np.abs(lookahead - LimitCycleExpert(env, clip=False, predictive=True).act(observations)).max() > 1e-2


def test_a_residual_checkpoint_without_a_lead_predicts_half_a_period_ahead(tmp_path):
    path = str(tmp_path / "residual.pt")
    save_mlp_checkpoint(path, build_mlp(LAYOUT.size, [4]), LAYOUT.size, [4],
                        residual={"gate_scale": 0.1, "expert_gains": GAINS, "law": "predictive-expert", "dt": 0.05})
    assert "lead" not in torch.load(path, weights_only=True)["config"]["residual"]
    assert load_torch_policy(path, LAYOUT.size).lead == 0.5


@pytest.mark.parametrize("residual, message", [
    ({"law": "expert", "lead": 2.0}, "a lead sets how far the predictive law predicts: the 'expert' law takes none, got 2.0"),
    ({"law": "predictive-expert", "dt": 0.05, "lead": -1.0},
     "the residual law's lead must be a finite number of control periods >= 0, got -1.0"),
])
def test_bad_residual_leads_are_refused(residual, message, tmp_path):
    path = str(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=f"^save_mlp_checkpoint: {re.escape(message)}$"):
        save_mlp_checkpoint(path, build_mlp(LAYOUT.size, [4]), LAYOUT.size, [4],
                            residual={"gate_scale": 0.1, "expert_gains": GAINS, **residual})
    assert not os.path.exists(path)


def test_a_first_format_residual_file_is_the_plain_law(tmp_path):
    # A file written before the law and dt existed: format v1, no law, no dt.
    network = build_mlp(LAYOUT.size, [8])
    path = str(tmp_path / "v1.pt")
    save_mlp_checkpoint(path, network, LAYOUT.size, [8], residual={"gate_scale": 0.1, "expert_gains": FITTED})
    payload = torch.load(path, weights_only=True)
    payload["format"] = RESIDUAL_FORMAT_V1
    del payload["config"]["residual"]["law"], payload["config"]["residual"]["dt"]
    torch.save(payload, path)
    env = fm.batched_env(2, formation="paper-1")
    observations, _ = env.reset(seed=1)
    with torch.no_grad():
        correction = network(torch.as_tensor(observations, dtype=torch.float32)).numpy().astype(np.float64)
    law = LimitCycleExpert(env, clip=False, lam1=2.0, lam2=1.5, mu=0.7).act(observations)
    expected = law + correction_gate(observations, LAYOUT, 0.1)[..., None] * correction
    np.testing.assert_allclose(make_policy(path, env).act(observations), expected, rtol=0, atol=1e-12)


def test_a_predictive_residual_without_a_control_period_is_refused(tmp_path):
    path = str(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"^save_mlp_checkpoint: the predictive law needs the control period dt > 0, got None$"):
        save_mlp_checkpoint(path, build_mlp(LAYOUT.size, [4]), LAYOUT.size, [4],
                            residual={"gate_scale": 0.1, "expert_gains": GAINS, "law": "predictive-expert"})
    assert not os.path.exists(path)
    save_mlp_checkpoint(path, build_mlp(LAYOUT.size, [4]), LAYOUT.size, [4],
                        residual={"gate_scale": 0.1, "expert_gains": GAINS, "law": "predictive-expert", "dt": 0.05})
    payload = torch.load(path, weights_only=True)
    payload["config"]["residual"]["dt"] = None
    torch.save(payload, path)
    with pytest.raises(PolicyLoadError, match=r"the predictive law needs the control period dt > 0, got None$"):
        load_torch_policy(path, LAYOUT.size)


@pytest.mark.parametrize("overrides, message", [
    ({"law": "oracle"}, "law must be one of ['expert', 'predictive-expert'], got 'oracle'"),
    ({"law_lam1": 0.0}, "law_lam1 must be a number > 0, got 0.0"),
    ({"law_sigma": float("nan")}, "law_sigma must be a finite number, got nan"),
    ({"residual_gate_scale": None, "law_mu": 2.0}, "law_mu sets the law under a residual policy: give residual_gate_scale too"),
    ({"law_lead": 2.0}, "law_lead 2 sets how far the predictive law predicts: give law predictive-expert, not 'expert'"),
    ({"law_lead": -0.5}, "law_lead must be a number >= 0, got -0.5"),
])
def test_bad_residual_law_fields_are_refused_naming_them(overrides, message):
    with pytest.raises(ConfigError, match=f"^{re.escape(message)}$"):
        tiny_residual(**overrides)


def test_snapshot_selection_writes_the_best_snapshot_and_scores_step_zero_as_the_law(tmp_path):
    config = tiny_residual(timesteps=1200, snapshot_every_agent_steps=400, checkpoint_every_agent_steps=10_000, horizon=150, select_snapshot=True,
                           selection_formations=2, selection_agent_counts=[16], selection_episodes=2)
    out = str(tmp_path / "run")
    path = train_ppo(config, out, show_progress=False)
    report = json.load(open(os.path.join(out, "snapshot_selection.json")))
    names = sorted(os.listdir(os.path.join(out, "snapshots")))
    assert list(report["candidates"]) == names and len(names) >= 3
    # Step 0 is the paper's law exactly, so it scores exactly 1 against it and winds as it does.
    step0 = report["candidates"]["step_0000000000.pt"]
    assert step0["objective"] == 1.0 and step0["wound_fraction"] == report["paper_wound_fraction"]
    assert any(row["objective"] != 1.0 for row in report["candidates"].values())
    best = max(names, key=lambda name: report["candidates"][name]["objective"])
    assert report["selected"] == best
    with open(path, "rb") as written, open(os.path.join(out, "snapshots", best), "rb") as snapshot:
        assert written.read() == snapshot.read()


def test_snapshot_selection_under_a_delay_scores_against_the_paper_law_under_that_delay(tmp_path):
    config = tiny_residual(timesteps=800, snapshot_every_agent_steps=400, checkpoint_every_agent_steps=10_000, horizon=100,
                           select_snapshot=True, selection_formations=2, selection_agent_counts=[16], selection_episodes=2,
                           env_fields=["observation_delay=4"])
    assert all(scenario.env_config(100).observation_delay == 4 for scenario in selection_scenarios(config))
    out = str(tmp_path / "run")
    train_ppo(config, out, show_progress=False)
    report = json.load(open(os.path.join(out, "snapshot_selection.json")))
    # Step 0 is the paper's law; scored against that law under the same delay it is exactly 1.
    assert report["candidates"]["step_0000000000.pt"]["objective"] == 1.0


@pytest.mark.parametrize("overrides, message", [
    ({"select_snapshot": True, "family": None, "task": "paper-1", "large_agent_counts": []},
     "select_snapshot scores snapshots on a family's formations: give family too"),
    ({"select_snapshot": True, "snapshot_every_agent_steps": 0}, "select_snapshot chooses among the snapshots: snapshot_every_agent_steps must be > 0"),
    ({"selection_episodes": 0}, "selection_episodes must be an integer >= 1, got 0"),
])
def test_bad_snapshot_selection_fields_are_refused_naming_them(overrides, message):
    with pytest.raises(ConfigError, match=f"^{re.escape(message)}$"):
        tiny_residual(**overrides)
