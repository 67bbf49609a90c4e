"""The share of an imitation run's minibatch rows that each range of agent counts gets.

Every collected row is drawn in proportion to its sampling weight
(:func:`train.imitation.trainer.sampling_weights`: the gap weight ``gap_weight_power`` times the
formation balance ``formation_balance_power``). This sums the weights of one collection
round's rows by the formation's agent count, for the config's own balance power and any
others given:

    python examples/minibatch_shares.py train/configs/generalist-dagger.json --powers 0 0.5 0.75 1

These are round 0's formations. Rate jitter doubles every row alike, and DAgger's later rounds
collect the first ``round_formations`` of the same formations, so with ``round_formations``
equal to ``formations`` (as in the shipped DAgger configs) the shares hold for every round.
"""

from __future__ import annotations

import argparse
from typing import Dict, List, Optional, Sequence

import numpy as np

from train.common.config import config_from_values, read_config_file
from train.data.collect import FRENET_LAYOUT
from train.imitation.trainer import ImitationConfig, episodes_per_formation, sampling_weights, training_scenarios

AGENT_COUNT_RANGES = {"3": (3, 3), "4-6": (4, 6), "7-12": (7, 12), "13-60": (13, 60), "61+": (61, 10 ** 9)}


def agent_count_shares(config: ImitationConfig, balance_power: float) -> Dict[str, float]:
    """Fraction of the minibatch draws per range of :data:`AGENT_COUNT_RANGES` (they sum to 1)."""
    weights = dict.fromkeys(AGENT_COUNT_RANGES, 0.0)
    for scenario in training_scenarios(config):
        gaps = np.asarray(scenario.formation.d, dtype=np.float64)
        rows = np.zeros((gaps.size, FRENET_LAYOUT.size))
        rows[:, FRENET_LAYOUT["desired_gap_next"]] = gaps[:, None]
        rows[:, FRENET_LAYOUT["desired_gap_prev"]] = np.roll(gaps, 1)[:, None]
        steps = config.horizon * episodes_per_formation(config, scenario)
        name = next(name for name, (low, high) in AGENT_COUNT_RANGES.items() if low <= gaps.size <= high)
        weights[name] += steps * float(sampling_weights(rows, config.gap_weight_power, balance_power).sum())
    total = sum(weights.values())
    return {name: weight / total for name, weight in weights.items()}


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="a train bc|dagger --config JSON file on a family")
    parser.add_argument("--powers", type=float, nargs="*", default=[],
                        help="formation_balance_power values to show beside the config's own")
    args = parser.parse_args(argv)
    config = config_from_values(ImitationConfig, read_config_file(args.config, ImitationConfig))
    powers: List[float] = sorted({config.formation_balance_power, *args.powers})
    print("| formation_balance_power | " + " | ".join(f"N {name}" for name in AGENT_COUNT_RANGES) + " |")
    print("|---" * (len(AGENT_COUNT_RANGES) + 1) + "|")
    for power in powers:
        shares = agent_count_shares(config, power)
        print(f"| {power:g} | " + " | ".join(f"{share:.3f}" for share in shares.values()) + " |")


if __name__ == "__main__":
    main()
