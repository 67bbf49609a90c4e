"""The headline score ``log(Z / P) / log(Z / X)`` and the error ratios, on real rollouts.

Every property is checked on ``paper-1-v1`` (static target, N = 6) and ``random-n8-v1``
(figure-eight target, N = 8) with the first 4 starts and 200 steps: long enough for the
expert to beat the zero policy by a factor of 1.8 to 12 on every start, short enough to run
in seconds.
"""

import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from eval.policies import make_policy
from eval.report_files import load_report, write_report
from eval.scores import (
    REPORT_VERSION,
    ReportVersionError,
    build_report,
    evaluate_policy,
    expert_ratios,
    geometric_mean,
    linear_scores,
    log_scores,
)
from eval.suite import get_task

TASK_IDS = ("paper-1-v1", "random-n8-v1")
EPISODES = 4
HORIZON = 200
FACTORS = ("0.3", "0.6", "0.9")
POLICIES = ("expert", "zero", *(f"scaled-expert:{factor}" for factor in FACTORS))


@pytest.fixture(scope="module")
def results():
    """task id → policy name → result, from the same starts."""
    by_task = {}
    for task_id in TASK_IDS:
        task = get_task(task_id)
        by_task[task_id] = {
            name: evaluate_policy(task, name, lambda simulator, name=name: make_policy(name, simulator, seed=0), EPISODES, HORIZON)
            for name in POLICIES
        }
    return by_task


@pytest.fixture(scope="module")
def report(results):
    return build_report(results, POLICIES, seed=0, resamples=200)


def errors(result, key="formation_error"):
    return result.metrics[key]


def with_errors(result, name, **replaced):
    """A copy of ``result`` under another name, with some per-start metrics replaced."""
    return dataclasses.replace(result, policy=name, metrics={**result.metrics, **replaced})


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_expert_scores_exactly_one_and_zero_policy_exactly_zero_on_every_start(results, report, task_id):
    by_policy = results[task_id]
    expert_error, zero_error = errors(by_policy["expert"]), errors(by_policy["zero"])
    assert np.all(zero_error > 1.5 * expert_error)  # the horizon is long enough for the score to be defined
    assert log_scores(expert_error, expert_error, zero_error).tolist() == [1.0] * EPISODES
    assert log_scores(zero_error, expert_error, zero_error).tolist() == [0.0] * EPISODES
    summaries = report["tasks"][task_id]["policies"]
    assert summaries["expert"]["per_episode"]["score"] == [1.0] * EPISODES
    assert summaries["zero"]["per_episode"]["score"] == [0.0] * EPISODES
    assert summaries["expert"]["score"] == 1.0 and summaries["zero"]["score"] == 0.0
    assert summaries["expert"]["error_ratio"] == {"value": 1.0, "ci_low": 1.0, "ci_high": 1.0, "count": EPISODES}
    assert summaries["expert"]["final_error_ratio"]["value"] == 1.0
    assert summaries["expert"]["undefined_scores"] == summaries["zero"]["undefined_scores"] == 0


