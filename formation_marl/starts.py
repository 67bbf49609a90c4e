"""Start states: the random start distribution and the paper's labelling rule.

The simulator draws its random starts here, and the evaluation suite draws its fixed
held-out starts from the same distribution, so "a start of this task" means one thing.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

from formation_marl.geometry import wrap_gap
from formation_marl.spec import FormationSpec

__all__ = ["label_by_paper_rule", "random_relative_start", "near_ring_relative_start"]


def label_by_paper_rule(relative_positions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The paper's labelling: an index array ``(B, N)`` ordering agents counter-clockwise by
    angle in ``[0, 2π)`` about the target, ties by distance, remaining ties at random."""
    angle = wrap_gap(np.arctan2(relative_positions[..., 1], relative_positions[..., 0]))
    distance = np.hypot(relative_positions[..., 0], relative_positions[..., 1])
    tie_break = rng.random(angle.shape)
    return np.lexsort((tie_break, distance, angle), axis=-1)


def random_relative_start(
    rng: np.random.Generator,
    count: int,
    num_agents: int,
    spawn_radius: Tuple[float, float],
    initial_speed: float,
) -> Tuple[np.ndarray, np.ndarray]:
    """The random start distribution, relative to the target, ``(count, N, 2)`` each:
    distances uniform in area in ``spawn_radius``, angles uniform, velocities uniform in
    ``[-initial_speed, initial_speed]²``, agents labelled by :func:`label_by_paper_rule`."""
    low, high = spawn_radius
    shape = (count, num_agents)
    radius = np.sqrt(rng.uniform(low * low, high * high, size=shape))
    angle = rng.uniform(0.0, 2.0 * np.pi, size=shape)
    relative = radius[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    relative_velocity = rng.uniform(-initial_speed, initial_speed, size=shape + (2,))
    order = label_by_paper_rule(relative, rng)
    relative = np.take_along_axis(relative, order[..., None], axis=1)
    relative_velocity = np.take_along_axis(relative_velocity, order[..., None], axis=1)
    return relative, relative_velocity


def near_ring_relative_start(
    rng: np.random.Generator, spec: FormationSpec, spread: float, speed: float
) -> Tuple[np.ndarray, np.ndarray]:
    """A start near the formation, relative to the target, ``(N, 2)`` each, in ring-slot order
    (not yet labelled): agent ``i`` at radius ``R_i (1 ± spread)`` and at its slot angle plus
    a common random rotation, jittered by ``spread`` times half its smaller desired gap;
    velocities uniform in ``[-speed, speed]²`` plus the formation's own motion ``Ω × p̄``."""
    slot_angles = np.concatenate([[0.0], np.cumsum(spec.d[:-1])])
    angular_room = 0.5 * np.minimum(spec.d, np.roll(spec.d, 1))
    radius = spec.R * (1.0 + rng.uniform(-spread, spread, size=spec.num_agents))
    angle = rng.uniform(0.0, 2.0 * np.pi) + slot_angles
    angle = angle + spread * angular_room * rng.uniform(-1.0, 1.0, size=spec.num_agents)
    relative = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    relative_velocity = rng.uniform(-speed, speed, size=(spec.num_agents, 2))
    relative_velocity += spec.omega * np.stack([-relative[:, 1], relative[:, 0]], axis=-1)
    return relative, relative_velocity
