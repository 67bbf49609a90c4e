"""The analytic policy gradient on a correction to the law (``formation-marl train apg``): the
differentiable rollout reproduces the simulator's episodes, iteration 0 is the law exactly, the
gradient is the derivative of the score it reports, an iteration's score is the score of the policy
it writes, unmodelled conditions are refused, and a resumed run ends with the uninterrupted run's
weights."""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile

import numpy as np
import pytest

from baselines.normaliser import ObservationNormaliser
from baselines.residual import load_torch_policy
from formation_marl.prediction import law_action
from train.common.shell import ConfigError, RunFolder
from train.data.collect import FRENET_LAYOUT, closed_loop_outcomes
from train.data.correction import correction_normaliser
from train.data.family import START_ROUNDS
from train.data.scoring import PAPER_GAINS, formation_scores, law_outcome

torch = pytest.importorskip("torch")

import train.apg.trainer as trainer  # noqa: E402
from train.apg.rollout import DifferentiableEpisodes  # noqa: E402
from train.apg.trainer import (  # noqa: E402
    STATE_FILE,
    GradientConfig,
    TorchCorrection,
    _write_policy,
    initial_network,
    iteration_gradient,
    iteration_picks,
    pool_scenarios,
    selection_scenarios,
    train,
)


def tiny(**overrides) -> GradientConfig:
    values = dict(formations=3, large_agent_counts=[], alternating_formations=1, formations_per_iteration=2,
                  episodes=2, horizon=40, iterations=4, hidden_sizes=[8], law_lam1=6.0, law_lam2=10.0,
                  snapshot_every_iterations=2, checkpoint_every_iterations=1, select_snapshot=False,
                  learning_rate=0.01)
    values.update(overrides)
    return GradientConfig(**values).validate()


def moved_correction(config: GradientConfig, scenarios) -> TorchCorrection:
    """A correction network moved off its zero output layer, so every weight has a gradient."""
    network = initial_network(config)
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator, dtype=parameter.dtype))
    return TorchCorrection(network, correction_normaliser(config, scenarios, "apg_normaliser"))


@pytest.mark.parametrize("law, delay, lead", [("expert", 0, 0.5), ("predictive-expert", 0, 0.5),
                                              ("predictive-expert", 2, 0.5), ("predictive-expert", 5, 2.5)])
def test_the_rollout_of_the_law_is_the_simulators_episode(law, delay, lead):
    config = tiny(large_agent_counts=[16], observation_delay=delay)
    for scenario in pool_scenarios(config):
        expected = law_outcome((scenario, config.gains(), law, 120, 3, 0, 5), lead)
        rolled = DifferentiableEpisodes(scenario, 120, 3, 0, 5).rollout(None, config.gains(), law, 0.005, lead)
        np.testing.assert_allclose(rolled.errors.detach().numpy(), expected.errors, rtol=1e-12, atol=0)
        np.testing.assert_array_equal(rolled.winding, expected.winding)


def test_the_rollout_of_a_correction_is_the_simulators_episode_of_the_policy_written():
    config = tiny(horizon=80)
    scenarios = pool_scenarios(config)[:2]
    correction = moved_correction(config, scenarios)
    out_policy = load_written(config, correction)
    for scenario in scenarios:
        rolled = DifferentiableEpisodes(scenario, 80, 2, 0, 3).rollout(correction, config.gains(), config.law,
                                                                       config.residual_gate_scale)
        expected = closed_loop_outcomes(scenario, 80, 2, 0, 3, out_policy.act)
        # The file holds the network in float32.
        np.testing.assert_allclose(rolled.errors.detach().numpy(), expected.errors, rtol=1e-4)


def load_written(config: GradientConfig, correction: TorchCorrection):
    folder = tempfile.mkdtemp()
    path = _write_policy(os.path.join(folder, "policy.pt"), correction.network, _normaliser_of(correction), config,
                         0.05, {"step": 0})
    return load_torch_policy(path, FRENET_LAYOUT.size)


def _normaliser_of(correction: TorchCorrection):
    return ObservationNormaliser(mean=correction.mean.numpy(), divisor=correction.divisor.numpy())


