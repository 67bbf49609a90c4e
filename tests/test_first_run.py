"""What a new user of ``formation-marl eval`` sees: distinct policy colours, one run per output
folder, a self-explaining ``scores.md``, a complete ``--help``, labelled plots, intervals that
do not depend on the other policies of the run, and package metadata without warnings."""

import json
import os
import shlex
import sys

import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import numpy as np
import pytest

import eval.plots as plots
from eval.policies import BUILTIN_REGISTRY, builtin_policy_names, make_policy
from eval.report_files import COLUMN_LEGEND
from eval.scores import build_report, evaluate_policy, policy_seed
from eval.suite import get_task
from formation_marl_cli.main import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["--episodes", "1", "--horizon", "12", "--resamples", "10", "--no-progress"]
TWELVE = [
    "expert", "zero", "random", "scaled-expert:0.5", "predictive-expert", "scaled-expert:0.9",
    "runs/bc/policy.pt", "checkpoints/paper-1-ppo.pt", "runs/dagger", "a.pt", "b.pt", "c.pt",
]  # fmt: skip


def run_policies(task, names, episodes, horizon):
    return {
        name: evaluate_policy(task, name, lambda simulator, name=name: make_policy(name, simulator, seed=0), episodes, horizon)
        for name in names
    }


# ---------------------------------------------------------------- colours
def test_twelve_policies_get_twelve_styles_and_the_references_keep_theirs():
    styles = plots.policy_styles(TWELVE)
    assert list(styles) == TWELVE
    assert len(set(styles.values())) == len(TWELVE)
    assert styles["expert"].color == "black"
    assert styles["zero"].color == "tab:orange" and styles["random"].color == "tab:red"
    # Colours alone tell policies apart until the palette and black are used up.
    first = [styles[name].color for name in TWELVE[: len(plots.PALETTE) + 1]]
    assert len({mcolors.to_rgba(color) for color in first}) == len(first)
    assert all(styles[name].linestyle == "-" for name in TWELVE[: len(plots.PALETTE) + 1])
    # The references keep their colours whatever else is in the run, and a learned policy
    # listed first does not take the zero policy's orange.
    learned_first = plots.policy_styles(["a.pt", "b.pt", "expert", "zero"])
    assert learned_first["zero"].color == "tab:orange"
    assert len({style.color for style in learned_first.values()}) == 4


def mean_lines(figure):
    """Policy label → (rgba, linestyle) of its mean curve in an error-curves figure."""
    axes = figure.axes[0]
    return {
        line.get_label().rsplit(" (", 1)[0]: (mcolors.to_rgba(line.get_color()), line.get_linestyle())
        for line in axes.get_lines()
        if line.get_label().endswith("starts)")
    }


def test_a_policy_has_the_same_style_in_every_plot_of_a_run():
    styles = plots.policy_styles(TWELVE)
    rng = np.random.default_rng(0)
    drawn = []
    for order in (TWELVE, TWELVE[::-1], TWELVE[3:8]):
        figure = plots.error_curves_figure({name: rng.uniform(0.1, 1, (5, 3)) for name in order}, 0.05, styles=styles)
        drawn.append(mean_lines(figure))
        plt.close(figure)
    for lines in drawn:
        for name, (color, linestyle) in lines.items():
            assert color == mcolors.to_rgba(styles[name].color)
            assert linestyle == plt.Line2D([], [], linestyle=styles[name].linestyle).get_linestyle()
    assert len(set(drawn[0].values())) == len(TWELVE)
    with pytest.raises(ValueError, match=r"styles has no entry for policies \['new.pt'\]"):
        plots.error_curves_figure({"new.pt": np.ones((3, 2))}, 0.05, styles=styles)


