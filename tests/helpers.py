"""Independent reference formulas and shared helpers written for the tests (never imported by the library)."""

import csv
import os

import numpy as np


def logged_step(out):
    """The last ``step`` in a run folder's ``log.csv`` (0 before the first row)."""
    path = os.path.join(out, "log.csv")
    if not os.path.exists(path):
        return 0
    with open(path, newline="", encoding="utf-8") as stream:
        rows = [row for row in csv.DictReader(stream) if row.get("step")]
    return int(float(rows[-1]["step"])) if rows else 0


def paper_world_frame_control(positions, velocities, target_position, target_velocity, target_acceleration, spec,
                              lam1=1.0, lam2=1.0, mu=1.0, sigma=-1.0):
    """The paper's eq. (control:part1) in world coordinates for one environment, (N, 2)."""
    n = len(positions)
    rel_p = positions - target_position
    rel_v = velocities - target_velocity
    rho = np.sqrt((rel_p ** 2).sum(axis=1))
    theta = np.array([np.angle(complex(*p)) for p in rel_p])
    alpha_dot = (rel_p[:, 0] * rel_v[:, 1] - rel_p[:, 1] * rel_v[:, 0]) / rho ** 2
    gap = np.empty(n)
    gap_rate = np.empty(n)
    for i in range(n):
        j = (i + 1) % n
        # counter-clockwise angle from agent i to agent i+ measured with complex division
        gap[i] = np.angle(complex(*rel_p[j]) / complex(*rel_p[i])) % (2 * np.pi)
        gap_rate[i] = alpha_dot[j] - alpha_dot[i]
    del theta
    controls = np.empty((n, 2))
    for i in range(n):
        prev = (i - 1) % n
        d_i, d_prev = spec.d[i], spec.d[prev]
        f = d_prev / (d_i + d_prev) * (lam1 * gap[i] + lam2 * gap_rate[i]) - d_i / (d_i + d_prev) * (
            lam1 * gap[prev] + lam2 * gap_rate[prev]
        )
        e = -mu * (rho[i] - spec.R[i]) * rho[i] ** sigma - spec.omega * (spec.omega - 1)
        gamma = spec.omega + f
        controls[i] = (
            np.array([[e, -gamma], [gamma, e]]) @ rel_p[i]
            + np.array([[-1.0, -1.0], [1.0, -1.0]]) @ rel_v[i]
            + target_acceleration
        )
    return controls


def rotation(angle):
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
