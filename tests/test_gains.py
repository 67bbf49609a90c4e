"""The gain fit (``formation-marl train gains``): the paper's gains score exactly 1 against
themselves, starts the paper's law does not hold are left out, the chosen gains are the
best candidate's, and the written policy is that law exactly."""

from __future__ import annotations

import json
import math
import os
import re

import numpy as np
import pytest

import formation_marl as fm
from baselines import LimitCycleExpert
from baselines.residual import load_torch_policy
from train.cli import main as cli_main
from train.common.shell import ConfigError
from train.data.collect import FRENET_LAYOUT
from train.data.family import START_ROUNDS
from train.data.scoring import formation_scores, score_learners
from train.gains.trainer import GAINS_FILE, GainsConfig, fit_gains, training_formations


def tiny(**overrides) -> GainsConfig:
    values = dict(formations=2, large_agent_counts=[16], episodes=2, horizon=40, law="expert",
                  lam1_values=[1.0, 2.0], lam2_values=[1.0], mu_values=[1.0])
    values.update(overrides)
    return GainsConfig(**values).validate()


def test_the_papers_gains_score_exactly_one_against_themselves():
    report = fit_gains(tiny(), show_progress=False)
    paper = next(row for row in report["candidates"] if row["gains"]["lam1"] == 1.0)
    scored = [score for score in paper["formation_scores"] if score is not None]
    assert scored and all(score == 1.0 for score in scored)
    assert paper["objective"] == 1.0
    other = next(row for row in report["candidates"] if row["gains"]["lam1"] == 2.0)
    assert other["objective"] != 1.0
    assert report["best_objective"] == max(row["objective"] for row in report["candidates"])
    best = max(report["candidates"], key=lambda row: row["objective"])
    assert report["best"] == best["gains"]
    assert [f["name"] for f in report["formations"]] == [s.name for s in training_formations(tiny())]


def test_only_starts_the_papers_law_holds_are_scored():
    reference = np.array([[1.0, 1.0], [1.0, 1.0]])
    zero = np.array([[4.0, 1.5], [1.2, 1.5]])
    errors = np.array([[0.5, 0.1], [0.1, 0.1]])
    scores = formation_scores(errors, reference, zero, 2.0)
    # Formation 0 keeps its first start only: log(4 / 0.5) / log(4 / 1) = 1.5.
    assert math.isclose(scores[0], 1.5, rel_tol=1e-12)
    assert math.isnan(scores[1])


def test_the_written_policy_is_the_fitted_law_exactly(tmp_path):
    out = str(tmp_path / "fit")
    assert cli_main(["train", "gains", "--formations", "2", "--large-agent-counts", "16", "--episodes", "2",
                     "--horizon", "40", "--lam1-values", "1.5", "--lam2-values", "0.5", "--mu-values", "0.7",
                     "--no-progress", "--out", out]) == 0
    report = json.load(open(os.path.join(out, GAINS_FILE)))
    assert report["best"] == {"lam1": 1.5, "lam2": 0.5, "mu": 0.7, "sigma": -1.0}
    env = fm.batched_env(3, formation="paper-1", target="circle")
    observations, _ = env.reset(seed=2)
    policy = load_torch_policy(os.path.join(out, "policy.pt"), FRENET_LAYOUT.size)
    law = LimitCycleExpert(env, clip=False, predictive=True, lam1=1.5, lam2=0.5, mu=0.7).act(observations)
    np.testing.assert_array_equal(policy.act(observations), law)


@pytest.mark.parametrize("overrides, message", [
    ({"law": "oracle"}, "law must be one of ['expert', 'predictive-expert'], got 'oracle'"),
    ({"lam1_values": []}, "lam1_values must be a non-empty list of numbers > 0, got []"),
    ({"mu_values": [1.0, -0.5]}, "mu_values must be a non-empty list of numbers > 0, got [1.0, -0.5]"),
    ({"min_zero_ratio": 0.5}, "min_zero_ratio must be a number >= 1.0, got 0.5"),
    ({"family": "huge"}, "family must be one of ['general', 'small'], got 'huge'"),
    ({"max_wound_ratio": -1.0}, "max_wound_ratio must be a number >= 0 or null, got -1.0"),
    ({"alternating_formations": -1}, "alternating_formations must be an integer >= 0, got -1"),
])
def test_bad_fields_are_refused_naming_them(overrides, message):
    with pytest.raises(ConfigError, match=f"^{re.escape(message)}$"):
        tiny(**overrides)


