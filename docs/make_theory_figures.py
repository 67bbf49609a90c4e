"""Make the figures and numbers of docs/theory.md.

    python docs/make_theory_figures.py            # both figures + the random-start table
    python docs/make_theory_figures.py --quick    # fewer dt values, shorter runs

Writes docs/figures/steady_error_vs_dt.png and docs/figures/convergence_rates.png and
prints every number quoted in docs/theory.md.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import formation_marl as fm  # noqa: E402
from baselines import LimitCycleExpert  # noqa: E402
from formation_marl import theory  # noqa: E402

FIGURES = ROOT / "docs" / "figures"


def plain(env):
    return LimitCycleExpert(env)


def predictive(env):
    return LimitCycleExpert(env, predictive=True)


def steady_error_figure(dts: np.ndarray, warmup_time: float, measure_time: float) -> None:
    """Steady radial error against dt, plain vs predictive, paper-2 (moving figure eight)."""
    settings = dict(task="paper-2", num_envs=4, warmup_time=warmup_time, measure_time=measure_time, start="formation")
    rows = []
    for dt in dts:
        plain_result = theory.steady_radial_error(plain, float(dt), **settings)
        predictive_result = theory.steady_radial_error(predictive, float(dt), **settings)
        rows.append((dt, plain_result.rms, predictive_result.rms))
        print(
            f"dt={dt:<7g} plain rms {plain_result.rms:.3e}  predictive rms {predictive_result.rms:.3e}  "
            f"ratio {plain_result.rms / predictive_result.rms:.1f}  (kept {plain_result.kept}/{predictive_result.kept})"
        )
    table = np.array(rows)
    # Slopes over dt <= 0.1, the asymptotic range (at 0.2 the plain loop is far from it).
    fit = table[:, 0] <= 0.1 + 1e-12
    plain_slope = np.polyfit(np.log(table[fit, 0]), np.log(table[fit, 1]), 1)[0]
    predictive_slope = np.polyfit(np.log(table[fit, 0]), np.log(table[fit, 2]), 1)[0]
    print(f"log-log slopes over dt <= 0.1: plain {plain_slope:.2f}, predictive {predictive_slope:.2f}")
    figure, axes = plt.subplots(figsize=(5.5, 4.0))
    axes.loglog(table[:, 0], table[:, 1], "o-", label=f"plain expert (slope {plain_slope:.2f})")
    axes.loglog(table[:, 0], table[:, 2], "s-", label=f"predictive expert (slope {predictive_slope:.2f})")
    axes.set_xticks(table[:, 0], [f"{dt:g}" for dt in table[:, 0]])
    axes.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    axes.set_xlabel("control period dt")
    axes.set_ylabel("steady RMS radial error |ρ - R|")
    axes.set_title("paper-2 (Ω = 1, figure-eight target)")
    axes.grid(True, which="both", alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(FIGURES / "steady_error_vs_dt.png", dpi=120)
    plt.close(figure)


def random_start_table(num_envs: int, warmup_time: float) -> None:
    """The headline number: dt = 0.1, paper-2, seeded random starts, wound envs left out."""
    settings = dict(task="paper-2", num_envs=num_envs, seed=0, warmup_time=warmup_time, measure_time=10.0)
    for name, make in (("plain", plain), ("predictive", predictive)):
        result = theory.steady_radial_error(make, 0.1, **settings)
        print(
            f"random starts, dt=0.1, {name:>10}: rms {result.rms:.3e}, max {result.max_abs:.3e}, "
            f"kept {result.kept}/{result.num_envs}, wound {result.wound}, other {result.other}"
        )


def convergence_figure(duration: float) -> None:
    """Predicted (reduced models, full linearisation) vs measured decay rates."""
    names = ["paper-1", "paper-2", "paper-3"]
    columns = {"gap model Φ(d)": [], "single agent (cubic)": [], "full linearisation": [], "measured": []}
    for name in names:
        spec = fm.FORMATION_PRESETS[name]
        columns["gap model Φ(d)"].append(theory.layout_decay_rate(spec.d))
        columns["single agent (cubic)"].append(
            min(-np.roots(theory.single_agent_characteristic_polynomial(r, spec.omega)).real.max() for r in spec.R)
        )
        columns["full linearisation"].append(theory.decay_rate(np.linalg.eigvals(theory.formation_jacobian(spec))))
        columns["measured"].append(theory.measured_decay_rate(spec, duration=duration, floor=1e-10))
        print(name, " ".join(f"{key}: {values[-1]:.4f}" for key, values in columns.items()))
    figure, axes = plt.subplots(figsize=(6.5, 4.0))
    width = 0.2
    positions = np.arange(len(names))
    for index, (label, values) in enumerate(columns.items()):
        axes.bar(positions + (index - 1.5) * width, values, width, label=label)
    axes.set_xticks(positions, names)
    axes.set_ylabel("slowest decay rate (1/time)")
    axes.set_title("Predicted vs measured local convergence rates (λ1=λ2=μ=1, σ=-1)")
    axes.legend(fontsize=8)
    axes.grid(True, axis="y", alpha=0.3)
    figure.tight_layout()
    figure.savefig(FIGURES / "convergence_rates.png", dpi=120)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer dt values and shorter runs")
    args = parser.parse_args()
    FIGURES.mkdir(parents=True, exist_ok=True)
    start = time.time()
    if args.quick:
        steady_error_figure(np.array([0.025, 0.05, 0.1]), warmup_time=20.0, measure_time=5.0)
        random_start_table(16, warmup_time=60.0)
        convergence_figure(duration=50.0)
    else:
        steady_error_figure(np.array([0.0125, 0.025, 0.05, 0.1, 0.2]), warmup_time=30.0, measure_time=10.0)
        random_start_table(64, warmup_time=60.0)
        convergence_figure(duration=90.0)
    print(f"done in {time.time() - start:.0f} s; figures in {FIGURES}")


if __name__ == "__main__":
    main()
