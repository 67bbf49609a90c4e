"""The report files of ``formation-marl eval``: ``scores.json``, and ``scores.md`` (the tables,
the command that made them and a legend of their columns), written atomically; and their reader."""

from __future__ import annotations

import json
import math
import os
import shlex
from typing import Any, Dict, List, Mapping, Optional, Sequence, Type

import numpy as np

from eval.scores import REPORT_VERSION, ReportVersionError
from formation_marl.io import atomic_write_text
from formation_marl.validation import is_integer

__all__ = ["write_report", "load_report", "load_score_file", "read_manifest", "markdown_report", "aggregate_table", "format_interval",
           "format_number", "COLUMN_LEGEND", "DOCS_PAGE"]


def format_interval(entry: Mapping[str, Optional[float]], digits: int = 3) -> str:
    """``value [ci_low, ci_high]`` of an interval entry of ``scores.json``, or ``n/a``."""
    if entry["value"] is None or not math.isfinite(entry["value"]):
        return "n/a"
    return f"{entry['value']:.{digits}f} [{entry['ci_low']:.{digits}f}, {entry['ci_high']:.{digits}f}]"


def format_number(value: Optional[float], digits: int = 3) -> str:
    """``value`` with ``digits`` decimals, or ``n/a`` for ``None`` and non-finite numbers."""
    return "n/a" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


DOCS_PAGE = "docs/evaluation.md"
# Written under the tables of scores.md, so that the file explains itself: the column
# headers of both tables, each group with its meaning.
COLUMN_LEGEND = (
    (("task", "N"), "the task id and its number of agents"),
    (("policy",), "a built-in policy name or the checkpoint path given to `--policy`"),
    (("formation error",), "mean over starts of the episode's time-mean formation error E (dimensionless, "
     "0 = the desired formation)"),
    (("score",), "the task's mean per-start score"),
    (("IQM score [95% CI]",), "interquartile mean (middle 50%) of the per-start scores over all tasks x starts, "
     "with its 95% stratified bootstrap interval"),
    (("mean score [95% CI]",), "mean over tasks of each task's mean score (every task weighted equally)"),
    (("error ratio", "error ratio to expert [95% CI]"), "geometric mean over starts of E / E_expert, E the "
     "episode's time-mean formation error; 1 = the expert, lower is better"),
    (("final-error ratio", "final-error ratio to expert [95% CI]"), "the same for the final error (mean E over "
     "the last tenth of the steps): the steady-state precision"),
    (("converged",), "fraction of starts whose E stays below the task's tolerance from some step on (aggregate: "
     "mean over tasks)"),
    (("linear score", "IQM linear score"), "(E_zero - E) / (E_zero - E_expert) per start (task mean, or IQM over "
     "all starts); near 1 for every policy that converges at all, kept for comparison only"),
    (("scores",), "starts with a defined score"),
    (("undefined",), "starts without a score: the zero policy is not worse than the expert there, or an error "
     "is not a positive finite number"),
    (("wound",), "fraction of starts whose final neighbour gaps do not sum to 2π (winding number other than 1; "
     "4π: one agent overtook its neighbour)"),
    (("min distance",), "smallest distance between two agents over all steps and starts"),
    (("collisions",), "fraction of starts whose minimum distance fell below the task's safety radius"),
    (("effort",), "mean over starts, steps and agents of |u_i|², the squared applied (clipped) acceleration"),
)  # fmt: skip


