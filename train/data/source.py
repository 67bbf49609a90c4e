"""The training source of a trainer's config: a paper task or a training family, and the episode length."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from train.common.config import ConfigError, integer
from train.data.family import FAMILIES, resolve_task_name, training_task_scenario

__all__ = ["ScenarioFields"]


@dataclass
class ScenarioFields:
    """The fields of a trainer that trains on a paper task or on a training family."""

    task: Optional[str] = None
    """A suite task to train on (``paper-1``, ``paper-2``, ``paper-3`` or the ``-v1`` id); or use ``family``."""
    family: Optional[str] = None
    """A training family (``general``, ``small``) to train on; or use ``task``."""
    horizon: int = integer(300, minimum=1)
    """Steps per training episode (truncated, never terminated)."""

    def check_source(self, required: bool = True, moving_targets: bool = False) -> None:
        """``task`` names a trainable task and ``family`` a family; with ``required``, exactly one of
        them is given. ``moving_targets``: the suite's ``paper-K-TARGET-v1`` tasks are trainable too
        (:func:`train.data.family.training_task_scenario`)."""
        if self.task is not None and self.family is not None:
            raise ConfigError(f"give task or family, not both (got task {self.task!r} and family {self.family!r})")
        if required and self.task is None and self.family is None:
            raise ConfigError("give task or family (what to train on)")
        if self.task is not None:
            try:
                (training_task_scenario if moving_targets else resolve_task_name)(self.task)
            except ValueError as error:
                raise ConfigError(str(error)) from None
        if self.family is not None and self.family not in FAMILIES:
            raise ConfigError(f"unknown training family {self.family!r}; known families: {', '.join(FAMILIES)}")

    @property
    def source_name(self) -> str:
        """The task's name, or ``family-NAME``."""
        return self.task if self.task is not None else f"family-{self.family}"
