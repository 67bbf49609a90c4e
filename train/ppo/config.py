"""The configuration of ``formation-marl train ppo`` (:mod:`train.ppo.trainer`): one dataclass, every field a flag."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from baselines.checkpoints import PolicyLoadError, read_mlp_checkpoint
from baselines.normaliser import OBS_STD_FLOOR
from formation_marl.controller import ExpertGains
from formation_marl.prediction import EXPERT_LAWS
from formation_marl.validation import is_real_number
from train.common.shell import (
    ConfigError,
    check_env_fields,
    check_integers,
    check_network,
    check_numbers,
    check_ring_sizes,
    law_gains,
    parse_env_fields,
)
from train.data.family import FAMILIES, resolve_task_name

__all__ = ["PPOConfig", "env_overrides", "residual_gains", "RESIDUAL_LAW_FIELDS"]


@dataclass
class PPOConfig:
    """One PPO run. Every field can be set in a ``--config`` JSON file or by its flag."""

    task: Optional[str] = None
    """A paper task to train on (``paper-1``, ``paper-2``, ``paper-3`` or the ``-v0`` id); or use ``family``."""
    family: Optional[str] = None
    """A training family of :mod:`train.data.family` (``small``: N from 3 to 12) to train on."""
    timesteps: int = 4_000_000
    """Agent-steps of training (SB3's ``num_timesteps``: one per agent row per control step)."""
    seed: int = 0
    """Seeds the network, the action noise, the minibatches, the starts and the family draws."""
    init: Optional[str] = None
    """A BC ``.pt`` checkpoint whose network becomes the policy's mean (warm start); None: from scratch."""
    num_envs: int = 32
    """Formations simulated in parallel for a task (rows = num_envs · N)."""
    envs_per_agent_count: int = 4
    """Family: formations simulated per agent count N (rows = this · Σ N)."""
    large_agent_counts: List[int] = field(default_factory=list)
    """Family: ring sizes N >= 13 trained beside the family's, a slot each of ``large_envs_per_agent_count``
    formations drawn for that N by the family's large-formation rule (near-ring starts)."""
    large_envs_per_agent_count: int = 1
    """Family: formations simulated per large ring size."""
    resample_every: int = 5
    """Family: rollouts between redraws of each slot's formation."""
    horizon: int = 300
    """Steps per training episode (truncated, with the value bootstrapped)."""
    dt: float = 0.05
    """Control period of the training environments (the suite's tasks use 0.05)."""
    reward: str = "local"
    """The environment's reward: ``local`` (each agent's own errors) or ``team`` (their mean)."""
    radial_weight: float = 1.0
    """The reward's weight on the squared radial error."""
    gap_weight: float = 1.0
    """The reward's weight on the squared gap errors (to both ring neighbours)."""
    rate_weight: float = 1.0
    """The reward's weight on the squared angular-rate error."""
    effort_weight: float = 0.01
    """The reward's weight on the excess control effort."""
    env_fields: List[str] = field(default_factory=list)
    """Other ``EnvConfig`` fields of every training env, ``FIELD=VALUE`` with VALUE read as JSON: the
    challenge conditions, e.g. ``observation_delay=5`` or ``disturbance={"kind": "constant", "acceleration": [0.2, 0]}``."""
    reward_transform: str = "none"
    """``log``: PPO sees ``-log(1 + c/reward_log_floor²)`` of the environment's cost ``c = -reward``,
    so halving a small error pays as much as halving a large one (the score's log scale);
    ``none``: the environment's reward itself."""
    reward_log_floor: float = 0.05
    """The error size below which the ``log`` transform is nearly linear again."""
    reward_scale: float = 1.0
    """Rewards (after the transform) are multiplied by this before PPO sees them."""
    hidden_sizes: List[int] = field(default_factory=lambda: [64, 64])
    """Hidden widths of the policy and of the value network (a warm start takes the BC network's)."""
    activation: str = "tanh"
    """``tanh`` or ``relu`` (a warm start takes the BC network's)."""
    init_log_std: float = -0.5
    """The log standard deviation of the action noise at step 0, every component."""
    obs_std_floor: float = OBS_STD_FLOOR
    """The normaliser never divides an observation by less than this."""
    n_steps: int = 64
    """Steps per row per rollout (a rollout holds n_steps · rows agent-steps)."""
    batch_size: int = 4096
    """Agent-steps per minibatch."""
    n_epochs: int = 5
    """Passes over each rollout."""
    learning_rate: float = 3e-4
    """Adam's learning rate at step 0; it falls linearly to ``learning_rate · final_lr_fraction``."""
    final_lr_fraction: float = 0.1
    """The learning rate at the last step as a fraction of the first."""
    gamma: float = 0.99
    """Discount per control step."""
    gae_lambda: float = 0.95
    """GAE's λ."""
    clip_range: float = 0.2
    """PPO's ratio clip."""
    ent_coef: float = 0.0
    """Entropy bonus weight."""
    vf_coef: float = 0.5
    """Value loss weight."""
    max_grad_norm: float = 0.5
    """Gradient norm clip."""
    target_kl: Optional[float] = None
    """Stop a rollout's epochs early when the approximate KL exceeds this; None: never."""
    residual: bool = False
    """A residual policy on the expert: the executed action is the expert's plus the network's output
    times the correction gate (``tanh(local error / gate_scale)``); the network's last layer starts at
    zero, so the policy is the expert at step 0."""
    gate_scale: float = 0.05
    """Residual: the local formation error at which the correction gate reaches tanh(1) ≈ 0.76."""
    residual_law: str = "expert"
    """Residual: the law under the correction, ``expert`` (the paper's) or ``predictive-expert`` (the
    same law at the state predicted half a control period ahead)."""
    expert_lam1: float = 1.0
    """Residual: the law's gain λ1 (the paper's: 1; ``formation-marl train gains`` fits them)."""
    expert_lam2: float = 1.0
    """Residual: the law's gain λ2 (the paper's: 1)."""
    expert_mu: float = 1.0
    """Residual: the law's gain μ (the paper's: 1)."""
    expert_sigma: float = -1.0
    """Residual: the law's exponent σ (the paper's: -1)."""
    critic_warmup_steps: int = 0
    """Agent-steps at the start during which only the value network learns (the policy is frozen)."""
    checkpoint_every: int = 1_000_000
    """Agent-steps between resumable checkpoints."""
    snapshot_every: int = 500_000
    """Agent-steps between policy snapshots for learning curves (0: none)."""
    threads: int = 1
    """torch CPU threads."""
    select_snapshot: bool = False
    """Family: write ``policy.pt`` from the snapshot (step 0 included) with the highest score against the paper's
    law on held-out formations of the family (:func:`train.gains.trainer.score_learners` on
    :func:`train.ppo.trainer.selection_scenarios`: ``selection_formations`` formations and rings of
    ``selection_agent_counts`` that neither PPO's pool nor a gain fit draws, nor the evaluation), every snapshot's
    figures in ``snapshot_selection.json``; otherwise the last step."""
    selection_formations: int = 30
    """Snapshot selection: how many of the family's formations."""
    selection_agent_counts: List[int] = field(default_factory=lambda: [24, 64, 200])
    """Snapshot selection: one ring of each size beside them."""
    selection_episodes: int = 4
    """Snapshot selection: starts per formation."""

    def validate(self) -> PPOConfig:
        """Check every field; :class:`ConfigError` naming the first bad one."""
        if (self.task is None) == (self.family is None):
            raise ConfigError(f"give exactly one of task or family (got task {self.task!r}, family {self.family!r})")
        if self.task is not None:
            try:
                resolve_task_name(self.task)
            except ValueError as error:
                raise ConfigError(str(error)) from None
        if self.family is not None and self.family not in FAMILIES:
            raise ConfigError(f"unknown training family {self.family!r}; known families: {', '.join(FAMILIES)}")
        if self.family == "general":
            raise ConfigError("family 'general' has large-N formations of every size; PPO trains on 'small' (N 3-12)")
        check_integers(self, ("timesteps", "num_envs", "envs_per_agent_count", "resample_every", "horizon", "n_steps",
                     "batch_size", "n_epochs", "checkpoint_every", "threads"), 1)
        check_integers(self, ("seed", "critic_warmup_steps", "snapshot_every"), 0)
        check_numbers(self, (("dt", 0.0, math.inf), ("effort_weight", 0.0, math.inf), ("radial_weight", 0.0, math.inf),
                                ("gap_weight", 0.0, math.inf), ("rate_weight", 0.0, math.inf), ("reward_scale", 0.0, math.inf),
                                ("init_log_std", -20.0, 5.0), ("obs_std_floor", 0.0, math.inf),
                                ("learning_rate", 0.0, math.inf), ("final_lr_fraction", 0.0, 1.0), ("gamma", 0.0, 1.0),
                                ("gae_lambda", 0.0, 1.0), ("clip_range", 0.0, math.inf), ("ent_coef", 0.0, math.inf),
                                ("vf_coef", 0.0, math.inf), ("max_grad_norm", 0.0, math.inf)))
        for name in ("dt", "reward_scale", "learning_rate", "obs_std_floor", "clip_range"):
            if getattr(self, name) <= 0.0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.target_kl is not None and (not is_real_number(self.target_kl) or not self.target_kl > 0):
            raise ConfigError(f"target_kl must be a number > 0 or null, got {self.target_kl!r}")
        if self.reward_transform not in ("log", "none"):
            raise ConfigError(f"reward_transform must be 'log' or 'none', got {self.reward_transform!r}")
        if not is_real_number(self.reward_log_floor) or not 0.0 < self.reward_log_floor < math.inf:
            raise ConfigError(f"reward_log_floor must be a number > 0, got {self.reward_log_floor!r}")
        if self.reward not in ("local", "team"):
            raise ConfigError(f"reward must be 'local' or 'team', got {self.reward!r}")
        check_network(self)
        check_integers(self, ("large_envs_per_agent_count",), 1)
        check_ring_sizes(self, "large_agent_counts")
        if self.large_agent_counts and self.family is None:
            raise ConfigError("large_agent_counts adds ring sizes to a family: give family too")
        if not isinstance(self.residual, bool):
            raise ConfigError(f"residual must be true or false, got {self.residual!r}")
        if self.residual and self.init is not None:
            raise ConfigError("a residual policy starts from the expert: give residual or init, not both")
        if not is_real_number(self.gate_scale) or not 0 < self.gate_scale < math.inf:
            raise ConfigError(f"gate_scale must be a number > 0, got {self.gate_scale!r}")
        if self.residual_law not in EXPERT_LAWS:
            raise ConfigError(f"residual_law must be one of {list(EXPERT_LAWS)}, got {self.residual_law!r}")
        residual_gains(self)
        if not self.residual:
            changed = [name for name in RESIDUAL_LAW_FIELDS if getattr(self, name) != getattr(PPOConfig, name)]
            if changed:
                raise ConfigError(f"{changed[0]} sets the law under a residual policy: give residual too")
        if self.init is not None:
            if not os.path.isfile(self.init):
                raise ConfigError(f"init: BC checkpoint not found: {self.init}")
            try:
                read_mlp_checkpoint(self.init)
            except PolicyLoadError as error:
                raise ConfigError(f"init: {error}") from None
        check_env_fields(self.env_fields, OWNED_ENV_FIELDS)
        if not isinstance(self.select_snapshot, bool):
            raise ConfigError(f"select_snapshot must be true or false, got {self.select_snapshot!r}")
        check_integers(self, ("selection_formations", "selection_episodes"), 1)
        check_ring_sizes(self, "selection_agent_counts")
        if self.select_snapshot:
            if self.family is None:
                raise ConfigError("select_snapshot scores snapshots on a family's formations: give family too")
            if self.snapshot_every == 0:
                raise ConfigError("select_snapshot chooses among the snapshots: snapshot_every must be > 0")
            if self.env_fields or self.dt != PPOConfig.dt:
                raise ConfigError(f"select_snapshot scores snapshots under the suite's conditions (dt {PPOConfig.dt}, "
                                  "no env_fields): leave both at their defaults")
        return self



# The fields that choose the law under a residual policy's correction.
RESIDUAL_LAW_FIELDS = ("residual_law", "expert_lam1", "expert_lam2", "expert_mu", "expert_sigma")


def residual_gains(config: PPOConfig) -> ExpertGains:
    """The gains of the law under a residual policy; :class:`ConfigError` naming a bad field."""
    return law_gains(config, "expert_")


# The env fields that PPO's own fields (and each training scenario) set; env_fields sets the others.
OWNED_ENV_FIELDS = ("formation", "target", "max_steps", "initial_speed", "dt", "reward", "effort_weight",
                    "radial_weight", "gap_weight", "rate_weight")


def env_overrides(config: PPOConfig) -> Dict[str, Any]:
    """The environment fields a PPO config sets (control period, reward and ``env_fields``)."""
    return {"dt": float(config.dt), "reward": config.reward, "effort_weight": float(config.effort_weight),
            "radial_weight": float(config.radial_weight), "gap_weight": float(config.gap_weight),
            "rate_weight": float(config.rate_weight), **parse_env_fields(config.env_fields, OWNED_ENV_FIELDS)}
