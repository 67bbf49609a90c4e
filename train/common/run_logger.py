"""One logger for every trainer: ``log.csv`` and TensorBoard event files in the run folder.

Every row has the same leading columns in every trainer, then the trainer's own, named by
what they hold:

| column | what |
|---|---|
| ``step`` | the trainer's own counter: minibatch steps (BC, DAgger), agent-steps (PPO, RLlib) |
| ``agent_steps`` | environment agent-steps behind the policy so far (expert-labelled ones for BC and DAgger) |
| ``wall_seconds`` | training wall clock (a resumed run adds to the killed run's) |
| ``losses/...`` | training losses (``losses/policy_loss``, ``losses/value_loss``, ``losses/imitation_loss``, ...) |
| ``charts/...`` | everything else worth a curve (``charts/learning_rate``, ``charts/episode_return_mean``, ...) |

The same names are TensorBoard scalar tags (``step`` is the x-axis), so ``tensorboard
--logdir runs/`` shows every run side by side. On resume, rows after the checkpoint's step
are dropped from ``log.csv`` and hidden in TensorBoard (``purge_step``): the resumed run logs
them again.
"""

from __future__ import annotations

import csv
import io
import math
import os
from typing import Any, Mapping, Optional, Sequence

from torch.utils.tensorboard import SummaryWriter

from formation_marl.io import atomic_write_text
from train.common.shell import LOG_FILE, TENSORBOARD_FOLDER, RunFolder

__all__ = ["COMMON_COLUMNS", "RunLogger", "read_log"]

COMMON_COLUMNS = ("step", "agent_steps", "wall_seconds")


def read_log(path: str) -> list:
    """The rows of a ``log.csv`` as dicts of strings."""
    with open(path, newline="", encoding="utf-8") as stream:
        return list(csv.DictReader(stream))


class RunLogger:
    """Appends rows to ``log.csv`` and to TensorBoard.

    Args:
        folder: the run folder.
        columns: the trainer's own columns, after :data:`COMMON_COLUMNS`.
        resume_step: when resuming, the checkpoint's step: later rows are dropped.
    """

    def __init__(self, folder: RunFolder, columns: Sequence[str], resume_step: Optional[int] = None):
        self.columns = COMMON_COLUMNS + tuple(columns)
        self.path = folder.file(LOG_FILE)
        if resume_step is not None and os.path.exists(self.path):
            kept = [row for row in read_log(self.path) if int(float(row["step"])) <= resume_step]
            self._rewrite(kept)
        self.writer = SummaryWriter(folder.file(TENSORBOARD_FOLDER),
                                    purge_step=None if resume_step is None else resume_step + 1)

    def _rewrite(self, rows: Sequence[Mapping[str, Any]]) -> None:
        lines = [",".join(self.columns)]
        for row in rows:
            lines.append(_csv_line([row.get(name, "") for name in self.columns]))
        atomic_write_text(self.path, "\n".join(lines) + "\n")

    def log(self, **values: Any) -> None:
        """One row: every common column, and any of the trainer's columns (missing ones stay empty)."""
        unknown = sorted(set(values) - set(self.columns))
        if unknown:
            raise KeyError(f"log columns {unknown} are not among {list(self.columns)}")
        missing = [name for name in COMMON_COLUMNS if name not in values]
        if missing:
            raise KeyError(f"log row lacks {missing}")
        new = not os.path.exists(self.path)
        with open(self.path, "a", newline="", encoding="utf-8") as stream:
            writer = csv.writer(stream)
            if new:
                writer.writerow(self.columns)
            writer.writerow([_format(values.get(name)) for name in self.columns])
        step = int(values["step"])
        for name, value in values.items():
            if name != "step" and value is not None and math.isfinite(float(value)):
                self.writer.add_scalar(name, float(value), step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def _format(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, (int,)) and not isinstance(value, bool):
        return str(value)
    number = float(value)
    return "" if not math.isfinite(number) else f"{number:.6g}"


def _csv_line(cells: Sequence[Any]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="").writerow(cells)
    return buffer.getvalue()
