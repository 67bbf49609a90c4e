"""``formation-marl analyze``: the paper's theory for one formation.

Prints the eigenvalues of ``L(d)`` and ``Φ(d)``, the single-agent characteristic polynomial
and its Routh-Hurwitz verdict per distinct radius, the full linearisation's decay rate and
the predicted times to shrink errors by ``--factor``; ``--tune`` adds the tuned layout
gains. Exit codes: 0 on success, 2 for bad arguments or an unknown formation.
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional, Sequence

import numpy as np

from formation_marl.controller import ExpertGains
from formation_marl.spec import FORMATION_PRESETS, FormationSpec
from formation_marl.theory import (
    decay_rate,
    formation_jacobian,
    laplacian_eigenvalues,
    layout_decay_rate,
    layout_eigenvalues_closed_form,
    linear_convergence_time,
    routh_hurwitz,
    single_agent_characteristic_polynomial,
    tune_layout_gains,
)

__all__ = ["parse_formation", "run_analyze"]


def parse_formation(text: str) -> FormationSpec:
    """A preset name (``paper-1``, ``paper-2``, ``paper-3``) or ``polygon:N[:R[:Ω]]``.

    Raises:
        ValueError: naming the text when it is neither.
    """
    if not isinstance(text, str):
        raise TypeError(f"formation must be a string, got {text!r}")
    if text in FORMATION_PRESETS:
        return FORMATION_PRESETS[text]
    if text.startswith("polygon:"):
        parts = text.split(":")[1:]
        if not 1 <= len(parts) <= 3:
            raise ValueError(f"formation {text!r}: expected polygon:N[:R[:omega]]")
        try:
            count = int(parts[0])
            radius = float(parts[1]) if len(parts) > 1 else 1.0
            omega = float(parts[2]) if len(parts) > 2 else 0.0
        except ValueError:
            raise ValueError(f"formation {text!r}: expected polygon:N[:R[:omega]] with numbers") from None
        return FormationSpec.regular_polygon(count, radius=radius, omega=omega)
    raise ValueError(
        f"unknown formation {text!r}; expected one of {sorted(FORMATION_PRESETS)} or polygon:N[:R[:omega]]"
    )


def _format_complex(values: np.ndarray) -> str:
    parts = []
    for value in values:
        if abs(value.imag) < 1e-9:
            # Rounding keeps a numerically zero eigenvalue from printing as -0.0000.
            parts.append(f"{round(value.real, 4) + 0.0:+.4f}")
        else:
            parts.append(f"{value.real:+.4f}{value.imag:+.4f}j")
    return "[" + ", ".join(parts) + "]"


def _report(spec: FormationSpec, gains: ExpertGains, factor: float, tune: bool) -> List[str]:
    lines = [
        f"formation {spec.name}: N={spec.num_agents}, Omega={spec.omega:g}",
        f"  R = {np.round(spec.R, 4).tolist()}",
        f"  d = {np.round(spec.d, 4).tolist()}",
        f"gains: lam1={gains.lam1:g} lam2={gains.lam2:g} mu={gains.mu:g} sigma={gains.sigma:g}",
        "",
        "Gap subsystem (paper eq. dynamic:hat_alpha_0matrix):",
        f"  eigenvalues of L(d): {(np.round(laplacian_eigenvalues(spec.d), 4) + 0.0).tolist()}",
        f"  eigenvalues of Phi(d): {_format_complex(layout_eigenvalues_closed_form(spec.d, gains.lam1, gains.lam2))}",
    ]
    gap_rate = layout_decay_rate(spec.d, gains.lam1, gains.lam2)
    lines.append(
        f"  slowest gap decay rate {gap_rate:.4f}; time to shrink gap errors {factor:g}x: "
        f"{linear_convergence_time(gap_rate, factor):.2f}"
    )
    if tune:
        tuned = tune_layout_gains(spec.d)
        lines.append(
            f"  tuned layout gains (bounds [0.05, 5]): lam1={tuned.lam1:.4f} lam2={tuned.lam2:.4f}, "
            f"rate {tuned.decay_rate:.4f}, time {linear_convergence_time(tuned.decay_rate, factor):.2f}"
        )
    lines += ["", "Single agent at its circle (characteristic polynomial, Routh-Hurwitz), per distinct radius:"]
    if spec.omega == 0.0:
        lines.append(
            "  (Omega = 0: the cubic of the Cartesian linearisation; the paper's polar form "
            "(l+1)(l^2+l+mu R^(sigma+1)) is singular at rest)"
        )
    radial_rates = []
    all_stable = True
    for radius in np.unique(np.round(spec.R, 12)):
        coefficients = single_agent_characteristic_polynomial(radius, spec.omega, gains.mu, gains.sigma)
        verdict = routh_hurwitz(coefficients)
        roots = np.roots(coefficients)
        rate = float(-roots.real.max())
        radial_rates.append(rate)
        all_stable &= verdict.stable
        lines.append(
            f"  R={radius:.4f}: coefficients {np.round(coefficients, 4).tolist()}, roots {_format_complex(roots)}, "
            f"Routh first column {np.round(verdict.first_column, 4).tolist()} -> "
            f"{'stable' if verdict.stable else f'UNSTABLE ({verdict.sign_changes} right-half-plane roots)'}; "
            f"decay rate {rate:.4f}, time {linear_convergence_time(rate, factor):.2f}"
        )
    full_rate = decay_rate(np.linalg.eigvals(formation_jacobian(spec, gains)))
    predicted = min([gap_rate] + radial_rates)
    lines += [
        "",
        f"Reduced prediction (min of gap and single-agent rates): rate {predicted:.4f}, "
        f"time to shrink errors {factor:g}x: {linear_convergence_time(predicted, factor):.2f}",
        f"Full linearisation of the N-agent loop (4N states, co-rotating frame): rate {full_rate:.4f}, "
        f"time {linear_convergence_time(full_rate, factor):.2f}",
        f"Verdict: single-agent equilibria {'all locally stable' if all_stable else 'NOT all stable'}; "
        f"full loop {'locally stable' if full_rate > 0 else 'NOT locally stable'}",
    ]
    return lines


def run_analyze(argv: Optional[Sequence[str]] = None) -> int:
    """``formation-marl analyze``: eigenvalues, predicted convergence times and stability
    verdicts of a formation under the paper's law. ``argv`` is the argument list after
    ``analyze``; returns the exit code (2 for bad arguments or an unknown formation)."""
    parser = argparse.ArgumentParser(
        prog="formation-marl analyze",
        description="Linear stability and predicted convergence of the paper's law for a formation.",
    )
    parser.add_argument("--formation", required=True, help="preset (paper-1, paper-2, paper-3) or polygon:N[:R[:omega]]")
    parser.add_argument("--lam1", type=float, default=1.0, help="layout gain λ1 (default 1)")
    parser.add_argument("--lam2", type=float, default=1.0, help="layout gain λ2 (default 1)")
    parser.add_argument("--mu", type=float, default=1.0, help="radial gain μ (default 1)")
    parser.add_argument("--sigma", type=float, default=-1.0, help="radial exponent σ (default -1)")
    parser.add_argument("--factor", type=float, default=100.0, help="error shrink factor for convergence times (default 100)")
    parser.add_argument("--tune", action="store_true", help="also tune λ1, λ2 for the fastest gap decay")
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exit_request:
        return int(exit_request.code or 0)
    try:
        spec = parse_formation(args.formation)
        gains = ExpertGains(lam1=args.lam1, lam2=args.lam2, mu=args.mu, sigma=args.sigma)
        linear_convergence_time(1.0, args.factor)
        lines = _report(spec, gains, args.factor, args.tune)
    except (ValueError, TypeError) as error:
        print(f"formation-marl analyze: error: {error}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(run_analyze())
