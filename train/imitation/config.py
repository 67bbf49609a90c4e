"""The configuration of ``formation-marl train bc`` and ``train dagger`` (:mod:`train.imitation.trainer`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, List, Mapping, Optional

from baselines.checkpoints import ARCHITECTURES
from formation_marl.controller import ExpertGains
from train.common.config import (
    ConfigError,
    NetworkConfig,
    choice,
    integer,
    integers,
    law_gains,
    number,
    switch,
)
from train.data.collect import TEACHERS
from train.data.datasets import DatasetError, load_dataset
from train.data.source import ScenarioFields

__all__ = ["ImitationConfig", "ALGORITHMS"]

ALGORITHMS = ("bc", "dagger")


@dataclass
class ImitationConfig(ScenarioFields, NetworkConfig):
    """One imitation run. Every field can be set in a ``--config`` JSON file or by its flag."""

    algorithm: str = choice("bc", ALGORITHMS)
    """``bc`` or ``dagger``."""
    dataset: Optional[str] = None
    """A native data set (file or folder) for BC instead of collecting; round 0 of DAgger too."""
    formations: int = integer(240, minimum=1)
    """How many formations of the family to collect (ignored for a task)."""
    max_agents: int = integer(320, minimum=13)
    """The largest N of the family's large formations (log-uniform from 13)."""
    large_agent_counts: List[int] = integers(list, minimum=13, distinct_sorted=True)
    """Family: ring sizes N >= 13 collected beside the family's formations, ``rings_per_agent_count`` formations
    of each (:func:`train.data.family.sized_scenarios`: irregular or regular, near-ring starts), in every round."""
    rings_per_agent_count: int = integer(1, minimum=1)
    """Formations of each size in ``large_agent_counts``."""
    alternating_formations: int = integer(0, minimum=0)
    """Family: formations whose radii alternate between a low and a high level
    (:func:`train.data.family.alternating_radii_scenarios`, random starts), collected beside the family's formations
    in every round, ``episodes`` starts each."""
    episodes: int = integer(16, minimum=1)
    """Starts per formation with the paper's random starts (per round for DAgger)."""
    near_ring_episodes: int = integer(2, minimum=1)
    """Starts per large-N formation (near-ring starts; each holds many agents)."""
    law: str = choice("expert", TEACHERS)
    """Who labels every collected row and acts in the collection rollouts: ``expert`` (the paper's law) or
    ``predictive-expert`` (the law at the state predicted half a control period ahead, for the environment's
    control period; :func:`formation_marl.prediction.predictive_expert_action`). The network imitates it,
    so a ``predictive-expert`` student is tied to the control period it was trained at."""
    law_lam1: float = 1.0
    """The teacher's gain λ1 (the paper's: 1; ``formation-marl train gains`` fits them)."""
    law_lam2: float = 1.0
    """The teacher's gain λ2 (the paper's: 1)."""
    law_mu: float = 1.0
    """The teacher's gain μ (the paper's: 1)."""
    law_sigma: float = -1.0
    """The teacher's exponent σ (the paper's: -1)."""
    noise: float = number(0.0, minimum=0.0)
    """DART: standard deviation of the Gaussian noise added to the executed expert action."""
    architecture: str = choice("mlp", ARCHITECTURES)
    """``mlp``, or ``gap-scaled``: an MLP of the agent's own state plus an MLP of the whole observation and the
    relative gap errors scaled by the desired gaps (:mod:`baselines.gap_scaled`), for rings of any size."""
    residual_gate_scale: Optional[float] = number(None, above=0, optional=True)
    """A number > 0: the student is a **residual policy on the expert**. Its action is the paper's law (the paper's
    gains) from the observation plus the network's output times
    :func:`baselines.residual.correction_gate` with this scale, which vanishes at the agent's desired state; the
    network's last layer starts at zero, so before training the student is the expert, and it learns the
    correction that brings the law to the teacher's actions. ``policy.pt`` is then a ``formation-marl-residual-v2``
    checkpoint. ``None``: the network is the whole policy."""
    own_weight: float = number(1.0, minimum=0.0)
    """Gap-scaled only: weight of the own part's loss against the expert's action with its layout term off
    (:func:`formation_marl.controller.expert_own_part`), which makes the split into parts identifiable; 0: none."""
    batch_size: int = integer(4096, minimum=1)
    """Rows per minibatch."""
    learning_rate: float = number(1e-3, above=0)
    """Adam's initial learning rate; it decays on a cosine to ``learning_rate · final_lr_fraction``."""
    final_lr_fraction: float = number(0.02, minimum=0.0, maximum=1.0)
    """The learning rate at the last step, as a fraction of the initial one."""
    steps: int = integer(20_000, minimum=1)
    """Minibatch steps of BC (of DAgger's round 0)."""
    rounds: int = integer(4, minimum=0)
    """DAgger rounds after round 0."""
    steps_per_round: int = integer(4_000, minimum=1)
    """Minibatch steps after each DAgger round's new data."""
    beta: float = number(0.5, minimum=0.0, maximum=1.0)
    """DAgger: the expert's share of the executed actions in round 1."""
    beta_decay: float = number(0.5, minimum=0.0, maximum=1.0)
    """DAgger: ``β`` is multiplied by this each later round."""
    round_formations: Optional[int] = integer(None, minimum=1, optional=True)
    """DAgger: formations rolled out per round (default: ``formations``)."""
    select_round: bool = switch(False)
    """DAgger: write ``policy.pt`` from the round (0 … ``rounds``) whose learner, acting alone, scores highest
    against the paper's law on the selection formations (the family's validation formations and rings of
    ``selection_agent_counts``, never trained on; :mod:`train.data.selection`), with every round's figures in
    ``round_selection.json``; otherwise ``policy.pt`` is the last round."""
    selection_agent_counts: List[int] = integers(list, minimum=13, distinct_sorted=True)
    """Ring sizes N >= 13 of the selection formations beside the family's validation formations (one each)."""
    selection_episodes: int = integer(2, minimum=1)
    """Starts per selection formation."""
    validation_episodes: int = integer(2, minimum=0)
    """With a data set alone: its last this many episodes are held out as validation rows (0: none)."""
    gap_weight_power: float = number(0.0, minimum=0.0, maximum=4.0)
    """Rows are drawn in proportion to ``(REFERENCE_GAP / s)^p`` (at least 1), ``s`` the agent's mean desired
    gap ``(d_i + d_{i-}) / 2`` and ``REFERENCE_GAP = 2π/12``: ``p > 0`` spends more minibatches on large
    formations, whose small gaps need more precise accelerations; 0 draws rows uniformly."""
    formation_balance_power: float = number(0.0, minimum=0.0, maximum=4.0)
    """Rows are drawn in proportion to ``(s / REFERENCE_GAP)^q`` too, ``s`` as for ``gap_weight_power``: since
    ``s ≈ 2π/N``, this is about ``(12/N)^q`` and offsets a formation's row count, which grows with its ``N``, so
    that the few agents of a small formation are not drowned by a large ring's hundreds. ``q = 1`` gives every
    formation about the same share of the minibatches before the gap weight; 0: rows weighed by the gap weight
    alone."""
    rate_jitter: float = number(0.0, minimum=0.0)
    """Each collected row is added a second time with its formation rate Ω (the ``desired_rate`` field) moved by
    a uniform draw in ``[-rate_jitter, rate_jitter]`` and labelled by the expert at the moved observation, so
    the network sees Ω between the few values a family's formations hold; 0: rows as collected."""
    label_scale: Optional[float] = number(None, above=0, optional=True)
    """Each row's squared error is divided by ``1 + |label|² / label_scale²``: near the formation, where the
    expert's accelerations are small, the loss is the plain squared error, and the large accelerations of
    transients (up to the actuator bound) weigh like relative errors instead of outweighing the precision
    that holds a formation; ``None``: the plain mean squared error. The validation loss is always plain."""
    checkpoint_every_minibatches: int = integer(1_000, minimum=1)
    """Steps between resumable checkpoints (``state.pt``)."""
    log_every_minibatches: int = integer(200, minimum=1)
    """Steps between log rows (with a validation loss)."""

    RENAMED: ClassVar[Mapping[str, str]] = {
        "teacher": "law", "teacher_lam1": "law_lam1", "teacher_lam2": "law_lam2", "teacher_mu": "law_mu",
        "teacher_sigma": "law_sigma", "checkpoint_every": "checkpoint_every_minibatches",
        "log_every": "log_every_minibatches",
    }

    def check(self) -> None:
        """The checks across fields."""
        self.check_source(required=self.dataset is None)
        if self.task is None and self.family is None and self.dataset is None:
            raise ConfigError("give one of task, family or dataset (what to train on)")
        if self.algorithm == "dagger" and self.task is None and self.family is None:
            raise ConfigError("dagger needs a task or a family to roll the learner out on")
        if self.large_agent_counts and self.family is None:
            raise ConfigError(f"large_agent_counts needs a family (its rings join the family's formations), "
                              f"got {self.large_agent_counts!r} without one")
        if self.alternating_formations and self.family is None:
            raise ConfigError(f"alternating_formations needs a family (its formations join the family's), "
                              f"got {self.alternating_formations!r} without one")
        if self.select_round and (self.algorithm != "dagger" or self.family is None):
            raise ConfigError("select_round needs algorithm dagger on a family (its rounds, scored on the family's "
                              "validation formations)")
        if self.rate_jitter > 0 and self.task is None and self.family is None:
            raise ConfigError(f"rate_jitter needs a task or a family (it relabels the rows it collects), "
                              f"got {self.rate_jitter!r} with a data set alone")
        if self.residual_gate_scale is not None and self.architecture != "mlp":
            raise ConfigError(f"residual_gate_scale needs architecture 'mlp' (a residual policy's network is an "
                              f"MLP), got {self.architecture!r}")
        gains = law_gains(self, "law_")
        law = repr(self.law) if gains == ExpertGains() else f"{self.law!r} with gains other than the paper's"
        if (self.law != "expert" or gains != ExpertGains()) and self.dataset is not None:
            raise ConfigError(f"law {law} needs a task or a family to collect from (a data set's "
                              f"labels are the expert's), got dataset {self.dataset!r}")
        if (self.law != "expert" or gains != ExpertGains()) and self.architecture != "mlp":
            raise ConfigError(f"law {law} needs architecture 'mlp' (the {self.architecture!r} "
                              f"network's own part learns the expert's own term), got {self.architecture!r}")
        if self.dataset is not None and self.algorithm == "bc":
            try:
                load_dataset(self.dataset)
            except DatasetError as error:
                raise ConfigError(str(error)) from None

    @property
    def gains(self) -> ExpertGains:
        """The gains of the law that labels the rows (see ``law_lam1`` ...)."""
        return law_gains(self, "law_")

    @property
    def total_steps(self) -> int:
        return self.steps + (self.rounds * self.steps_per_round if self.algorithm == "dagger" else 0)
