"""The ``formation-marl`` command's success paths, checked by what they write and print:
``paper``, ``tasks``, ``analyze``, ``eval --animate``, ``eval --plot-workers``, no arguments and ``--help``.
Small options throughout (one task, one episode, short horizons)."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from eval.suite import SUITES, TASKS
from formation_marl_cli.main import USAGE, main

COMMANDS = ("eval", "tasks", "paper", "analyze")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_no_arguments_prints_the_usage_and_exits_2(capsys):
    assert main([]) == 2
    captured = capsys.readouterr()
    assert captured.out == USAGE + "\n"
    first_line = captured.out.splitlines()[0]
    assert first_line.startswith("usage: formation-marl {") and first_line.endswith("} [options]")
    listed = first_line[len("usage: formation-marl {") : -len("} [options]")].split(",")
    assert listed[:4] == list(COMMANDS)
    for command in listed:
        assert f"\n  {command} " in captured.out


@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_prints_the_usage_and_exits_0(flag, capsys):
    assert main([flag]) == 0
    assert capsys.readouterr().out == USAGE + "\n"


def test_the_module_entry_point_runs_the_same_dispatcher():
    # `python -m formation_marl_cli` is the `formation-marl` console script's main().
    result = subprocess.run(
        [sys.executable, "-m", "formation_marl_cli", "--help"], capture_output=True, text=True, timeout=120,
        env=dict(os.environ, MPLBACKEND="Agg"),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stdout == USAGE + "\n"


def test_tasks_prints_one_row_per_task_and_the_suites(capsys):
    assert main(["tasks"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| task | family | N | horizon | starts | description |"
    assert lines[1] == "|---|---|---|---|---|---|"
    rows = lines[2 : 2 + len(TASKS)]
    assert len(TASKS) >= 18
    for row, task in zip(rows, TASKS.values()):
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        assert cells == [task.task_id, task.family, str(task.num_agents), str(task.horizon), str(task.episodes), task.description]
    assert rows[0].startswith("| paper-1-v1 | paper | 6 |")
    assert lines[2 + len(TASKS)] == ""
    suites = lines[3 + len(TASKS)]
    assert suites == "suites: " + "; ".join(f"{name} ({len(ids)} tasks)" for name, ids in SUITES.items())
    assert "paper (3 tasks)" in suites and f"all ({len(TASKS)} tasks)" in suites
    assert len(lines) == 4 + len(TASKS)


def test_paper_writes_the_figure_and_the_final_error_table(tmp_path, capsys):
    out = tmp_path / "paper"
    code = main(["paper", "--tasks", "paper-1", "--episodes", "2", "--horizon", "3", "--dt", "0.1", "--out", str(out), "--no-progress"])
    assert code == 0
    assert sorted(os.listdir(out)) == ["final_errors.json", "final_errors.md", "paper-1_dt0.1.png"]
    figure = (out / "paper-1_dt0.1.png").read_bytes()
    assert figure.startswith(PNG_MAGIC) and len(figure) > 10_000
    summaries = json.loads((out / "final_errors.json").read_text())
    assert len(summaries) == 1
    summary = summaries[0]
    assert {key: summary[key] for key in ("task", "dt", "episodes")} == {"task": "paper-1", "dt": 0.1, "episodes": 2}
    assert summary["reached"] + summary["wound"] == 2
    # 3 time units from a random start: far from the formation, so the errors are not small.
    if summary["reached"]:
        for key in ("radial_error", "gap_error", "rate_error", "speed_error", "min_pair_distance"):
            assert math.isfinite(summary[key]) and summary[key] > 0, key
    table = (out / "final_errors.md").read_text()
    lines = table.splitlines()
    assert lines[0].startswith("| task | dt | reached / episodes | max radial error |")
    assert lines[2].startswith(f"| paper-1 | 0.1 | {summary['reached']} / 2 | ")
    assert len(lines) == 3
    printed = capsys.readouterr().out
    assert printed.startswith(table)
    assert f"wrote figures and final_errors.md/json to {out} in " in printed


def test_paper_runs_every_task_and_dt_asked_for(tmp_path, capsys):
    out = tmp_path / "two"
    code = main(["paper", "--tasks", "paper-3", "--episodes", "1", "--horizon", "1", "--dt", "0.1", "0.25",
                 "--out", str(out), "--no-progress"])  # fmt: skip
    assert code == 0
    summaries = json.loads((out / "final_errors.json").read_text())
    assert [(s["task"], s["dt"], s["episodes"]) for s in summaries] == [("paper-3", 0.1, 1), ("paper-3", 0.25, 1)]
    assert {name for name in os.listdir(out) if name.endswith(".png")} == {"paper-3_dt0.1.png", "paper-3_dt0.25.png"}
    capsys.readouterr()


def single_agent_coefficients(radius, omega, mu, sigma):
    """λ³ + 2λ² + [(2Ω-1)² + 1 + μR^(σ+1)] λ + μR^(σ+1) (docs/theory.md, DESIGN.md)."""
    radial = mu * radius ** (sigma + 1)
    return [1.0, 2.0, (2 * omega - 1) ** 2 + 1 + radial, radial]


def test_analyze_prints_the_closed_form_answers_for_paper_1(capsys):
    assert main(["analyze", "--formation", "paper-1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("formation paper-1: N=6, Omega=-0.2\n")
    # L(d) of a regular hexagon: 1 - cos(2πk/6).
    assert "  eigenvalues of L(d): [0.0, 0.5, 0.5, 1.5, 1.5, 2.0]\n" in out
    coefficients = single_agent_coefficients(1.0, -0.2, 1.0, -1.0)
    assert coefficients == pytest.approx([1.0, 2.0, 3.96, 1.0])
    rate = -np.roots(coefficients).real.max()
    assert "  R=1.0000: coefficients [1.0, 2.0, 3.96, 1.0], roots " in out
    # Routh's first column of a monic cubic [1, a, b, c]: 1, a, (a b - c)/a, c.
    assert "Routh first column [1.0, 2.0, 3.46, 1.0] -> stable" in out
    assert f"decay rate {rate:.4f}, time {math.log(100) / rate:.2f}" in out
    # Slowest gap mode: the smallest non-zero L eigenvalue 0.5 with λ1 = λ2 = 1.
    assert f"slowest gap decay rate 0.5000; time to shrink gap errors 100x: {math.log(100) / 0.5:.2f}" in out
    assert out.rstrip().endswith("Verdict: single-agent equilibria all locally stable; full loop locally stable")


def test_analyze_reports_each_radius_with_the_given_gains(capsys):
    assert main(["analyze", "--formation", "paper-2", "--mu", "2", "--sigma", "0", "--factor", "10"]) == 0
    out = capsys.readouterr().out
    assert "gains: lam1=1 lam2=1 mu=2 sigma=0\n" in out
    for radius in (0.6, 1.5):
        coefficients = [round(value, 4) for value in single_agent_coefficients(radius, 1.0, 2.0, 0.0)]
        rate = -np.roots(coefficients).real.max()
        assert f"  R={radius:.4f}: coefficients {coefficients}, roots " in out
        assert f"decay rate {rate:.4f}, time {math.log(10) / rate:.2f}" in out
    assert coefficients == [1.0, 2.0, 5.0, 3.0]


def gif_frame_count(path):
    from PIL import Image

    with Image.open(path) as image:
        assert image.format == "GIF"
        return image.n_frames


EVAL = ["eval", "--task", "paper-1-v1", "--episodes", "1", "--horizon", "12", "--resamples", "10", "--no-progress"]


def test_eval_animate_writes_a_gif_per_requested_policy(tmp_path, capsys):
    out = tmp_path / "animated"
    assert main([*EVAL, "--policy", "expert", "--animate", "--out", str(out)]) == 0
    plots = sorted(os.listdir(out / "plots"))
    gifs = [name for name in plots if name.endswith(".gif")]
    # The zero policy is added to the report as a reference, not requested: no animation.
    assert gifs == ["paper-1-v1_expert_episode0.gif"]
    assert "paper-1-v1_zero_episode0.png" in plots
    # One frame per recorded state (start + 12 steps), at most 60.
    assert gif_frame_count(out / "plots" / gifs[0]) == 13
    report = json.loads((out / "scores.json").read_text())
    assert "plots/paper-1-v1_expert_episode0.gif" in report["plots"]
    assert f"{len(report['plots'])} plot file(s)" in capsys.readouterr().out


def test_eval_without_animate_writes_no_gif(tmp_path, capsys):
    out = tmp_path / "still"
    assert main([*EVAL, "--policy", "expert", "--out", str(out)]) == 0
    plots = os.listdir(out / "plots")
    assert "paper-1-v1_expert_episode0.png" in plots
    assert not [name for name in plots if name.endswith((".gif", ".mp4"))]
    capsys.readouterr()


def plot_bytes(folder):
    return {name: (folder / "plots" / name).read_bytes() for name in os.listdir(folder / "plots")}


def test_plots_drawn_in_worker_processes_are_the_files_drawn_in_this_one(tmp_path, capsys):
    two_tasks = [*EVAL[:2], "paper-1-v1,random-n3-v1", *EVAL[3:], "--animate", "--policy", "expert"]
    reports = {}
    for workers in ("0", "2"):
        assert main([*two_tasks, "--plot-workers", workers, "--out", str(tmp_path / workers)]) == 0
        reports[workers] = json.loads((tmp_path / workers / "scores.json").read_text())
    capsys.readouterr()
    in_process, parallel = plot_bytes(tmp_path / "0"), plot_bytes(tmp_path / "2")
    assert sorted(parallel) == sorted(in_process)
    assert len(in_process) == 2 * (1 + 2 + 1)  # per task: errors, two episodes, one animation (GIF)
    assert [name for name in in_process if parallel[name] != in_process[name]] == []
    # Listed in the same (report) order, whichever worker finished first.
    assert reports["2"]["plots"] == reports["0"]["plots"]
    assert reports["2"]["plots"][:2] == ["plots/paper-1-v1_errors.png", "plots/paper-1-v1_expert_episode0.png"]


@pytest.mark.parametrize("workers", ["0", "2"])
def test_a_plot_that_cannot_be_written_fails_the_run_after_the_scores_naming_the_file(tmp_path, capsys, workers):
    out = tmp_path / "run"
    blocked = out / "plots" / "paper-1-v1_zero_episode0.png"
    blocked.mkdir(parents=True)  # a folder where the zero policy's plot goes
    assert main([*EVAL, "--policy", "expert", "--plot-workers", workers, "--out", str(out)]) == 1
    captured = capsys.readouterr()
    # One line naming the file and the worker's exception, as it would be in this process.
    assert captured.err.startswith(f"formation-marl eval: error: could not draw {blocked}: IsADirectoryError: ")
    assert captured.err.count("\n") == 1
    report = json.loads((out / "scores.json").read_text())
    assert report["plots"] == ["plots/paper-1-v1_errors.png", "plots/paper-1-v1_expert_episode0.png"]
    assert "2 plot file(s)" in captured.out
    assert blocked.is_dir() and (out / "plots" / "paper-1-v1_expert_episode0.png").read_bytes()[:8] == PNG_MAGIC


def test_plot_workers_below_zero_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*EVAL, "--plot-workers", "-1", "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "argument --plot-workers: must be >= 0, got -1" in capsys.readouterr().err