def test_alternating_radii_formations_join_the_scored_ones_last():
    plain = training_formations(tiny())
    scenarios = training_formations(tiny(alternating_formations=2))
    assert [s.name for s in scenarios] == [s.name for s in plain] + ["alternating/0", "alternating/1"]


def test_a_floor_on_the_lowest_formation_chooses_among_the_candidates_that_reach_it():
    report = fit_gains(tiny(lam1_values=[1.0, 3.0], lam2_values=[1.0, 3.0], min_formation_score=1.0), show_progress=False)
    qualifying = [row for row in report["candidates"] if row["lowest_formation_score"] >= 1.0]
    # The paper's gains score exactly 1 everywhere under the plain law, so one candidate always qualifies.
    assert any(row["gains"]["lam1"] == 1.0 and row["gains"]["lam2"] == 1.0 for row in qualifying)
    assert report["best_objective"] == max(row["objective"] for row in qualifying)
    with pytest.raises(ConfigError, match=r"^no candidate scores at least min_formation_score 10.0 on every training "
                                          r"formation: lower it or widen the grid$"):
        fit_gains(tiny(min_formation_score=10.0), show_progress=False)


def test_the_fit_does_not_depend_on_the_number_of_workers():
    alone = fit_gains(tiny(), show_progress=False)
    shared = fit_gains(tiny(workers=2), show_progress=False)
    assert alone["candidates"] == shared["candidates"] and alone["best"] == shared["best"]


def winding_fit(**overrides) -> GainsConfig:
    values = dict(formations=4, large_agent_counts=[], episodes=4, horizon=150, law="expert",
                  lam1_values=[1.0, 3.0], lam2_values=[1.0, 3.0], mu_values=[1.0])
    values.update(overrides)
    return GainsConfig(**values).validate()


def test_a_wound_limit_chooses_among_the_candidates_that_wind_less_than_the_papers_law():
    report = fit_gains(winding_fit(), show_progress=False)
    rows = {(row["gains"]["lam1"], row["gains"]["lam2"]): row for row in report["candidates"]}
    # The paper's gains are a candidate: on the same starts they wind exactly as the reference does.
    assert rows[1.0, 1.0]["wound_fraction"] == report["paper_wound_fraction"] > 0
    # Each fraction counts whole starts of the 4 formations × 4 starts.
    assert all((16 * row["wound_fraction"]).is_integer() for row in rows.values())
    limited = fit_gains(winding_fit(max_wound_ratio=0.0), show_progress=False)
    unwound = [row for row in limited["candidates"] if row["wound_fraction"] == 0.0]
    assert unwound and limited["best_objective"] == max(row["objective"] for row in unwound)
    assert limited["best_wound_fraction"] == 0.0


def test_when_no_candidate_meets_the_limits_every_candidates_figures_are_kept(tmp_path, capsys):
    out = str(tmp_path / "fit")
    assert cli_main(["train", "gains", "--formations", "4", "--large-agent-counts", "--episodes", "4", "--horizon", "150",
                     "--law", "expert", "--lam1-values", "1", "--lam2-values", "1", "--mu-values", "1",
                     "--max-wound-ratio", "0.5", "--no-progress", "--out", out]) != 0
    assert capsys.readouterr().err.strip().endswith(
        "error: no candidate ends wound on at most 0.5 times the paper's gains' fraction of training starts (0.188) "
        "while meeting the other limits: raise max_wound_ratio or widen the grid")
    report = json.load(open(os.path.join(out, GAINS_FILE)))
    assert report["best"] is None and len(report["candidates"]) == 1
    assert not os.path.exists(os.path.join(out, "policy.pt"))


def test_a_learner_scores_against_the_papers_law_on_the_fits_starts():
    config = winding_fit()
    env = fm.batched_env(1, formation="paper-1")
    paper = LimitCycleExpert(env)
    stronger = LimitCycleExpert(env, lam1=3.0, lam2=3.0)
    (paper_row, stronger_row), paper_wound = score_learners([paper.act, stronger.act], training_formations(config),
                                                            config.horizon, config.episodes, config.seed,
                                                            START_ROUNDS["gains"])
    report = fit_gains(config, show_progress=False)
    assert paper_row["objective"] == 1.0 and paper_wound == report["paper_wound_fraction"]
    fitted = next(row for row in report["candidates"] if row["gains"]["lam1"] == 3.0 and row["gains"]["lam2"] == 3.0)
    assert stronger_row == {key: value for key, value in fitted.items() if key != "gains"}
