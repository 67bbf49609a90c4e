"""Baseline policies sharing one protocol: ``act(observations) -> actions``."""

from baselines.policies import LimitCycleExpert, Policy, RandomPolicy, ZeroPolicy

__all__ = ["LimitCycleExpert", "Policy", "RandomPolicy", "ZeroPolicy"]
