"""The lead of evolution-strategies runs over their law along the run: the figure of docs/evolution.md.

    python docs/make_es_figure.py --run runs/es-s0 --run runs/es-s1 --run runs/es-s2 \\
        --out docs/figures/es-correction-lead.png

Per run (a ``formation-marl train es`` folder): ``charts/fitness_over_law`` of ``log.csv`` (the
lead of the current weights over the law on each generation's training starts), as a mean over
windows of 10 generations, and, from ``snapshot_selection.json``, each snapshot's score minus
generation 0's on the held-out training formations; both against agent-steps.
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
    parser.add_argument("--run", action="append", required=True, help="a train es run folder (repeatable)")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args(argv)
    figure, (training, held_out) = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for run in args.run:
        folder = pathlib.Path(run)
        with open(folder / "log.csv", newline="", encoding="utf-8") as stream:
            rows = list(csv.DictReader(stream))
        lead = np.array([float(row["charts/fitness_over_law"] or "nan") for row in rows])
        steps = np.array([float(row["agent_steps"]) for row in rows])
        windows = len(lead) // WINDOW
        training.plot(steps[WINDOW - 1::WINDOW][:windows] / 1e6,
                      np.nanmean(lead[:windows * WINDOW].reshape(windows, WINDOW), axis=1), marker=".", label=folder.name)
        report = json.loads((folder / "snapshot_selection.json").read_text())
        names = sorted(report["candidates"])
        first = report["candidates"][names[0]]["objective"]
        snapshot_steps = [int(name.removeprefix("step_").removesuffix(".pt")) / 1e6 for name in names]
        held_out.plot(snapshot_steps, [report["candidates"][name]["objective"] - first for name in names], marker="o",
                      label=folder.name)
    for axes, title in ((training, f"each generation's training starts (mean of {WINDOW} generations)"),
                        (held_out, "held-out training formations (snapshots)")):
        axes.axhline(0.0, color="grey", linewidth=0.8)
        axes.set_xlabel("agent-steps (millions)")
        axes.set_title(title, fontsize=9)
        axes.grid(alpha=0.3)
    training.set_ylabel("score lead over the law")
    held_out.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