def test_iteration_zero_is_the_law_exactly(tmp_path):
    config = tiny(iterations=1)
    train(config, str(tmp_path / "run"), show_progress=False)
    policy = load_torch_policy(str(tmp_path / "run" / "snapshots" / "step_000000000000.pt"), FRENET_LAYOUT.size)
    seen = np.random.default_rng(0).normal(size=(3, 5, FRENET_LAYOUT.size))
    law = law_action(seen, FRENET_LAYOUT, config.gains(), "predictive-expert", 0.05)
    np.testing.assert_array_equal(policy.act(seen), law)


def test_the_gradient_is_the_derivative_of_the_score_under_the_paper_law():
    # Under the plain law the model is exact, so the gradient is the score's derivative.
    config = tiny(law="expert", horizon=60, min_zero_ratio=1.0)
    scenarios = pool_scenarios(config)[:2]
    correction = moved_correction(config, scenarios)
    parameters = list(correction.network.parameters())
    correction.network.zero_grad()
    iteration_gradient(config, scenarios, correction, 0)
    gradient = torch.nn.utils.parameters_to_vector([parameter.grad for parameter in parameters]).clone()
    weights = torch.nn.utils.parameters_to_vector(parameters).detach().clone()
    direction = torch.randn(weights.shape, generator=torch.Generator().manual_seed(2), dtype=weights.dtype)
    direction /= direction.norm()
    step, scores = 1e-5, []
    for sign in (1.0, -1.0):
        torch.nn.utils.vector_to_parameters(weights + sign * step * direction, parameters)
        scores.append(iteration_gradient(config, scenarios, correction, 0).score)
    derivative = (scores[0] - scores[1]) / (2 * step)
    assert abs(derivative) > 1e-5
    assert float(-(gradient @ direction)) == pytest.approx(derivative, rel=1e-5)


def test_an_iterations_score_is_the_score_of_the_policy_it_rolls_out():
    config = tiny(horizon=100, min_zero_ratio=1.0)
    scenarios = pool_scenarios(config)[:2]
    correction = moved_correction(config, scenarios)
    figures = iteration_gradient(config, scenarios, correction, 7)
    policy = load_written(config, correction)
    arguments = (config.horizon, config.episodes, config.seed, START_ROUNDS["apg"] + 7)
    errors = np.stack([closed_loop_outcomes(s, *arguments, policy.act).errors for s in scenarios])
    law = np.stack([law_outcome((s, config.gains(), config.law, *arguments)).errors for s in scenarios])
    reference = np.stack([law_outcome((s, PAPER_GAINS, "expert", *arguments)).errors for s in scenarios])
    zero = np.stack([law_outcome((s, None, "expert", *arguments)).errors for s in scenarios])
    assert figures.score == pytest.approx(np.nanmean(formation_scores(errors, reference, zero, 1.0)), abs=1e-4)
    assert figures.law_score == pytest.approx(np.nanmean(formation_scores(law, reference, zero, 1.0)), abs=1e-12)
    assert figures.agent_steps == sum(config.episodes * s.formation.num_agents * config.horizon for s in scenarios)


def test_every_iteration_draws_its_large_rings_besides_the_other_formations():
    config = tiny(formations=4, large_agent_counts=[16, 20, 24], large_rings_per_iteration=2,
                  formations_per_iteration=3)
    rings = {4, 5, 6}
    drawn = [iteration_picks(config, np.random.default_rng(seed)) for seed in range(40)]
    assert all(len(picks) == 5 == len(set(picks)) and len(rings & set(picks)) == 2 for picks in drawn)
    assert set().union(*drawn) == set(range(8))


def test_a_formation_below_the_law_weighs_one_plus_the_drop_weight_times_in_the_gradient():
    config = tiny(law="expert", horizon=60, min_zero_ratio=1.0)
    scenarios = pool_scenarios(config)[:1]
    correction = moved_correction(config, scenarios)
    with torch.no_grad():
        for parameter in list(correction.network.parameters())[-2:]:
            parameter.mul_(10.0)
    gradients = []
    for weight in (0.0, 2.0):
        correction.network.zero_grad()
        figures = iteration_gradient(dataclasses.replace(config, formation_drop_weight=weight), scenarios,
                                     correction, 0)
        gradients.append(torch.nn.utils.parameters_to_vector([p.grad for p in correction.network.parameters()]))
    assert figures.score < figures.law_score
    torch.testing.assert_close(gradients[1], 3.0 * gradients[0], rtol=1e-12, atol=0)


