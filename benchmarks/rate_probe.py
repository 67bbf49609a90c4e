"""Where a learned policy loses the expert's precision: regular rings across formation rates.

For each formation rate Ω, a regular ring of ``--agents`` agents and radius ``--radius`` about
a static target starts ``--starts`` times near its ring (the training family's near-ring
starts, spread ``--spread``); the table gives, per Ω, the median over starts of the policy's
time-mean formation error over the expert's on the same start, and how many starts exceed
3× (a wound or broken ring). A first row gives the expert's own median error on those starts
and how many of them it breaks itself (error above 1): where it does, the ratios compare
two failures. These rings are probes, not the evaluation suite's tasks: their starts come
from a stream of their own, keyed by the ring and the rate.

    python benchmarks/rate_probe.py --policy checkpoints/generalist-dagger.pt
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Sequence

import numpy as np

from baselines.residual import load_torch_policy
from formation_marl import FormationSpec, ObservationLayout
from train.data.collect import closed_loop_errors
from train.data.family import TrainingScenario

PROBE_STREAM = 77  # the first entropy word of the probes' start streams (training families use 0-2)
BROKEN_RATIO = 3.0
# A held 200-ring has a time-mean error E of about 0.1; E above 1 is an average gap error above one mean gap.
BROKEN_ERROR = 1.0


def probe(policy_path: str, agents: int, radius: float, rates: Sequence[float], starts: int, spread: float,
          horizon: int) -> List[dict]:
    """One row per rate: ``rate``, ``median_ratio``, ``broken`` (starts above :data:`BROKEN_RATIO`), ``ratios``,
    and the expert's own ``expert_errors`` and ``expert_broken`` (starts whose error exceeds :data:`BROKEN_ERROR`)."""
    policy = load_torch_policy(policy_path, ObservationLayout.for_action_frame("frenet").size)
    rows = []
    for rate in rates:
        scenario = probe_scenario(agents, radius, float(rate), spread)
        expert = closed_loop_errors(scenario, horizon, starts, 0, 0)
        ratios = closed_loop_errors(scenario, horizon, starts, 0, 0, learner=policy.act) / expert
        rows.append({"rate": float(rate), "median_ratio": float(np.median(ratios)),
                     "broken": int((ratios > BROKEN_RATIO).sum()), "ratios": ratios.tolist(),
                     "expert_errors": expert.tolist(), "expert_broken": int((expert > BROKEN_ERROR).sum())})
    return rows


def probe_scenario(agents: int, radius: float, rate: float, spread: float) -> TrainingScenario:
    """The probe ring at ``rate``; its starts depend on the ring and the rate only (not on which
    other rates a run probes), so a rate's figures agree between runs."""
    spec = FormationSpec.regular_polygon(agents, radius=radius, omega=rate)
    rate_word = int(round((rate + 100.0) * 1000.0))
    return TrainingScenario(f"probe-{agents}-{rate:g}", spec, "static", spread, 0.05, (PROBE_STREAM, agents, rate_word))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", action="append", required=True, help="a .pt checkpoint (repeatable)")
    parser.add_argument("--agents", type=int, default=200)
    parser.add_argument("--radius", type=float, default=2.0)
    parser.add_argument("--rates", type=float, nargs="+", default=[-1.0, -0.5, 0.0, 0.25, 0.5, 0.75, 1.0])
    parser.add_argument("--starts", type=int, default=8)
    parser.add_argument("--spread", type=float, default=0.5)
    parser.add_argument("--horizon", type=int, default=300)
    args = parser.parse_args(argv)
    if args.agents < 3 or args.starts < 1 or args.horizon < 1 or not 0 < args.spread < 1 or args.radius <= 0:
        parser.error("need --agents >= 3, --starts >= 1, --horizon >= 1, 0 < --spread < 1 and --radius > 0")
    print(f"regular {args.agents}-ring, R = {args.radius:g}, static target, {args.starts} near-ring starts "
          f"(spread {args.spread:g}); median error ratio to the expert (starts above {BROKEN_RATIO:g}×)")
    print("| policy | " + " | ".join(f"Ω = {rate:+g}" for rate in args.rates) + " |")
    print("|---|" + "---:|" * len(args.rates))
    for number, path in enumerate(args.policy):
        rows = probe(path, args.agents, args.radius, args.rates, args.starts, args.spread, args.horizon)
        if number == 0:
            cells = [f"{np.median(row['expert_errors']):.3f}" + (f" ({row['expert_broken']})" if row["expert_broken"] else "")
                     for row in rows]
            print(f"| the expert: median E (starts with E > {BROKEN_ERROR:g}) | " + " | ".join(cells) + " |")
        cells = [f"{row['median_ratio']:.2f}" + (f" ({row['broken']})" if row["broken"] else "") for row in rows]
        print(f"| {path} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