def test_the_cli_passes_one_style_mapping_to_every_error_plot(tmp_path, monkeypatch, capsys):
    seen = []
    original = plots.plot_error_curves

    def recording(step_errors, *args, styles=None, **kwargs):
        seen.append((list(step_errors), dict(styles)))
        return original(step_errors, *args, styles=styles, **kwargs)

    monkeypatch.setattr(plots, "plot_error_curves", recording)
    policies = ["--policy", "scaled-expert:0.5", "--policy", "scaled-expert:0.8", "--policy", "random"]
    # Drawn in this process, where the recording stand-in is seen (a worker process imports its own).
    workers = ["--plot-workers", "0"]
    assert main(["eval", "--task", "paper-1-v1,random-n3-v1", *SMALL, *policies, *workers, "--out", str(tmp_path)]) == 0
    capsys.readouterr()
    assert len(seen) == 2 and seen[0] == seen[1]
    names, styles = seen[0]
    assert names == ["scaled-expert:0.5", "scaled-expert:0.8", "random", "expert", "zero"]
    assert len({style.color for style in styles.values()}) == len(names)


# ---------------------------------------------------------------- one run per folder
def test_a_run_replaces_the_previous_run_s_plots_and_says_where_it_wrote(tmp_path, capsys):
    out = tmp_path / "results"
    assert main(["eval", "--task", "paper-1-v1", *SMALL, "--policy", "scaled-expert:0.5", "--out", str(out)]) == 0
    first = capsys.readouterr().out.strip().splitlines()[-1]
    assert first.startswith(f"wrote scores.json, scores.md and 4 plot file(s) to {out} in ")
    assert "previous" not in first
    assert "paper-1-v1_scaled-expert_0.5_episode0.png" in os.listdir(out / "plots")
    (out / "notes.txt").write_text("the user's own file")

    # Fewer policies: the dropped policy's plot goes, the others are rewritten.
    assert main(["eval", "--task", "paper-1-v1", *SMALL, "--policy", "expert", "--out", str(out)]) == 0
    second = capsys.readouterr().out.strip().splitlines()[-1]
    assert f"3 plot file(s) to {out} in " in second
    assert second.endswith("(replaced the previous run's results; removed 1 of its plot file(s))")
    report = json.loads((out / "scores.json").read_text())
    assert sorted(os.listdir(out / "plots")) == sorted(os.path.basename(path) for path in report["plots"])

    # --no-plots: no plot of an earlier run is left beside a report that lists none.
    assert main(["eval", "--task", "paper-1-v1", *SMALL, "--policy", "expert", "--no-plots", "--out", str(out)]) == 0
    third = capsys.readouterr().out.strip().splitlines()[-1]
    assert f"0 plot file(s) to {out} in " in third and "removed 3 of its plot file(s)" in third
    assert json.loads((out / "scores.json").read_text())["plots"] == []
    assert not (out / "plots").exists()
    assert sorted(os.listdir(out)) == ["notes.txt", "scores.json", "scores.md"]
    assert (out / "notes.txt").read_text() == "the user's own file"


