"""``formation-marl leaderboard``: the results pages are what the committed score files give, and
the score files are what ``formation-marl eval`` wrote for the zoo and the built-in policies."""

import json
import os
import shutil

import pytest

from eval.leaderboard import (
    README_END,
    README_START,
    SUITES,
    LeaderboardError,
    figure_values,
    load_leaderboard,
    load_optional_references,
    readme_table,
    replace_card_scores,
    replace_readme_table,
    results_page,
)
from eval.policies import FITTED_LAWS, is_builtin
from eval.suite import resolve_tasks
from formation_marl_cli.main import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "docs", "leaderboard")


def read(*parts):
    with open(os.path.join(ROOT, *parts), encoding="utf-8") as stream:
        return stream.read()


@pytest.fixture(scope="module")
def entries():
    return load_leaderboard(DATA)


def test_the_committed_pages_are_what_the_committed_data_gives(entries):
    # Relative paths, as the command's defaults write them from the checkout.
    assert read("docs", "results.md") == results_page(entries, "docs/leaderboard", load_optional_references(DATA))
    readme = read("README.md")
    assert readme == replace_readme_table(readme, readme_table(entries))
    cards = read("checkpoints", "README.md")
    assert cards == replace_card_scores(cards, entries)


def test_the_command_checks_the_committed_pages_and_names_a_stale_one(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert main(["leaderboard", "--check"]) == 0
    stale = tmp_path / "README.md"
    stale.write_text(read("README.md").replace(README_END, "| `expert` | edited |\n" + README_END), encoding="utf-8")
    capsys.readouterr()
    assert main(["leaderboard", "--check", "--readme", str(stale)]) == 1
    assert f"differs from its data: {stale}" in capsys.readouterr().err


def test_the_command_writes_the_pages_and_the_figure(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    readme, cards = tmp_path / "README.md", tmp_path / "cards.md"
    readme.write_text(f"# x\n\n{README_START}\nold\n{README_END}\n", encoding="utf-8")
    cards.write_text("generalist: <!-- score: generalist-dagger -->old<!-- /score -->\n", encoding="utf-8")
    out = ["--results", str(tmp_path / "results.md"), "--readme", str(readme), "--cards", str(cards),
           "--figure", str(tmp_path / "leaderboard.png")]  # fmt: skip
    assert main(["leaderboard", *out]) == 0
    assert (tmp_path / "results.md").read_text(encoding="utf-8") == read("docs", "results.md")
    assert "old" not in readme.read_text(encoding="utf-8") and "old" not in cards.read_text(encoding="utf-8")
    assert (tmp_path / "leaderboard.png").read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    assert main(["leaderboard", "--check", *out]) == 0


def test_each_score_file_is_its_policy_on_the_whole_suite(entries):
    for folder, task, _ in SUITES:
        expected = {item.task_id: item.episodes for item in resolve_tasks([task])}
        for entry in entries:
            report = entry.reports[folder]
            assert report["policies"][0] == entry.policy and {"expert", "zero"} <= set(report["policies"])
            assert {task_id: item["episodes"] for task_id, item in report["tasks"].items()} == expected, entry.files[folder]
            assert report["seed"] == 0 and report["bootstrap_resamples"] == 2000


def test_the_readme_leaderboard_has_one_line_per_policy_ordered_by_the_suite_mean(entries):
    block = read("README.md").split(README_START)[1].split(README_END)[0].strip().splitlines()
    # The front page's table stays short: the references, the laws and the zoo, nothing else.
    assert len(block) == 2 + len(entries) <= 2 + 14
    means = [entry.aggregate("default")["mean"]["value"] for entry in entries]
    assert means == sorted(means, reverse=True)
    # the references sit at their definition: 1 for the expert, 0 for no action
    by_label = {entry.label: entry for entry in entries}
    assert by_label["expert"].aggregate("default")["mean"]["value"] == pytest.approx(1.0)
    assert by_label["zero"].aggregate("default")["mean"]["value"] == pytest.approx(0.0)


def test_the_figure_draws_the_aggregates_of_the_data(entries):
    values = figure_values(entries)
    for folder, _, _ in SUITES:
        for entry in entries:
            summary = entry.aggregate(folder)
            mean = summary["mean"]
            assert values[folder][entry.label] == (mean["value"], mean["ci_low"], mean["ci_high"], summary["iqm"]["value"])


def test_the_leaderboard_lists_the_zoo_and_the_built_in_laws(entries):
    zoo = sorted(name for name in os.listdir(os.path.join(ROOT, "checkpoints")) if name != "README.md")
    assert len(zoo) <= 8
    listed = {entry.policy for entry in entries}
    assert {f"checkpoints/{name}" for name in zoo} <= listed
    assert set(FITTED_LAWS) | {"expert", "zero", "random"} <= listed
    for entry in entries:
        assert is_builtin(entry.policy) or os.path.isfile(os.path.join(ROOT, entry.policy)), entry.policy
        assert (entry.card is None) == is_builtin(entry.policy) or entry.policy in FITTED_LAWS


def test_missing_or_foreign_data_is_refused_naming_the_file(tmp_path):
    data = tmp_path / "data"
    shutil.copytree(DATA, data)
    os.remove(data / "fresh-16" / "zero.json")
    with pytest.raises(LeaderboardError, match=r"^score file not found: .*fresh-16/zero\.json \(from formation-marl eval --policy zero\)$"):
        load_leaderboard(str(data))
    shutil.copy(data / "default" / "expert.json", data / "fresh-16" / "zero.json")
    with pytest.raises(LeaderboardError, match=r"fresh-16/zero\.json: scores 'expert' first, the manifest names 'zero'$"):
        load_leaderboard(str(data))
    manifest = json.loads((data / "policies.json").read_text(encoding="utf-8"))
    manifest["policies"][0]["colour"] = "red"
    (data / "policies.json").write_text(json.dumps(manifest), encoding="utf-8")
    with pytest.raises(LeaderboardError, match=r"policies\.json: policies\[0\] must have exactly the keys"):
        load_leaderboard(str(data))


def test_a_readme_without_the_markers_is_refused():
    with pytest.raises(LeaderboardError, match="README.md: needs the lines"):
        replace_readme_table("# no markers\n", "| table |")