def aggregate_table(report: Mapping[str, Any]) -> str:
    """The aggregate table of ``scores.md`` (one row per policy), as Markdown lines."""
    lines = [
        "| policy | IQM score [95% CI] | mean score [95% CI] | error ratio to expert [95% CI] | "
        "final-error ratio to expert [95% CI] | converged | IQM linear score | scores | undefined |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, entry in report["aggregate"].items():
        lines.append(
            f"| {name} | {format_interval(entry['iqm'])} | {format_interval(entry['mean'])} | "
            f"{format_interval(entry['error_ratio'], 2)} | {format_interval(entry['final_error_ratio'], 2)} | "
            f"{format_number(entry['converged_fraction'], 2)} | {format_number(entry['linear_score']['iqm']['value'])} | "
            f"{entry['num_scores']} | {entry['undefined_scores']} |"
        )
    return "\n".join(lines)


def _expert_starts(report: Mapping[str, Any]) -> str:
    """How many starts the expert converged on and ended wound on, over all tasks."""
    starts = converged = wound = 0
    for task in report["tasks"].values():
        expert = task["policies"].get("expert")
        if expert is None:
            continue
        starts += task["episodes"]
        converged += round(expert["converged_fraction"] * task["episodes"])
        wound += round(expert["wound_fraction"] * task["episodes"])
    return f"converged on {converged} of {starts} starts, ended wound on {wound}"


def markdown_report(report: Mapping[str, Any], docs_link: str = DOCS_PAGE) -> str:
    """The ``scores.md`` text: how it was made, the aggregates, one row per task and policy, and a column legend.

    Args:
        report: a :func:`build_report` document; its ``command`` (a list of arguments), when
            present, is written as a shell command line.
        docs_link: the link target for docs/evaluation.md.
    """
    command = report.get("command")
    made_by = f"`{shlex.join(str(part) for part in command)}`" if command else "not recorded"
    lines = [
        "# formation-marl evaluation",
        "",
        f"Command: {made_by} (seed {report.get('seed')}, {report.get('bootstrap_resamples')} bootstrap resamples). "
        f"Definitions and method: [{DOCS_PAGE}]({docs_link}).",
        "",
        "Score log(E_zero / E) / log(E_zero / E_expert) per start: 0 = zero-action policy, 1 = limit-cycle "
        "expert, equal steps for equal error ratios; IQM and mean over tasks x starts with 95% stratified "
        "bootstrap CIs. Error ratios: geometric mean over starts of E / E_expert (time-mean and final "
        "formation error). Linear score: (E_zero - E) / (E_zero - E_expert).",
        "",
        aggregate_table(report),
        "",
        "The expert itself does not converge from every start: from some, an agent overtakes its neighbour and "
        "the ring settles in the wound equilibrium (neighbour gaps summing to 4π), a stable wrong equilibrium of "
        f"the paper's law that keeps E ≈ 1. In this run the expert {_expert_starts(report)}.",
        "",
        "| task | N | policy | formation error | error ratio | final-error ratio | score | linear score | "
        "converged | wound | min distance | collisions | effort |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task_id, task in report["tasks"].items():
        for name, summary in task["policies"].items():
            lines.append(
                f"| {task_id} | {task['num_agents']} | {name} | {summary['formation_error']:.4f} | "
                f"{format_number(summary['error_ratio']['value'], 2)} | "
                f"{format_number(summary['final_error_ratio']['value'], 2)} | "
                f"{format_number(summary['score'])} | {format_number(summary['linear_score'])} | "
                f"{summary['converged_fraction']:.2f} | {summary['wound_fraction']:.2f} | "
                f"{summary['min_distance']:.3f} | {summary['collision_fraction']:.2f} | {summary['control_effort']:.3g} |"
            )
    lines += ["", "Columns:", ""]
    lines += [f"- {', '.join(f'**{column}**' for column in columns)}: {meaning}." for columns, meaning in COLUMN_LEGEND]
    return "\n".join(lines) + "\n"


def _docs_link(out_dir: str) -> str:
    """The link to docs/evaluation.md from ``scores.md`` in ``out_dir``.

    Relative to ``out_dir`` when that folder lies inside this checkout (``results/eval``), so
    the link opens; otherwise the page's path in the repository.
    """
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    page = os.path.join(root, DOCS_PAGE)
    folder = os.path.abspath(out_dir)
    if not os.path.isfile(page) or os.path.commonpath([root, folder]) != root:
        return DOCS_PAGE
    return os.path.relpath(page, folder).replace(os.sep, "/")


def _json_safe(value: Any) -> Any:
    """Plain JSON values: numpy scalars to Python, non-finite floats to ``None``."""
    if isinstance(value, Mapping):
        return {str(key): _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def write_report(report: Mapping[str, Any], out_dir: str) -> Dict[str, str]:
    """Write ``scores.json`` and ``scores.md`` into ``out_dir`` atomically; returns their paths.

    Both texts are rendered before either file is replaced, so a report that cannot be
    serialised or rendered leaves the previous pair untouched.
    """
    json_path = os.path.join(out_dir, "scores.json")
    markdown_path = os.path.join(out_dir, "scores.md")
    report = _json_safe(report)
    json_text = json.dumps(report, indent=2, allow_nan=False) + "\n"
    markdown_text = markdown_report(report, docs_link=_docs_link(out_dir))
    atomic_write_text(json_path, json_text)
    atomic_write_text(markdown_path, markdown_text)
    return {"json": json_path, "markdown": markdown_path}


def load_report(path: str) -> Dict[str, Any]:
    """Read a ``scores.json`` written by :func:`write_report`.

    Raises:
        ReportVersionError: the file is not a version-:data:`REPORT_VERSION` report; the
            message names the file and its version. A version-1 report's headline is the
            linear score: its ``normalized_score`` values and its aggregate ``iqm`` / ``mean``
            are this version's ``linear_score`` (docs/evaluation.md); rerun
            ``formation-marl eval`` for the log-scale score and the error ratios.
        ValueError: the file is not JSON.
    """
    with open(path, encoding="utf-8") as stream:
        try:
            report = json.load(stream)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: not a scores.json report (invalid JSON: {error})") from None
    version = report.get("version") if isinstance(report, dict) else None
    if not is_integer(version):
        raise ReportVersionError(f"{path}: not a scores.json report (no integer 'version', got {version!r})")
    if version != REPORT_VERSION:
        hint = (
            "its headline is the linear score (E_zero - E) / (E_zero - E_expert), this version's "
            "'linear_score'; rerun `formation-marl eval` for the log-scale score"
            if version == 1
            else "written by another release of formation-marl"
        )
        raise ReportVersionError(
            f"{path}: scores.json version {version}, this reader reads version {REPORT_VERSION} ({hint})"
        )
    return report


def read_manifest(path: str, list_key: str, keys: Sequence[str], error: Type[Exception], kind: str,
                  item_name: str) -> List[Dict[str, Any]]:
    """The items of a results manifest: ``{list_key: [...]}``, each item a dict with exactly ``keys``.

    ``kind`` names the manifest and ``item_name`` one item in the messages (``leaderboard`` and
    ``policy``, say). Items must carry distinct ``label`` values.

    Raises:
        error: a missing file, invalid JSON, an empty list, an item with other keys, or a repeated
            label; the message names the file and the field.
    """
    try:
        with open(path, encoding="utf-8") as stream:
            manifest = json.load(stream)
    except FileNotFoundError:
        raise error(f"{kind} manifest not found: {path}") from None
    except json.JSONDecodeError as decode_error:
        raise error(f"{path}: not JSON ({decode_error})") from None
    items = manifest.get(list_key) if isinstance(manifest, dict) else None
    if not isinstance(items, list) or not items:
        raise error(f"{path}: expected {{\"{list_key}\": [...]}} with at least one {item_name}")
    for index, item in enumerate(items):
        if not isinstance(item, dict) or set(item) != set(keys):
            found = sorted(item) if isinstance(item, dict) else item
            raise error(f"{path}: {list_key}[{index}] must have exactly the keys {list(keys)}, got {found!r}")
    labels = [item["label"] for item in items]
    if len(set(labels)) != len(labels):
        raise error(f"{path}: labels must be distinct, got {labels}")
    return items


def load_score_file(path: str, error: Type[Exception], named_by: str) -> Dict[str, Any]:
    """:func:`load_report` for a score file that a manifest names; ``named_by`` says where, in the message.

    Raises:
        error: the file is missing (``score file not found: PATH (NAMED_BY)``), not JSON, or not a
            report of this version (:func:`load_report`'s message).
    """
    if not os.path.isfile(path):
        raise error(f"score file not found: {path} ({named_by})")
    try:
        return load_report(path)
    except (ReportVersionError, ValueError) as load_error:
        raise error(str(load_error)) from None