def test_a_subfolder_of_plots_is_left_alone(tmp_path, capsys):
    out = tmp_path / "results"
    (out / "plots" / "mine").mkdir(parents=True)
    (out / "plots" / "mine" / "keep.png").write_bytes(b"x")
    (out / "plots" / "old_errors.png").write_bytes(b"x")
    assert main(["eval", "--task", "paper-1-v1", *SMALL, "--policy", "expert", "--no-plots", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().endswith(f"(removed 1 earlier plot file(s) from {out / 'plots'})")
    assert os.listdir(out / "plots") == ["mine"] and (out / "plots" / "mine" / "keep.png").exists()


# ---------------------------------------------------------------- scores.md
def table_headers(markdown):
    """The header cells of every table in ``markdown``."""
    lines = markdown.splitlines()
    headers = []
    for line, below in zip(lines, lines[1:]):
        if line.startswith("|") and below.startswith("|---"):
            headers += [cell.strip() for cell in line.strip("|").split("|")]
    return headers


def test_scores_md_names_its_command_every_column_the_docs_and_the_wound_equilibrium(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["eval", "--task", "paper-1-v1", *SMALL, "--policy", "scaled-expert:0.5", "--seed", "4", "--out", str(out)]
    assert main(argv) == 0
    capsys.readouterr()
    markdown = (out / "scores.md").read_text()
    assert f"Command: `{shlex.join(['formation-marl', *argv])}` (seed 4, 10 bootstrap resamples)" in markdown
    assert "[docs/evaluation.md](" in markdown
    assert "wound equilibrium (neighbour gaps summing to 4π), a stable wrong equilibrium of the paper's law" in markdown
    assert "In this run the expert converged on 0 of 1 starts, ended wound on 0." in markdown
    headers = table_headers(markdown)
    assert {"converged", "wound", "min distance", "collisions", "effort", "scores", "undefined"} <= set(headers)
    legend = markdown.split("\nColumns:\n", 1)[1]
    for header in headers:
        assert f"**{header}**" in legend, header
    assert {column for columns, _ in COLUMN_LEGEND for column in columns} == set(headers)


def test_scores_md_links_the_docs_page_relative_to_a_folder_in_the_checkout(tmp_path):
    from eval.report_files import _docs_link

    assert _docs_link(os.path.join(ROOT, "results", "eval")) == "../../docs/evaluation.md"
    assert _docs_link(str(tmp_path)) == "docs/evaluation.md"


# ---------------------------------------------------------------- --help and the registry
def test_eval_help_lists_every_built_in_policy(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "400")  # no line breaks inside a hyphenated name
    with pytest.raises(SystemExit) as raised:
        main(["eval", "--help"])
    assert raised.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    names = builtin_policy_names()
    assert {"expert", "predictive-expert", "zero", "random", "scaled-expert:F"} <= set(names)
    for name in names:
        assert name in text


def test_every_registry_entry_builds_a_policy():
    simulator = get_task("paper-1-v1").make_simulator(2, 5)
    observations, _ = simulator.reset(seed=0)
    for policy in BUILTIN_REGISTRY.values():
        name = policy.name if policy.argument is None else f"{policy.name}:0.5"
        actions = np.asarray(make_policy(name, simulator, seed=0).act(observations))
        assert actions.shape == (2, simulator.num_agents, 2), name


# ---------------------------------------------------------------- plot labels
@pytest.fixture(scope="module")
def expert_run():
    task = get_task("paper-2-v1")  # two desired radii
    return task, run_policies(task, ["expert", "zero"], episodes=2, horizon=20)


def test_episode_panels_label_time_in_time_units_and_the_desired_radius_circles(expert_run):
    task, results = expert_run
    figure = plots.episode_figure(results["expert"].trajectory, task.spec, safety_radius=task.safety_radius)
    try:
        plane, radial, gaps, pairs = figure.axes[:4]
        for axes in (radial, gaps, pairs):
            assert axes.get_xlabel() == plots.TIME_LABEL == "time (time units)"
        circles = [patch for patch in plane.patches if isinstance(patch, plt.Circle)]
        assert len(circles) == 2
        legend = plane.get_legend()
        labels = [text.get_text() for text in legend.get_texts()]
        assert "desired radii" in labels
        proxy = legend.legend_handles[labels.index("desired radii")]
        assert proxy.get_linestyle() == circles[0].get_linestyle() == "--"
        assert mcolors.to_rgba(proxy.get_color()) == circles[0].get_edgecolor()
    finally:
        plt.close(figure)


def test_error_curves_label_time_in_time_units(expert_run):
    _, results = expert_run
    figure = plots.error_curves_figure({name: result.step_errors for name, result in results.items()}, 0.05)
    try:
        assert figure.axes[0].get_xlabel() == "time (time units)"
    finally:
        plt.close(figure)


# ---------------------------------------------------------------- intervals
def test_policy_seed_is_stable_and_depends_on_the_seed_and_the_name():
    assert policy_seed(0, "checkpoints/generalist-bc.pt") == policy_seed(0, "checkpoints/generalist-bc.pt")
    seeds = {policy_seed(seed, name, stream) for seed in (0, 1) for name in ("a.pt", "b.pt") for stream in (0, 1)}
    assert len(seeds) == 8


def test_a_policy_gets_the_same_intervals_alone_and_beside_others():
    checkpoint = os.path.join(ROOT, "checkpoints", "generalist-bc.pt")
    learned = [checkpoint] if os.path.isfile(checkpoint) else []
    names = ["expert", "zero", "random", "scaled-expert:0.5", *learned]
    results = {}
    for task_id in ("paper-1-v1", "random-n5-v1"):
        task = get_task(task_id)
        results[task_id] = run_policies(task, names, episodes=6, horizon=150)
    crowded = build_report(results, names, seed=0, resamples=300)
    for name in ["scaled-expert:0.5", *learned]:
        alone = build_report(results, [name, "expert", "zero"], seed=0, resamples=300)
        assert alone["aggregate"][name] == crowded["aggregate"][name]
        for task_id in results:
            summary = dict(alone["tasks"][task_id]["policies"][name])
            other = dict(crowded["tasks"][task_id]["policies"][name])
            assert summary == other
        ratio = alone["aggregate"][name]["final_error_ratio"]
        assert ratio["ci_low"] < ratio["value"] < ratio["ci_high"]


# ---------------------------------------------------------------- packaging
def test_pyproject_license_is_an_spdx_string():
    if sys.version_info >= (3, 11):
        import tomllib
    else:
        import tomli as tomllib
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as stream:
        project = tomllib.load(stream)
    assert project["project"]["license"] == "MIT"
    # The SPDX string form needs setuptools 77 (PEP 639).
    assert "setuptools>=77" in project["build-system"]["requires"]
    assert not [c for c in project["project"].get("classifiers", []) if c.startswith("License ::")]


def test_every_shipped_checkpoint_has_a_card_and_acts_on_a_suite_task_from_this_checkout():
    folder = os.path.join(ROOT, "checkpoints")
    shipped = sorted(name for name in os.listdir(folder) if name != "README.md")
    assert 1 <= len(shipped) <= 8 and all(name.endswith(".pt") for name in shipped)
    with open(os.path.join(folder, "README.md"), encoding="utf-8") as stream:
        cards = [line[len("## `"):-1] for line in stream.read().splitlines() if line.startswith("## `")]
    assert sorted(cards) == shipped
    task = get_task("random-n5-v1")
    for name in shipped:
        simulator = task.make_simulator(2)
        observations, _ = simulator.reset(seed=0)
        actions = make_policy(os.path.join(folder, name), simulator).act(observations)
        assert actions.shape == (2, 5, 2) and np.isfinite(actions).all(), name


def test_the_kept_figures_draw_the_images_of_fresh_ones(expert_run, tmp_path):
    # plot_episode and plot_error_curves reuse one figure each between calls: what one plot
    # drew (two radii, its lines, legends, limits, colour cycle) must not show in the next.
    task, results = expert_run
    open_before = set(plt.get_fignums())  # figures other tests left open in pyplot
    other = get_task("random-n5-v1")
    other_results = run_policies(other, ["zero"], episodes=2, horizon=20)
    for index, (case, result) in enumerate([(task, results["expert"]), (other, other_results["zero"]),
                                            (task, results["zero"])]):  # fmt: skip
        kept = plots.plot_episode(result.trajectory, case.spec, str(tmp_path / f"kept{index}.png"), title=f"case {index}",
                                  safety_radius=case.safety_radius)  # fmt: skip
        fresh = plots._save(plots.episode_figure(result.trajectory, case.spec, title=f"case {index}",
                                                 safety_radius=case.safety_radius), str(tmp_path / f"fresh{index}.png"))  # fmt: skip
        assert open(kept, "rb").read() == open(fresh, "rb").read()
    rng = np.random.default_rng(0)
    wide = {"a.pt": rng.uniform(1e-3, 1e3, (13, 2)), "b.pt": rng.uniform(1.0, 2.0, (13, 2))}
    narrow = {"a.pt": rng.uniform(0.1, 1.0, (601, 3)), "expert": rng.uniform(0.5, 0.6, (601, 3))}
    for index, curves in enumerate([{name: r.step_errors for name, r in results.items()}, wide, narrow,
                                    {"zero": other_results["zero"].step_errors}]):  # fmt: skip
        kept = plots.plot_error_curves(curves, 0.05, str(tmp_path / f"kept_errors{index}.png"), tolerance=0.1)
        fresh = plots._save(plots.error_curves_figure(curves, 0.05, tolerance=0.1), str(tmp_path / f"fresh_errors{index}.png"))
        assert open(kept, "rb").read() == open(fresh, "rb").read()
    assert set(plt.get_fignums()) <= open_before  # the kept figures are not pyplot's
