"""The MARL references of the results page: what their committed score files give, with the
commands and files they name."""

import dataclasses
import json
import os
import re
import shutil

import numpy as np
import pytest

from eval.leaderboard import load_leaderboard, load_optional_references, results_page
from eval.references import ReferenceDataError, load_references, references_section
from eval.scores import interquartile_mean
from eval.suite import resolve_tasks

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "docs", "leaderboard")


@pytest.fixture(scope="module")
def references():
    return load_references(DATA)


def test_the_results_page_holds_every_reference(references):
    with open(os.path.join(ROOT, "docs", "results.md"), encoding="utf-8") as stream:
        page = stream.read()
    assert page == results_page(load_leaderboard(DATA), "docs/leaderboard", references)
    assert "\n".join(references_section(references, "leaderboard")) in page
    for reference in references:
        assert f"[`{reference.label}`]" in page and reference.train in page


def test_each_reference_is_scored_from_seed_0_on_the_held_out_starts_of_its_tasks(references):
    for reference in references:
        report = reference.report
        assert report["seed"] == 0 and report["bootstrap_resamples"] == 2000
        assert {"expert", "zero"} <= set(report["policies"])
        # Each run is a --policy of the scoring command, and every task is a suite task with its own starts.
        assert all(policy in report["command"] for policy in reference.runs.values())
        suite = {item.task_id: item.episodes for item in resolve_tasks(list(report["tasks"]))}
        assert {task_id: task["episodes"] for task_id, task in report["tasks"].items()} == suite


def test_each_reference_names_committed_configs_and_curves_and_reaches_its_budget(references):
    for reference in references:
        configs = re.findall(r"--config (\S+)", reference.train)
        assert configs, reference.train
        for path in configs + [os.path.join("docs", curve) for curve in reference.curves]:
            assert os.path.isfile(os.path.join(ROOT, path)), path
        # A reference of the results page is at a budget a MARL paper cites.
        assert reference.agent_steps >= 20_000_000 and len(reference.runs) >= 3


def test_pooling_copies_of_one_run_gives_that_runs_iqm(references):
    reference = references[0]
    first = reference.runs[min(reference.runs)]
    copies = dataclasses.replace(reference, runs={0: first, 1: first, 2: first})
    pooled = copies.pooled()["iqm"]
    scores = np.concatenate([task["policies"][first]["per_episode"]["score"] for task in reference.report["tasks"].values()])
    assert pooled["value"] == pytest.approx(float(interquartile_mean(np.asarray(scores, dtype=float))))
    assert pooled["value"] == pytest.approx(reference.report["aggregate"][first]["iqm"]["value"])
    assert pooled["ci_low"] <= pooled["value"] <= pooled["ci_high"]


def test_a_leaderboard_without_references_has_no_reference_section(tmp_path):
    data = tmp_path / "data"
    shutil.copytree(DATA, data)
    os.remove(data / "references.json")
    assert load_optional_references(str(data)) == []
    assert "MARL references" not in results_page(load_leaderboard(str(data)), str(data), [])


def test_bad_reference_data_is_refused_naming_the_file_and_the_field(tmp_path):
    data = tmp_path / "data"
    shutil.copytree(DATA, data)
    manifest_path = data / "references.json"
    manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    first = manifest["references"][0]

    def refused(edit, pattern):
        edited = json.loads(json.dumps(manifest))
        edit(edited["references"][0])
        manifest_path.write_text(json.dumps(edited), encoding="utf-8")
        with pytest.raises(ReferenceDataError, match=pattern):
            load_references(str(data))

    refused(lambda item: item.update(colour="red"), r"references\.json: references\[0\] must have exactly the keys")
    refused(lambda item: item.update(runs={"0": "a"}), r"references\[0\]\.runs must map two or more training seeds")
    refused(lambda item: item.update(agent_steps="20M"), r"references\[0\]\.agent_steps must be a positive integer, got '20M'$")
    refused(lambda item: item.update(scores="references/missing.json"),
            rf"^score file not found: .*references/missing\.json \(named by .*references\.json for {first['label']}\)$")
    refused(lambda item: item["runs"].update({"9": "runs/never-trained"}),
            r"does not score \['runs/never-trained'\] \(the runs of ")
