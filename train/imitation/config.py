"""The configuration of ``formation-marl train bc`` and ``train dagger`` (:mod:`train.imitation.trainer`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional

from baselines.checkpoints import ARCHITECTURES
from baselines.normaliser import OBS_STD_FLOOR
from formation_marl.controller import ExpertGains
from formation_marl.validation import is_integer
from train.common.shell import ConfigError, check_integers, check_network, check_numbers, check_ring_sizes, law_gains
from train.data.collect import TEACHERS
from train.data.datasets import DatasetError, load_dataset
from train.data.family import FAMILIES, resolve_task_name

__all__ = ["TrainConfig", "ALGORITHMS"]

ALGORITHMS = ("bc", "dagger")


@dataclass
class TrainConfig:
    """One imitation run. Every field can be set in a ``--config`` JSON file or by its flag."""

    algorithm: str = "bc"
    """``bc`` or ``dagger``."""
    task: Optional[str] = None
    """A paper task (``paper-1``, ``paper-2``, ``paper-3``, or the ``-v0`` id) to train on; or use ``family``."""
    family: Optional[str] = None
    """A training family (``general``, ``small``; see :mod:`train.data.family`) to train on."""
    dataset: Optional[str] = None
    """A native data set (file or folder) for BC instead of collecting; round 0 of DAgger too."""
    formations: int = 240
    """How many formations of the family to collect (ignored for a task)."""
    max_agents: int = 320
    """The largest N of the family's large formations (log-uniform from 13)."""
    large_agent_counts: List[int] = field(default_factory=list)
    """Family: ring sizes N >= 13 collected beside the family's formations, ``rings_per_agent_count`` formations
    of each (:func:`train.data.family.sized_scenarios`: irregular or regular, near-ring starts), in every round."""
    rings_per_agent_count: int = 1
    """Formations of each size in ``large_agent_counts``."""
    alternating_formations: int = 0
    """Family: formations whose radii alternate between a low and a high level
    (:func:`train.data.family.alternating_radii_scenarios`, random starts), collected beside the family's formations
    in every round, ``episodes`` starts each."""
    episodes: int = 16
    """Starts per formation with the paper's random starts (per round for DAgger)."""
    near_ring_episodes: int = 2
    """Starts per large-N formation (near-ring starts; each holds many agents)."""
    horizon: int = 300
    """Steps per collected episode."""
    teacher: str = "expert"
    """Who labels every collected row and acts in the collection rollouts: ``expert`` (the paper's law) or
    ``predictive-expert`` (the law at the state predicted half a control period ahead, for the environment's
    control period; :func:`formation_marl.prediction.predictive_expert_action`). The network imitates it,
    so a ``predictive-expert`` student is tied to the control period it was trained at."""
    teacher_lam1: float = 1.0
    """The teacher's gain λ1 (the paper's: 1; ``formation-marl train gains`` fits them)."""
    teacher_lam2: float = 1.0
    """The teacher's gain λ2 (the paper's: 1)."""
    teacher_mu: float = 1.0
    """The teacher's gain μ (the paper's: 1)."""
    teacher_sigma: float = -1.0
    """The teacher's exponent σ (the paper's: -1)."""
    noise: float = 0.0
    """DART: standard deviation of the Gaussian noise added to the executed expert action."""
    seed: int = 0
    """Seeds the starts, the noise, the network's initial weights and the minibatches."""
    hidden_sizes: List[int] = field(default_factory=lambda: [256, 256])
    """Widths of the MLP's hidden layers."""
    activation: str = "tanh"
    """``tanh`` or ``relu``."""
    architecture: str = "mlp"
    """``mlp``, or ``gap-scaled``: an MLP of the agent's own state plus an MLP of the whole observation and the
    relative gap errors scaled by the desired gaps (:mod:`baselines.gap_scaled`), for rings of any size."""
    residual_gate_scale: Optional[float] = None
    """A number > 0: the student is a **residual policy on the expert**. Its action is the paper's law (the paper's
    gains) from the observation plus the network's output times
    :func:`baselines.checkpoints.correction_gate` with this scale, which vanishes at the agent's desired state; the
    network's last layer starts at zero, so before training the student is the expert, and it learns the
    correction that brings the law to the teacher's actions. ``policy.pt`` is then a ``formation-marl-residual-v2``
    checkpoint. ``None``: the network is the whole policy."""
    own_weight: float = 1.0
    """Gap-scaled only: weight of the own part's loss against the expert's action with its layout term off
    (:func:`formation_marl.controller.expert_own_part`), which makes the split into parts identifiable; 0: none."""
    batch_size: int = 4096
    """Rows per minibatch."""
    learning_rate: float = 1e-3
    """Adam's initial learning rate; it decays on a cosine to ``learning_rate · final_lr_fraction``."""
    final_lr_fraction: float = 0.02
    """The learning rate at the last step, as a fraction of the initial one."""
    steps: int = 20_000
    """Minibatch steps of BC (of DAgger's round 0)."""
    rounds: int = 4
    """DAgger rounds after round 0."""
    steps_per_round: int = 4_000
    """Minibatch steps after each DAgger round's new data."""
    beta: float = 0.5
    """DAgger: the expert's share of the executed actions in round 1."""
    beta_decay: float = 0.5
    """DAgger: ``β`` is multiplied by this each later round."""
    round_formations: Optional[int] = None
    """DAgger: formations rolled out per round (default: ``formations``)."""
    select_round: bool = False
    """DAgger: write ``policy.pt`` from the round (0 … ``rounds``) whose learner, acting alone, has the lowest
    error relative to the expert's on the selection formations (the family's validation formations and rings of
    ``selection_agent_counts``, never trained on), with every round's figure in ``round_selection.json``;
    otherwise ``policy.pt`` is the last round."""
    selection_agent_counts: List[int] = field(default_factory=list)
    """Ring sizes N >= 13 of the selection formations beside the family's validation formations (one each)."""
    selection_episodes: int = 2
    """Starts per selection formation."""
    validation_episodes: int = 2
    """With a data set alone: its last this many episodes are held out as validation rows (0: none)."""
    obs_std_floor: float = OBS_STD_FLOOR
    """The normaliser's floor: it divides each observation component by ``sqrt(var + floor²)``."""
    gap_weight_power: float = 0.0
    """Rows are drawn in proportion to ``(REFERENCE_GAP / s)^p`` (at least 1), ``s`` the agent's mean desired
    gap ``(d_i + d_{i-}) / 2`` and ``REFERENCE_GAP = 2π/12``: ``p > 0`` spends more minibatches on large
    formations, whose small gaps need more precise accelerations; 0 draws rows uniformly."""
    formation_balance_power: float = 0.0
    """Rows are drawn in proportion to ``(s / REFERENCE_GAP)^q`` too, ``s`` as for ``gap_weight_power``: since
    ``s ≈ 2π/N``, this is about ``(12/N)^q`` and offsets a formation's row count, which grows with its ``N``, so
    that the few agents of a small formation are not drowned by a large ring's hundreds. ``q = 1`` gives every
    formation about the same share of the minibatches before the gap weight; 0: rows weighed by the gap weight
    alone."""
    rate_jitter: float = 0.0
    """Each collected row is added a second time with its formation rate Ω (the ``desired_rate`` field) moved by
    a uniform draw in ``[-rate_jitter, rate_jitter]`` and labelled by the expert at the moved observation, so
    the network sees Ω between the few values a family's formations hold; 0: rows as collected."""
    label_scale: Optional[float] = None
    """Each row's squared error is divided by ``1 + |label|² / label_scale²``: near the formation, where the
    expert's accelerations are small, the loss is the plain squared error, and the large accelerations of
    transients (up to the actuator bound) weigh like relative errors instead of outweighing the precision
    that holds a formation; ``None``: the plain mean squared error. The validation loss is always plain."""
    checkpoint_every: int = 1_000
    """Steps between resumable checkpoints (``state.pt``)."""
    log_every: int = 200
    """Steps between log rows (with a validation loss)."""
    threads: int = 1
    """torch CPU threads (on a shared 2-core machine one thread is several times faster than two)."""

    def validate(self) -> TrainConfig:
        """Check every field; :class:`ConfigError` naming the first bad one."""
        if self.algorithm not in ALGORITHMS:
            raise ConfigError(f"algorithm must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        sources = [name for name in ("task", "family", "dataset") if getattr(self, name) is not None]
        if not sources:
            raise ConfigError("give one of task, family or dataset (what to train on)")
        if self.task is not None and self.family is not None:
            raise ConfigError(f"give task or family, not both (got task {self.task!r} and family {self.family!r})")
        if self.algorithm == "dagger" and self.task is None and self.family is None:
            raise ConfigError("dagger needs a task or a family to roll the learner out on")
        if self.task is not None:
            try:
                resolve_task_name(self.task)
            except ValueError as error:
                raise ConfigError(str(error)) from None
        if self.family is not None and self.family not in FAMILIES:
            raise ConfigError(f"unknown training family {self.family!r}; known families: {', '.join(FAMILIES)}")
        if not is_integer(self.max_agents) or self.max_agents < 13:
            raise ConfigError(f"max_agents must be an integer >= 13, got {self.max_agents!r}")
        check_ring_sizes(self, "large_agent_counts")
        if self.large_agent_counts and self.family is None:
            raise ConfigError(f"large_agent_counts needs a family (its rings join the family's formations), "
                              f"got {self.large_agent_counts!r} without one")
        check_integers(self, ("alternating_formations",), 0)
        if self.alternating_formations and self.family is None:
            raise ConfigError(f"alternating_formations needs a family (its formations join the family's), "
                              f"got {self.alternating_formations!r} without one")
        check_ring_sizes(self, "selection_agent_counts")
        if not isinstance(self.select_round, bool):
            raise ConfigError(f"select_round must be true or false, got {self.select_round!r}")
        if self.select_round and (self.algorithm != "dagger" or self.family is None):
            raise ConfigError("select_round needs algorithm dagger on a family (its rounds, scored on the family's "
                              "validation formations)")
        check_integers(self, ("formations", "rings_per_agent_count", "episodes", "near_ring_episodes", "horizon", "batch_size", "steps",
                     "checkpoint_every", "log_every", "threads", "steps_per_round", "selection_episodes"), 1)
        check_integers(self, ("rounds", "seed", "validation_episodes"), 0)
        if self.round_formations is not None and (not is_integer(self.round_formations) or self.round_formations < 1):
            raise ConfigError(f"round_formations must be an integer >= 1 or null, got {self.round_formations!r}")
        check_numbers(self, (("noise", 0.0, math.inf), ("rate_jitter", 0.0, math.inf), ("obs_std_floor", 0.0, math.inf), ("gap_weight_power", 0.0, 4.0),
                                ("formation_balance_power", 0.0, 4.0), ("own_weight", 0.0, math.inf), ("learning_rate", 0.0, math.inf),
                                ("final_lr_fraction", 0.0, 1.0), ("beta", 0.0, 1.0), ("beta_decay", 0.0, 1.0)))
        if self.rate_jitter > 0 and self.task is None and self.family is None:
            raise ConfigError(f"rate_jitter needs a task or a family (it relabels the rows it collects), "
                              f"got {self.rate_jitter!r} with a data set alone")
        if self.label_scale is not None and (not isinstance(self.label_scale, (int, float)) or isinstance(
                self.label_scale, bool) or not math.isfinite(self.label_scale) or self.label_scale <= 0):
            raise ConfigError(f"label_scale must be a number > 0 or null, got {self.label_scale!r}")
        if self.learning_rate <= 0.0:
            raise ConfigError(f"learning_rate must be > 0, got {self.learning_rate!r}")
        check_network(self)
        if self.architecture not in ARCHITECTURES:
            raise ConfigError(f"architecture must be one of {list(ARCHITECTURES)}, got {self.architecture!r}")
        if self.residual_gate_scale is not None:
            if (not isinstance(self.residual_gate_scale, (int, float)) or isinstance(self.residual_gate_scale, bool)
                    or not math.isfinite(self.residual_gate_scale) or self.residual_gate_scale <= 0):
                raise ConfigError(f"residual_gate_scale must be a number > 0 or null, got {self.residual_gate_scale!r}")
            if self.architecture != "mlp":
                raise ConfigError(f"residual_gate_scale needs architecture 'mlp' (a residual policy's network is an "
                                  f"MLP), got {self.architecture!r}")
        if self.teacher not in TEACHERS:
            raise ConfigError(f"teacher must be one of {list(TEACHERS)}, got {self.teacher!r}")
        gains = law_gains(self, "teacher_")
        teacher = repr(self.teacher) if gains == ExpertGains() else f"{self.teacher!r} with gains other than the paper's"
        if (self.teacher != "expert" or gains != ExpertGains()) and self.dataset is not None:
            raise ConfigError(f"teacher {teacher} needs a task or a family to collect from (a data set's "
                              f"labels are the expert's), got dataset {self.dataset!r}")
        if (self.teacher != "expert" or gains != ExpertGains()) and self.architecture != "mlp":
            raise ConfigError(f"teacher {teacher} needs architecture 'mlp' (the {self.architecture!r} "
                              f"network's own part learns the expert's own term), got {self.architecture!r}")
        if self.dataset is not None and self.algorithm == "bc":
            try:
                load_dataset(self.dataset)
            except DatasetError as error:
                raise ConfigError(str(error)) from None
        return self

    @property
    def teacher_gains(self) -> ExpertGains:
        """The teacher's gains (see ``teacher_lam1`` ...)."""
        return law_gains(self, "teacher_")

    @property
    def total_steps(self) -> int:
        return self.steps + (self.rounds * self.steps_per_round if self.algorithm == "dagger" else 0)
