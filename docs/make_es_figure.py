"""The lead of correction runs over their law along the run: the figures of docs/evolution.md and
docs/gradient.md.

    python docs/make_es_figure.py --run runs/es-s0 --run runs/es-s1 --run runs/es-s2 \\
        --out docs/figures/es-correction-lead.png
    python docs/make_es_figure.py --column charts/score_over_law --unit iteration --run runs/apg-s0 \\
        --run runs/apg-s1 --run runs/apg-s2 --out docs/figures/apg-correction-lead.png

Per run (a ``formation-marl train es`` or ``train apg`` folder): ``--column`` of ``log.csv`` (the
lead of the current weights over the law on each generation's or iteration's training starts), as
a mean over windows of 10 rows, and, when every run has a ``snapshot_selection.json``, a second
panel with each snapshot's score minus the first snapshot's on the held-out training formations;
both against agent-steps.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

WINDOW = 10


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", action="append", required=True, help="a train es or apg run folder (repeatable)")
    parser.add_argument("--column", default="charts/fitness_over_law",
                        help="the log.csv column of the lead over the law (train apg: charts/score_over_law)")
    parser.add_argument("--unit", default="generation", help="what one log.csv row is (train apg: iteration)")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args(argv)
    selected = all((pathlib.Path(run) / "snapshot_selection.json").is_file() for run in args.run)
    if selected:
        figure, (training, held_out) = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    else:
        figure, training = plt.subplots(1, 1, figsize=(5.5, 3.8))
    for run in args.run:
        folder = pathlib.Path(run)
        with open(folder / "log.csv", newline="", encoding="utf-8") as stream:
            rows = list(csv.DictReader(stream))
        lead = np.array([float(row[args.column] or "nan") for row in rows])
        steps = np.array([float(row["agent_steps"]) for row in rows])
        windows = len(lead) // WINDOW
        training.plot(steps[WINDOW - 1::WINDOW][:windows] / 1e6,
                      np.nanmean(lead[:windows * WINDOW].reshape(windows, WINDOW), axis=1), marker=".", label=folder.name)
        if not selected:
            continue
        report = json.loads((folder / "snapshot_selection.json").read_text())
        names = sorted(report["candidates"])
        first = report["candidates"][names[0]]["objective"]
        snapshot_steps = [int(name.removeprefix("step_").removesuffix(".pt")) / 1e6 for name in names]
        held_out.plot(snapshot_steps, [report["candidates"][name]["objective"] - first for name in names], marker="o",
                      label=folder.name)
    panels = [(training, f"each {args.unit}'s training starts (mean of {WINDOW} {args.unit}s)")]
    if selected:
        panels.append((held_out, "held-out training formations (snapshots)"))
    for axes, title in panels:
        axes.axhline(0.0, color="grey", linewidth=0.8)
        axes.set_xlabel("agent-steps (millions)")
        axes.set_title(title, fontsize=9)
        axes.grid(alpha=0.3)
    training.set_ylabel("score lead over the law")
    (held_out if selected else training).legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