def test_aggregates_of_expert_and_zero_are_exact(report):
    expert, zero = report["aggregate"]["expert"], report["aggregate"]["zero"]
    for statistic in ("iqm", "mean"):
        assert expert[statistic] == {"value": 1.0, "ci_low": 1.0, "ci_high": 1.0}
        assert zero[statistic] == {"value": 0.0, "ci_low": 0.0, "ci_high": 0.0}
        assert expert["linear_score"][statistic]["value"] == 1.0
        assert zero["linear_score"][statistic]["value"] == 0.0
    assert expert["num_scores"] == zero["num_scores"] == EPISODES * len(TASK_IDS)
    assert expert["error_ratio"]["value"] == expert["final_error_ratio"]["value"] == 1.0
    assert report["version"] == REPORT_VERSION == 2


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_fractions_of_the_expert_gain_score_clearly_below_the_expert(report, task_id):
    summaries = report["tasks"][task_id]["policies"]
    assert summaries["scaled-expert:0.3"]["score"] < 0.8
    assert summaries["scaled-expert:0.6"]["score"] < 0.95
    for factor in ("0.3", "0.6"):
        ratio = summaries[f"scaled-expert:{factor}"]["error_ratio"]
        assert 1.0 < ratio["ci_low"] <= ratio["value"] <= ratio["ci_high"]


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_half_the_expert_error_adds_log_2_over_the_log_range_on_every_start(results, task_id):
    by_policy = dict(results[task_id])
    expert_error, zero_error = errors(by_policy["expert"]), errors(by_policy["zero"])
    by_policy["half-error"] = with_errors(by_policy["expert"], "half-error", formation_error=expert_error / 2)
    expected = 1.0 + math.log(2.0) / np.log(zero_error / expert_error)
    np.testing.assert_allclose(log_scores(expert_error / 2, expert_error, zero_error), expected, rtol=1e-12)
    summary = build_report({task_id: by_policy}, ["half-error"], seed=0, resamples=100)["tasks"][task_id]["policies"]
    np.testing.assert_allclose(summary["half-error"]["per_episode"]["score"], expected, rtol=1e-12)
    assert summary["half-error"]["error_ratio"]["value"] == pytest.approx(0.5, rel=1e-12)
    # Equal steps for equal ratios: each further halving adds the same amount again.
    halvings = np.array([log_scores(expert_error / 2**k, expert_error, zero_error) for k in range(4)])
    np.testing.assert_allclose(np.diff(halvings, axis=0), np.broadcast_to(expected - 1.0, (3, EPISODES)), rtol=1e-9)


def test_score_decreases_strictly_with_the_policy_error(results):
    expert_error, zero_error = errors(results["paper-1-v1"]["expert"]), errors(results["paper-1-v1"]["zero"])
    for start in range(EPISODES):
        policy_errors = np.geomspace(expert_error[start] / 10, zero_error[start] * 10, 50)
        scores = log_scores(policy_errors, expert_error[start], zero_error[start])
        assert np.all(np.diff(scores) < 0)


@pytest.mark.parametrize("task_id", TASK_IDS)
def test_scaled_expert_scores_are_strictly_ordered_by_the_gain(results, report, task_id):
    summaries = report["tasks"][task_id]["policies"]
    names = [f"scaled-expert:{factor}" for factor in FACTORS]
    per_start = np.array([summaries[name]["per_episode"]["score"] for name in names])
    assert np.all(np.diff(per_start, axis=0) > 0)
    assert summaries[names[0]]["score"] < summaries[names[1]]["score"] < summaries[names[2]]["score"] < 1.0
    ratios = [summaries[name]["error_ratio"]["value"] for name in names]
    assert ratios[0] > ratios[1] > ratios[2] > 1.0


def test_aggregate_ordering_and_linear_score_saturation(report):
    names = [f"scaled-expert:{factor}" for factor in FACTORS]
    iqm = [report["aggregate"][name]["iqm"]["value"] for name in names]
    assert iqm[0] < iqm[1] < iqm[2] < 1.0
    # The linear score puts every fraction of the gain closer to the expert than the log score does.
    for name in names:
        assert report["aggregate"][name]["linear_score"]["iqm"]["value"] > report["aggregate"][name]["iqm"]["value"]