def test_a_scenario_under_an_unmodelled_perturbation_is_refused():
    scenario = pool_scenarios(tiny())[0].under({"observation_delay": 2, "observation_noise": 0.01})
    with pytest.raises(ValueError, match=r"the differentiable rollout models the plain training conditions and the "
                                         r"observation delay only; scenario 'small/0' runs under "
                                         r"\['observation_noise'\]"):
        DifferentiableEpisodes(scenario, 10, 1, 0, 0)


def test_a_delayed_run_trains_and_selects_under_its_delay_and_ships_its_lead(tmp_path):
    config = tiny(iterations=1, observation_delay=3, law_lead=2.0, select_snapshot=True, selection_formations=2,
                  selection_agent_counts=[], selection_episodes=1)
    for scenarios in (pool_scenarios(config), selection_scenarios(config)):
        assert all(dict(scenario.conditions) == {"observation_delay": 3} for scenario in scenarios)
    train(config, str(tmp_path / "run"), show_progress=False)
    policy = load_torch_policy(str(tmp_path / "run" / "snapshots" / "step_000000000000.pt"), FRENET_LAYOUT.size)
    seen = np.random.default_rng(0).normal(size=(3, 5, FRENET_LAYOUT.size))
    law = law_action(seen, FRENET_LAYOUT, config.gains(), "predictive-expert", 0.05, 2.0)
    np.testing.assert_array_equal(policy.act(seen), law)
    report = json.loads((tmp_path / "run" / "snapshot_selection.json").read_text())
    assert report["formations"] == ["small/20000", "small/20001"]


def test_a_resumed_run_ends_with_the_uninterrupted_runs_weights(tmp_path):
    whole, split = str(tmp_path / "whole"), str(tmp_path / "split")
    train(tiny(), whole, show_progress=False)
    train(tiny(iterations=2), split, show_progress=False)
    train(tiny(), split, resume=True, show_progress=False)
    first, second = (torch.load(os.path.join(folder, STATE_FILE), weights_only=True) for folder in (whole, split))
    assert first["iteration"] == second["iteration"] == 4
    for name, value in first["network"].items():
        torch.testing.assert_close(second["network"][name], value, rtol=0, atol=0)
    moved = torch.nn.utils.parameters_to_vector(list(first["network"].values())) - first["initial"]
    assert float(moved.norm()) > 0
    assert os.path.isfile(RunFolder(split).file(STATE_FILE))


@pytest.mark.parametrize("overrides, message", [
    (dict(formations_per_iteration=9), "formations_per_iteration must be at most the pool's 4 formations "
                                        "(formations + large_agent_counts + alternating_formations), got 9"),
    (dict(large_agent_counts=[16], large_rings_per_iteration=1, formations_per_iteration=5),
     "formations_per_iteration must be at most the pool's 4 formations (formations + alternating_formations), got 5"),
    (dict(large_agent_counts=[16], large_rings_per_iteration=2),
     "large_rings_per_iteration must be at most the 1 large_agent_counts, got 2"),
    (dict(law_lam1=0.0), "law_lam1 must be a number > 0, got 0.0"),
    (dict(max_gradient_norm=0.0), "max_gradient_norm must be a number > 0, got 0.0"),
    (dict(law="expert", law_lead=2.0), "law_lead is the predictive law's; law 'expert' has none, got law_lead 2.0"),
    (dict(observation_delay=40), "observation_delay must be below horizon 40, got 40"),
])
def test_bad_configs_name_the_field_and_the_value(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace("+", r"\+")):
        tiny(**overrides)


def test_a_step_with_a_non_finite_gradient_leaves_the_weights_as_they_were(tmp_path, monkeypatch, capsys):
    def poisoned(config, scenarios, correction, iteration):
        for parameter in correction.network.parameters():
            parameter.grad = torch.full_like(parameter, float("nan"))
        return trainer.IterationFigures(score=1.0, law_score=1.0, agent_steps=1)

    monkeypatch.setattr(trainer, "iteration_gradient", poisoned)
    train(tiny(iterations=2), str(tmp_path / "run"), show_progress=False)
    saved = torch.load(os.path.join(tmp_path, "run", STATE_FILE), weights_only=True)
    moved = torch.nn.utils.parameters_to_vector(list(saved["network"].values())) - saved["initial"]
    assert float(moved.abs().max()) == 0.0
    assert "apg: iteration 2: the gradient is not finite; no step taken" in capsys.readouterr().out
