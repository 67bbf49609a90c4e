"""Evolution strategies on a correction to the law (``formation-marl train es``): generation 0 is
the law exactly, the numpy population runs the network the checkpoint holds, a generation's
fitness is the score of the policy it writes, the search direction follows a linear fitness,
copies of a start are the same start, the shipped snapshot is the best one allowed, and a resumed
run ends with the uninterrupted run's weights."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from baselines.residual import load_torch_policy
from formation_marl.prediction import law_action
from train.common.shell import ConfigError, RunFolder
from train.data.collect import FRENET_LAYOUT, closed_loop_outcomes
from train.data.family import START_ROUNDS
from train.data.scoring import PAPER_GAINS, formation_scores, law_outcome
from train.data.selection import write_selected_policy
from train.es.trainer import (
    SELECTION_FILE,
    STATE_FILE,
    CorrectionNetworks,
    EvolutionConfig,
    EvolutionState,
    antithetic_gradient,
    centred_ranks,
    generation_fitness,
    pool_scenarios,
    selection_scenarios,
    train,
)

torch = pytest.importorskip("torch")


def tiny(**overrides) -> EvolutionConfig:
    values = dict(formations=3, large_agent_counts=[], alternating_formations=1, formations_per_generation=2,
                  episodes=2, horizon=40, population=3, generations=4, hidden_sizes=[8], law_lam1=6.0,
                  law_lam2=10.0, snapshot_every_generations=2, checkpoint_every_generations=1,
                  select_snapshot=False)
    values.update(overrides)
    return EvolutionConfig(**values).validate()


def observations(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(count, 5, FRENET_LAYOUT.size))


def test_generation_zero_is_the_law_exactly(tmp_path):
    config = tiny(generations=1)
    train(config, str(tmp_path / "run"), show_progress=False)
    policy = load_torch_policy(str(tmp_path / "run" / "snapshots" / "step_000000000000.pt"), FRENET_LAYOUT.size)
    seen = observations(3)
    law = law_action(seen, FRENET_LAYOUT, config.gains(), "predictive-expert", 0.05)
    np.testing.assert_array_equal(policy.act(seen), law)


def test_the_population_runs_the_network_the_checkpoint_holds():
    networks = CorrectionNetworks(FRENET_LAYOUT.size, [8, 4], "tanh")
    rng = np.random.default_rng(1)
    weights = rng.normal(scale=0.3, size=(2, networks.size))
    inputs = rng.normal(size=(2, 7, FRENET_LAYOUT.size))
    together = networks.forward(weights, inputs)
    for member in range(2):
        module = networks.torch_module(weights[member])
        alone = module(torch.as_tensor(inputs[member], dtype=torch.float32)).detach().numpy()
        np.testing.assert_allclose(together[member], alone, rtol=1e-4, atol=1e-5)


def test_copies_of_the_starts_are_the_same_starts():
    for scenario in pool_scenarios(tiny(large_agent_counts=[16])):
        alone = closed_loop_outcomes(scenario, 30, 2, 0, 5)
        copies = closed_loop_outcomes(scenario, 30, 2, 0, 5, repeats=3)
        np.testing.assert_array_equal(copies.errors, np.tile(alone.errors, 3))
    with pytest.raises(ValueError, match="repeats must be an integer >= 1, got 0"):
        closed_loop_outcomes(scenario, 30, 2, 0, 5, repeats=0)


def test_a_generations_fitness_is_the_score_of_the_policy_it_writes(tmp_path):
    config = tiny(horizon=100, min_zero_ratio=1.0)
    out = str(tmp_path / "run")
    train(config, out, show_progress=False)
    policy = load_torch_policy(os.path.join(out, "policy.pt"), FRENET_LAYOUT.size)
    networks = CorrectionNetworks(FRENET_LAYOUT.size, config.hidden_sizes, config.activation)
    state = EvolutionState.load(RunFolder(out))
    scenarios = pool_scenarios(config)[:2]
    fitness, _ = generation_fitness(config, scenarios, state.weights[None], networks, policy.normaliser, 7)
    round_index = START_ROUNDS["es"] + 7
    arguments = (config.horizon, config.episodes, config.seed, round_index)
    errors = np.stack([closed_loop_outcomes(s, *arguments, policy.act).errors for s in scenarios])
    reference = np.stack([law_outcome((s, PAPER_GAINS, "expert", *arguments)).errors for s in scenarios])
    zero = np.stack([law_outcome((s, None, "expert", *arguments)).errors for s in scenarios])
    expected = np.nanmean(formation_scores(errors, reference, zero, config.min_zero_ratio))
    assert np.isfinite(expected) and fitness[0] == pytest.approx(expected, abs=1e-4)


def test_centred_ranks_keep_the_order_and_ignore_the_scale():
    values = np.array([3.0, -1.0, 10.0, 0.5])
    ranks = centred_ranks(values)
    np.testing.assert_allclose(ranks, [1 / 6, -0.5, 0.5, -1 / 6], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(centred_ranks(np.exp(values) * 100), ranks)


def test_the_search_direction_follows_a_linear_fitness():
    rng = np.random.default_rng(3)
    slope = rng.normal(size=10)
    noise = rng.standard_normal((200, 10))
    direction = antithetic_gradient(noise @ slope, -(noise @ slope), noise, 0.1)
    cosine = direction @ slope / np.linalg.norm(direction) / np.linalg.norm(slope)
    assert cosine > 0.9
    assert not antithetic_gradient(np.full(200, np.nan), np.full(200, np.nan), noise, 0.1).any()


def test_a_resumed_run_ends_with_the_uninterrupted_runs_weights(tmp_path):
    whole, split = str(tmp_path / "whole"), str(tmp_path / "split")
    train(tiny(), whole, show_progress=False)
    train(tiny(generations=2), split, show_progress=False)
    train(tiny(), split, resume=True, show_progress=False)
    first, second = EvolutionState.load(RunFolder(whole)), EvolutionState.load(RunFolder(split))
    assert second.generation == first.generation == 4
    np.testing.assert_array_equal(first.weights, second.weights)
    assert np.linalg.norm(first.weights - first.initial) > 0
    assert os.path.isfile(os.path.join(split, STATE_FILE))


@pytest.mark.parametrize("overrides, message", [
    (dict(formations_per_generation=9), "formations_per_generation must be at most the pool's 4 formations "
                                         "(formations + large_agent_counts + alternating_formations), got 9"),
    (dict(law_lam1=0.0), "law_lam1"),
    (dict(noise_std=0.0), "noise_std must be a number > 0, got 0.0"),
])
def test_bad_configs_name_the_field_and_the_value(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace("+", r"\+")):
        tiny(**overrides)


def test_the_shipped_snapshot_is_the_best_one_that_drops_on_no_formation_more_than_allowed(tmp_path):
    config = tiny(horizon=100, min_zero_ratio=1.0, generations=3, snapshot_every_generations=1, noise_std=0.2,
                  learning_rate=0.05, selection_formations=3, selection_agent_counts=[], selection_episodes=2)
    out = tmp_path / "run"
    train(config, str(out), show_progress=False)
    names = sorted(os.listdir(out / "snapshots"))
    paths = [str(out / "snapshots" / name) for name in names]
    for drop in (0.0, None):
        write_selected_policy(RunFolder(str(out)), names, paths, selection_scenarios(config), config.horizon,
                              config.selection_episodes, config.seed, START_ROUNDS["snapshot_selection"],
                              SELECTION_FILE, max_formation_drop=drop)
        report = json.loads((out / SELECTION_FILE).read_text())
        first = report["candidates"][names[0]]["formation_scores"]
        allowed = [name for name in names
                   if drop is None or all(mine >= theirs - drop
                                          for mine, theirs in zip(report["candidates"][name]["formation_scores"], first)
                                          if mine is not None and theirs is not None)]
        assert report["eligible"] == allowed and names[0] in allowed
        best = max(allowed, key=lambda name: report["candidates"][name]["objective"])
        assert report["selected"] == best
        shipped = torch.load(out / "policy.pt", weights_only=True)["state_dict"]
        chosen = torch.load(out / "snapshots" / best, weights_only=True)["state_dict"]
        assert all(torch.equal(shipped[key], chosen[key]) for key in chosen)
    assert report["eligible"] == names  # no limit: every snapshot may be shipped
