"""The gap-scaled policy network: its layout part scales with the desired gaps, it can
represent the paper's law on rings of any size, its checkpoint round-trips through eval's
loader, and a BC run trains it."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import formation_marl as fm  # noqa: E402
from baselines.checkpoints import GAP_SCALED_FORMAT, PolicyLoadError, read_mlp_checkpoint, save_mlp_checkpoint  # noqa: E402
from baselines.gap_scaled import GapScaledNetwork  # noqa: E402
from baselines.networks import build_network  # noqa: E402
from baselines.normaliser import ObservationNormaliser  # noqa: E402
from baselines.residual import load_torch_policy  # noqa: E402
from eval.policies import make_policy  # noqa: E402
from formation_marl import ObservationLayout  # noqa: E402
from formation_marl.controller import ExpertGains, expert_action, expert_own_part  # noqa: E402
from train.imitation.trainer import ImitationConfig, train  # noqa: E402

LAYOUT = ObservationLayout.for_action_frame("frenet")


def ring_observations(num_agents: int, seed: int = 0) -> np.ndarray:
    env = fm.batched_env(4, formation=fm.FormationSpec.regular_polygon(num_agents, radius=1.5, omega=0.4))
    observations, _ = env.reset(seed=seed)
    return observations.reshape(-1, LAYOUT.size)


def network(seed: int = 0, hidden=(16,)):
    torch.manual_seed(seed)
    rows = ring_observations(6)
    normaliser = ObservationNormaliser.fit(rows, 1.0)
    return GapScaledNetwork(LAYOUT.size, list(hidden), "tanh", normaliser.mean, normaliser.divisor), normaliser


def test_the_layout_part_scales_with_the_desired_gaps_and_the_own_part_ignores_neighbours():
    model, normaliser = network()
    rows = ring_observations(6)
    scaled = rows.copy()
    for name in ("desired_gap_next", "desired_gap_prev", "gap_next", "gap_prev", "gap_rate_next", "gap_rate_prev"):
        scaled[:, LAYOUT[name]] = 0.1 * rows[:, LAYOUT[name]]
    # Neighbour offsets and velocities never reach the network.
    for name in ("next_position", "next_velocity", "prev_position", "prev_velocity"):
        scaled[:, LAYOUT[name]] = rows[:, LAYOUT[name]] + 3.0
    with torch.no_grad():
        to_rows = lambda values: torch.as_tensor(normaliser.apply(values).astype(np.float32))  # noqa: E731
        original, changed = model(to_rows(rows)).numpy(), model(to_rows(scaled)).numpy()
        own = model.own(to_rows(rows)[:, model.own_columns]).numpy()
    np.testing.assert_allclose(changed - own, 0.1 * (original - own), rtol=1e-4, atol=1e-6)


def test_a_gap_scaled_checkpoint_round_trips_through_evals_loader(tmp_path):
    model, normaliser = network(seed=3)
    path = str(tmp_path / "gap.pt")
    save_mlp_checkpoint(path, model, LAYOUT.size, [16], "tanh", obs_mean=normaliser.mean, obs_std=normaliser.divisor,
                        architecture="gap-scaled")
    assert read_mlp_checkpoint(path)["format"] == GAP_SCALED_FORMAT
    rows = ring_observations(9)
    with torch.no_grad():
        expected = model(torch.as_tensor(normaliser.apply(rows).astype(np.float32))).numpy()
    np.testing.assert_allclose(load_torch_policy(path, LAYOUT.size).act(rows), expected, rtol=0, atol=1e-6)
    env = fm.batched_env(2, formation="paper-2")
    observations, _ = env.reset(seed=1)
    actions = make_policy(path, env).act(observations)
    assert actions.shape == (2, 6, 2) and np.all(np.isfinite(actions))


def test_a_gap_scaled_network_without_a_normaliser_is_refused():
    with pytest.raises(PolicyLoadError, match="a gap-scaled network needs the observation normaliser"):
        build_network(LAYOUT.size, [8], "tanh", "gap-scaled")
    with pytest.raises(PolicyLoadError, match=r"architecture must be one of \['mlp', 'gap-scaled'\], got 'cnn'"):
        build_network(LAYOUT.size, [8], "tanh", "cnn")


def test_bc_trains_a_gap_scaled_policy_that_eval_loads(tmp_path):
    config = ImitationConfig(task="paper-1", episodes=2, horizon=10, hidden_sizes=[16], batch_size=64, steps=30,
                         checkpoint_every_minibatches=10, log_every_minibatches=10, architecture="gap-scaled").validate()
    path = train(config, str(tmp_path), show_progress=False)
    assert read_mlp_checkpoint(path)["format"] == GAP_SCALED_FORMAT
    policy = load_torch_policy(path, LAYOUT.size)
    assert isinstance(policy.network, GapScaledNetwork)
    assert np.all(np.isfinite(policy.act(ring_observations(5))))


def test_the_law_is_its_own_part_plus_the_gap_scaled_layout_term():
    # expert - expert_own_part = (0, ρ s (λ1 (e_next - e_prev) + λ2 (r_next - r_prev))), the
    # shape GapScaledNetwork gives its layout part: s = d d' / (d + d'), e = (α̂ - d) / d, r = rate / d.
    gains = ExpertGains(lam1=0.7, lam2=1.3, mu=1.1, sigma=-1.0)
    rows = np.concatenate([ring_observations(5, seed=2), ring_observations(40, seed=3)])
    get = lambda name: rows[:, LAYOUT[name]][:, 0]  # noqa: E731
    d_next, d_prev = get("desired_gap_next"), get("desired_gap_prev")
    relative = gains.lam1 * ((get("gap_next") - d_next) / d_next - (get("gap_prev") - d_prev) / d_prev)
    relative += gains.lam2 * (get("gap_rate_next") / d_next - get("gap_rate_prev") / d_prev)
    layout_part = get("target_distance") * d_next * d_prev / (d_next + d_prev) * relative
    difference = expert_action(rows, LAYOUT, gains) - expert_own_part(rows, LAYOUT, gains)
    np.testing.assert_allclose(difference[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(difference[:, 1], layout_part, rtol=1e-10, atol=1e-12)
    # The own part ignores the neighbours.
    moved = rows.copy()
    for name in ("gap_next", "gap_prev", "gap_rate_next", "gap_rate_prev", "next_position", "prev_velocity"):
        moved[:, LAYOUT[name]] += 0.3
    np.testing.assert_array_equal(expert_own_part(moved, LAYOUT, gains), expert_own_part(rows, LAYOUT, gains))