def test_undefined_scores_are_counted(results):
    task_id = "paper-1-v1"
    by_policy = dict(results[task_id])
    expert_error, zero_error = errors(by_policy["expert"]), errors(by_policy["zero"])
    # Start 1: the zero policy no better off than the expert (X >= Z); start 2: X > Z.
    doctored_zero = zero_error.copy()
    doctored_zero[1] = expert_error[1]
    doctored_zero[2] = expert_error[2] / 2
    by_policy["zero"] = with_errors(by_policy["zero"], "zero", formation_error=doctored_zero)
    # Start 0: a perfect policy (P = 0) has no finite log score.
    perfect_error = expert_error.copy()
    perfect_error[0] = 0.0
    by_policy["perfect-start-0"] = with_errors(by_policy["expert"], "perfect-start-0", formation_error=perfect_error)
    report = build_report({task_id: by_policy}, ["expert", "zero", "perfect-start-0"], seed=0, resamples=100)
    summaries = report["tasks"][task_id]["policies"]
    assert summaries["expert"]["undefined_scores"] == 2
    assert summaries["perfect-start-0"]["undefined_scores"] == 3
    assert summaries["perfect-start-0"]["per_episode"]["score"][:3] == [None, None, None]
    assert summaries["expert"]["undefined_linear_scores"] == 2
    assert report["aggregate"]["perfect-start-0"]["num_scores"] == EPISODES - 3
    assert report["aggregate"]["perfect-start-0"]["undefined_scores"] == 3
    assert report["aggregate"]["expert"]["num_scores"] == EPISODES - 2
    # A zero error has no ratio either: it is left out of the geometric mean and counted.
    assert summaries["perfect-start-0"]["error_ratio"]["count"] == EPISODES - 1


def test_score_and_ratio_guards_on_known_values():
    scores = log_scores([1.0, 0.0, 1.0, 1.0, -1.0, np.inf], [1.0, 1.0, 2.0, 0.0, 1.0, 1.0], [2.0, 2.0, 2.0, 1.0, 2.0, 2.0])
    assert scores[0] == 1.0 and np.isnan(scores[1:]).all()
    np.testing.assert_allclose(log_scores([0.5], [1.0], [4.0]), [1.5], rtol=1e-15)
    assert np.isnan(linear_scores([1.0], [2.0], [2.0])).all()
    ratios = expert_ratios([1.0, 0.0, 2.0], [2.0, 1.0, 0.0])
    assert ratios[0] == 0.5 and np.isnan(ratios[1:]).all()


def test_geometric_mean_weights_tasks_equally():
    # exp(mean(mean(log 1, log 4), mean(log 2, log 8))) = exp((log 2 + log 4) / 2) = sqrt(8)
    result = geometric_mean({"a": [1.0, 4.0], "b": [2.0, 8.0, np.nan]}, seed=0, resamples=200)
    assert result["value"] == pytest.approx(math.sqrt(8.0), rel=1e-12)
    assert result["ci_low"] <= result["value"] <= result["ci_high"] and result["count"] == 4
    empty = geometric_mean({"a": [np.nan, 0.0]})
    assert math.isnan(empty["value"]) and empty["count"] == 0


def test_report_round_trip_and_a_version_1_report_is_refused_naming_the_file(report, tmp_path):
    write_report(report, str(tmp_path))
    loaded = load_report(str(tmp_path / "scores.json"))
    assert loaded["version"] == 2
    assert loaded["aggregate"]["expert"]["iqm"]["value"] == 1.0
    old = tmp_path / "old" / "scores.json"
    old.parent.mkdir()
    old.write_text(json.dumps({"version": 1, "aggregate": {}, "tasks": {}}))
    with pytest.raises(ReportVersionError, match=r"old/scores\.json: scores\.json version 1, this reader reads version 2"):
        load_report(str(old))
    with pytest.raises(ReportVersionError, match="linear_score"):
        load_report(str(old))
    for content in ({"version": True}, [1, 2], {"tasks": {}}):
        old.write_text(json.dumps(content))
        with pytest.raises(ReportVersionError, match=r"old/scores\.json: not a scores\.json report"):
            load_report(str(old))
    old.write_text("{not json")
    with pytest.raises(ValueError, match=r"old/scores\.json: not a scores\.json report \(invalid JSON"):
        load_report(str(old))


def test_importing_the_plots_leaves_the_program_s_matplotlib_backend():
    program = "import matplotlib; matplotlib.use('svg'); import eval.plots; print(matplotlib.get_backend())"
    environment = {key: value for key, value in os.environ.items() if key != "MPLBACKEND"}
    repository = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    completed = subprocess.run(
        [sys.executable, "-c", program], capture_output=True, text=True, env=environment, cwd=repository, check=True
    )
    assert completed.stdout.strip() == "svg"
