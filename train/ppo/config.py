"""The configuration of ``formation-marl train ppo`` (:mod:`train.ppo.trainer`): one dataclass, every field a flag."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, ClassVar, Dict, List, Mapping, Optional

from baselines.checkpoints import PolicyLoadError, read_mlp_checkpoint
from formation_marl.controller import ExpertGains
from formation_marl.prediction import DEFAULT_LEAD, EXPERT_LAWS
from formation_marl.reward_shaping import REWARD_TRANSFORMS
from train.common.config import (
    ConfigError,
    NetworkConfig,
    PPOFields,
    check_env_fields,
    choice,
    integer,
    integers,
    law_gains,
    number,
    parse_env_fields,
    switch,
)
from train.data.source import ScenarioFields

__all__ = ["PPOConfig", "env_overrides", "residual_gains", "RESIDUAL_LAW_FIELDS", "FORMATION_ERROR_REWARD"]

# The reward computed by the training rows from the formation's headline error, not by the env.
FORMATION_ERROR_REWARD = "formation-error"


@dataclass
class PPOConfig(ScenarioFields, PPOFields, NetworkConfig):
    """One PPO run. Every field can be set in a ``--config`` JSON file or by its flag."""

    timesteps: int = integer(4_000_000, minimum=1)
    """Agent-steps of training (SB3's ``num_timesteps``: one per agent row per control step)."""
    init: Optional[str] = None
    """A policy ``.pt`` (BC, or a PPO run's ``policy.pt``) whose network becomes the policy's mean (warm start); None: from scratch."""
    num_envs: int = integer(32, minimum=1)
    """Formations simulated in parallel for a task (rows = num_envs · N)."""
    envs_per_agent_count: int = integer(4, minimum=1)
    """Family: formations simulated per agent count N (rows = this · Σ N)."""
    large_agent_counts: List[int] = integers(list, minimum=13, distinct_sorted=True)
    """Family: ring sizes N >= 13 trained beside the family's, a slot each of ``large_envs_per_agent_count``
    formations drawn for that N by the family's large-formation rule (near-ring starts)."""
    large_envs_per_agent_count: int = integer(1, minimum=1)
    """Family: formations simulated per large ring size."""
    resample_every: int = integer(5, minimum=1)
    """Family: rollouts between redraws of each slot's formation."""
    dt: float = number(0.05, above=0)
    """Control period of the training environments (the suite's tasks use 0.05)."""
    reward: str = choice("local", ("local", "team", FORMATION_ERROR_REWARD))
    """The training reward: the env's ``local`` (each agent's own errors) or ``team`` (their mean);
    ``formation-error``: every agent of a formation gets minus the formation's headline error ``E``
    (:func:`formation_marl.metrics.headline_error`, what the score averages over the episode), so
    the undiscounted return of an episode is minus its length times the time-mean error ``P`` in
    the score ``log(Z/P)/log(Z/X)``. The reward weights and the transform do not apply to it."""
    radial_weight: float = number(1.0, minimum=0.0)
    """The reward's weight on the squared radial error."""
    gap_weight: float = number(1.0, minimum=0.0)
    """The reward's weight on the squared gap errors (to both ring neighbours)."""
    rate_weight: float = number(1.0, minimum=0.0)
    """The reward's weight on the squared angular-rate error."""
    effort_weight: float = number(0.01, minimum=0.0)
    """The reward's weight on the excess control effort."""
    env_fields: List[str] = field(default_factory=list)
    """Other ``EnvConfig`` fields of every training env, ``FIELD=VALUE`` with VALUE read as JSON: the
    challenge conditions, e.g. ``observation_delay=5`` or ``disturbance={"kind": "constant", "acceleration": [0.2, 0]}``."""
    reward_transform: str = choice("log", REWARD_TRANSFORMS)
    """The training env's ``reward_transform``: ``log`` (the env's default), the reward
    ``-log(1 + c/reward_log_floor²)`` of the cost ``c``, so halving a small error pays as much as
    halving a large one (the score's log scale); ``none``: ``-c``."""
    reward_log_floor: float = number(0.05, above=0)
    """The training env's ``reward_log_floor``: the cost scale below which the ``log`` reward is nearly linear."""
    reward_scale: float = number(1.0, above=0)
    """Rewards (after the transform) are multiplied by this before PPO sees them."""
    hidden_sizes: List[int] = integers(lambda: [64, 64], minimum=1, non_empty=True)
    init_log_std: float = number(-0.5, minimum=-20.0, maximum=5.0)
    """The log standard deviation of the action noise at step 0, every component (with ``use_sde``: of
    every weight of the exploration matrix)."""
    use_sde: bool = switch(False)
    """Generalised state-dependent exploration (SB3's gSDE): the action noise is the policy's last hidden
    layer times a random matrix, drawn for each row every ``sde_sample_freq`` steps, so a row explores
    one consistent deviation over many steps instead of fresh noise at every step; False: independent
    Gaussian noise at every step."""
    sde_sample_freq: int = integer(-1, minimum=-1)
    """With ``use_sde``: steps between draws of each row's exploration matrix; -1: once per rollout
    (with ``n_steps`` = ``horizon``, once per episode)."""
    n_steps: int = integer(64, minimum=1)
    """Steps per row per rollout (a rollout holds n_steps · rows agent-steps)."""
    batch_size: int = integer(4096, minimum=1)
    """Agent-steps per minibatch."""
    final_lr_fraction: float = number(0.1, minimum=0.0, maximum=1.0)
    """The learning rate at the last step as a fraction of the first."""
    vf_coef: float = number(0.5, minimum=0.0)
    """Value loss weight."""
    max_grad_norm: float = number(0.5, minimum=0.0)
    """Gradient norm clip."""
    target_kl: Optional[float] = number(None, above=0, optional=True)
    """Stop a rollout's epochs early when the approximate KL exceeds this; None: never."""
    residual_gate_scale: Optional[float] = number(None, above=0, optional=True)
    """A number > 0: a **residual policy on the law** (``law``, ``law_lam1`` ...): the executed action is the
    law's plus the network's output times the correction gate (``tanh(local error / residual_gate_scale)``);
    the network's last layer starts at zero, so the policy is the law at step 0. ``None``: the network is the
    whole policy."""
    law: str = choice("expert", EXPERT_LAWS)
    """Residual: the law under the correction, ``expert`` (the paper's) or ``predictive-expert`` (the
    same law at the state predicted half a control period ahead)."""
    law_lam1: float = 1.0
    """Residual: the law's gain λ1 (the paper's: 1; ``formation-marl train gains`` fits them)."""
    law_lam2: float = 1.0
    """Residual: the law's gain λ2 (the paper's: 1)."""
    law_mu: float = 1.0
    """Residual: the law's gain μ (the paper's: 1)."""
    law_sigma: float = -1.0
    """Residual: the law's exponent σ (the paper's: -1)."""
    law_lead: float = number(DEFAULT_LEAD, minimum=0)
    """Residual on ``predictive-expert``: how many control periods ahead the law predicts (½: the
    middle of the hold; under an ``observation_delay`` of k steps, up to ``k + ½`` predicts across
    the delay, as the ``lookahead-expert`` policy does)."""
    critic_warmup_agent_steps: int = integer(0, minimum=0)
    """Agent-steps at the start during which only the value network learns (the policy is frozen)."""
    checkpoint_every_agent_steps: int = integer(1_000_000, minimum=1)
    """Agent-steps between resumable checkpoints."""
    snapshot_every_agent_steps: int = integer(500_000, minimum=0)
    """Agent-steps between policy snapshots for learning curves (0: none)."""
    select_snapshot: bool = switch(False)
    """Family: write ``policy.pt`` from the snapshot (step 0 included) with the highest score against the paper's
    law on held-out formations of the family (:func:`train.data.scoring.score_learners` on
    :func:`train.ppo.trainer.selection_scenarios`: ``selection_formations`` formations and rings of
    ``selection_agent_counts`` that neither PPO's pool nor a gain fit draws, nor the evaluation), under the run's
    own conditions (``dt`` and ``env_fields``, the paper's law under them too), every snapshot's figures in
    ``snapshot_selection.json``; otherwise the last step."""
    selection_formations: int = integer(30, minimum=1)
    """Snapshot selection: how many of the family's formations."""
    selection_agent_counts: List[int] = integers(lambda: [24, 64, 200], minimum=13, distinct_sorted=True)
    """Snapshot selection: one ring of each size beside them."""
    selection_episodes: int = integer(4, minimum=1)
    """Snapshot selection: starts per formation."""

    RENAMED: ClassVar[Mapping[str, str]] = {
        "residual": "residual_gate_scale", "gate_scale": "residual_gate_scale", "residual_law": "law",
        "expert_lam1": "law_lam1", "expert_lam2": "law_lam2", "expert_mu": "law_mu", "expert_sigma": "law_sigma",
        "checkpoint_every": "checkpoint_every_agent_steps", "snapshot_every": "snapshot_every_agent_steps",
        "critic_warmup_steps": "critic_warmup_agent_steps",
    }

    @property
    def residual(self) -> bool:
        """Whether the policy is a residual on the law (``residual_gate_scale`` is set)."""
        return self.residual_gate_scale is not None

    def check(self) -> None:
        """The checks across fields."""
        self.check_source()
        if self.family == "general":
            raise ConfigError("family 'general' has large-N formations of every size; PPO trains on 'small' (N 3-12)")
        if self.large_agent_counts and self.family is None:
            raise ConfigError("large_agent_counts adds ring sizes to a family: give family too")
        if self.residual and self.init is not None:
            raise ConfigError("a residual policy starts from the law: give residual_gate_scale or init, not both")
        residual_gains(self)
        if not self.residual:
            changed = [name for name in RESIDUAL_LAW_FIELDS if getattr(self, name) != getattr(PPOConfig, name)]
            if changed:
                raise ConfigError(f"{changed[0]} sets the law under a residual policy: give residual_gate_scale too")
        if self.law_lead != DEFAULT_LEAD and self.law != "predictive-expert":
            raise ConfigError(f"law_lead {self.law_lead:g} sets how far the predictive law predicts: "
                              f"give law predictive-expert, not {self.law!r}")
        if self.init is not None:
            if not os.path.isfile(self.init):
                raise ConfigError(f"init: policy file not found: {self.init}")
            try:
                read_mlp_checkpoint(self.init)
            except PolicyLoadError as error:
                raise ConfigError(f"init: {error}") from None
        check_env_fields(self.env_fields, OWNED_ENV_FIELDS)
        if self.sde_sample_freq == 0:
            raise ConfigError("sde_sample_freq must be -1 (once per rollout) or >= 1 steps, got 0")
        if self.sde_sample_freq != -1 and not self.use_sde:
            raise ConfigError(f"sde_sample_freq {self.sde_sample_freq} sets gSDE's draws: give use_sde too")
        if self.select_snapshot:
            if self.family is None:
                raise ConfigError("select_snapshot scores snapshots on a family's formations: give family too")
            if self.snapshot_every_agent_steps == 0:
                raise ConfigError("select_snapshot chooses among the snapshots: snapshot_every_agent_steps must be > 0")


# The fields that choose the law under a residual policy's correction.
RESIDUAL_LAW_FIELDS = ("law", "law_lam1", "law_lam2", "law_mu", "law_sigma", "law_lead")


def residual_gains(config: PPOConfig) -> ExpertGains:
    """The gains of the law under a residual policy; :class:`ConfigError` naming a bad field."""
    return law_gains(config, "law_")


# The env fields that PPO's own fields (and each training scenario) set; env_fields sets the others.
OWNED_ENV_FIELDS = ("formation", "target", "max_steps", "initial_speed", "dt", "reward", "effort_weight",
                    "radial_weight", "gap_weight", "rate_weight", "reward_transform", "reward_log_floor")


def env_overrides(config: PPOConfig) -> Dict[str, Any]:
    """The environment fields a PPO config sets (control period, reward and ``env_fields``)."""
    # The formation-error reward replaces the env's after each step; the env keeps its default.
    env_reward = "local" if config.reward == FORMATION_ERROR_REWARD else config.reward
    return {"dt": float(config.dt), "reward": env_reward, "effort_weight": float(config.effort_weight),
            "radial_weight": float(config.radial_weight), "gap_weight": float(config.gap_weight),
            "rate_weight": float(config.rate_weight), "reward_transform": config.reward_transform,
            "reward_log_floor": float(config.reward_log_floor), **parse_env_fields(config.env_fields, OWNED_ENV_FIELDS)}
