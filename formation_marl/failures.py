"""Failing agents: the relinked ring of the agents that are still running.

When agent ``j`` fails (``EnvConfig.agent_failures``) it leaves the ring: its predecessor's
successor becomes its successor, and that relinked pair's desired gap is the sum of the two
gaps it spanned (``d_{j-} + d_j``), so the desired gaps of the remaining agents still sum to
2π. A failed agent is nobody's neighbour, observes nothing new (its observation row stays
the last it had; its errors and reward are zeros) and either vanishes (its state is frozen and it takes part in nothing) or
drifts on with zero action as a passive obstacle (``failed_agents="drift"``).

Shapes: ``(B, N)`` per environment and agent; agents keep their indices (a failed agent's
row stays in every array).
"""

from __future__ import annotations

import math
from typing import List, NamedTuple, Sequence, Tuple

import numpy as np

from formation_marl.geometry import Geometry, wrap_angle_difference
from formation_marl.spec import FormationSpec

__all__ = ["RingLinks", "ring_links", "failure_steps", "linked_geometry", "neighbours", "surviving_formation"]


class RingLinks(NamedTuple):
    """The ring of the running agents of each environment.

    Attributes:
        active: ``(B, N)`` bool, the agent is running.
        successor, predecessor: ``(B, N)`` int, ring neighbours among the running agents
            (a failed agent's are itself).
        gaps: ``(B, N)`` desired counter-clockwise gap to the successor (0 for a failed agent).
        previous_gaps: ``(B, N)`` the predecessor's desired gap (``gaps`` at ``predecessor``).
    """

    active: np.ndarray
    successor: np.ndarray
    predecessor: np.ndarray
    gaps: np.ndarray
    previous_gaps: np.ndarray


def ring_links(active: np.ndarray, gaps: np.ndarray) -> RingLinks:
    """:class:`RingLinks` of ``active`` ``(B, N)`` for the desired gaps ``d`` ``(N,)``."""
    count, num_agents = active.shape
    index = np.arange(num_agents)
    successor = np.broadcast_to(index, active.shape).copy()
    link_gaps = np.broadcast_to(gaps, active.shape).copy()
    searching = active.copy()
    for offset in range(1, num_agents):
        candidate = (index + offset) % num_agents
        found = searching & active[:, candidate]
        successor[found] = np.broadcast_to(candidate, active.shape)[found]
        searching &= ~active[:, candidate]
        # A failed agent passed over on the way: its gap joins the relinked one.
        link_gaps += np.where(searching, gaps[candidate], 0.0)
    link_gaps[~active] = 0.0
    predecessor = np.broadcast_to(index, active.shape).copy()
    rows = np.broadcast_to(np.arange(count)[:, None], active.shape)
    predecessor[rows[active], successor[active]] = np.broadcast_to(index, active.shape)[active]
    previous_gaps = np.take_along_axis(link_gaps, predecessor, axis=1)
    return RingLinks(active, successor, predecessor, link_gaps, previous_gaps)


def failure_steps(failures: Sequence[Tuple[float, int]], dt: float) -> List[Tuple[int, int]]:
    """``(step, agent)`` for each ``(time, agent)``: the first step whose time ``step · dt``
    is at least ``time`` (to a relative 1e-9, so that ``t = 10`` at ``dt = 0.05`` is step 200)."""
    return [(max(1, math.ceil(time / dt - 1e-9)), agent) for time, agent in failures]


def neighbours(values: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``values`` ``(B, N, ...)`` at each agent's neighbour ``index`` ``(B, N)``."""
    expanded = index.reshape(index.shape + (1,) * (values.ndim - 2))
    return np.take_along_axis(values, expanded, axis=1)


def linked_geometry(geometry: Geometry, links: RingLinks) -> Geometry:
    """``geometry`` with its neighbour fields (gaps and gap rates) over the relinked ring."""
    gap_next = wrap_angle_difference(neighbours(geometry.angle, links.successor) - geometry.angle)
    gap_rate_next = neighbours(geometry.angular_rate, links.successor) - geometry.angular_rate
    return geometry._replace(
        gap_next=gap_next,
        gap_prev=neighbours(gap_next, links.predecessor),
        gap_rate_next=gap_rate_next,
        gap_rate_prev=neighbours(gap_rate_next, links.predecessor),
    )


def surviving_formation(spec: FormationSpec, failed: Sequence[int]) -> Tuple[np.ndarray, FormationSpec]:
    """The running agents' indices and their formation once the agents ``failed`` are gone:
    radii kept, relinked gaps (sums of the spanned gaps, still summing to 2π)."""
    active = np.ones((1, spec.num_agents), dtype=bool)
    active[0, list(failed)] = False
    links = ring_links(active, spec.d)
    running = np.flatnonzero(active[0])
    gaps = links.gaps[0, running]
    gaps[-1] = 2.0 * math.pi - gaps[:-1].sum()
    name = f"{spec.name}-without-{'-'.join(str(agent) for agent in sorted(failed))}"
    return running, FormationSpec(R=spec.R[running], d=gaps, omega=spec.omega, name=name)
