"""Paper-style plots (matplotlib, PNG) and animations (GIF; MP4 with ffmpeg).

* :func:`plot_episode` — the panels of the paper's Fig. 2 for one episode: trajectories in
  the plane; each agent's distance to the target; the differences between the current and
  desired neighbour gaps; the distances between all pairs of agents.
* :func:`plot_error_curves` — the formation error over time of each policy, mean over the
  task's starts with a 95% bootstrap band, against the expert's.
* :func:`animate_episode` — the plane panel as an animation.

:func:`policy_styles` gives each policy of a run its own colour and line style; the CLI
computes it once per run from the run's policy list and passes it to every plot, so a
policy looks the same in every figure. Times are in the simulation's time units (the
control period ``dt`` is one step of them).

:class:`PlotDrawer` draws :class:`PlotJob` s (one file each: :func:`episode_job`,
:func:`error_curves_job`, :func:`animation_job`) in worker processes while the caller goes
on, for example with the next task's rollouts; the files and their bytes are the same as
drawing them one after another in this process (``workers=0``).

:func:`plot_episode` and :func:`plot_error_curves` draw into a figure each that they keep
between calls (outside pyplot), cleared of the last plot: the same image as a fresh
figure, for a third less drawing time. :func:`episode_figure` and
:func:`error_curves_figure` return fresh pyplot figures.

Every file is written to a temporary name in the target folder and moved into place.
Importing this module leaves matplotlib's backend as the program set it; the figures are
drawn off screen and saved, so a non-interactive backend (``MPLBACKEND=Agg``) suits scripts
and servers without a display.
"""

from __future__ import annotations

import functools
import os
import shutil
from typing import Any, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from eval.rollout import Trajectory
from eval.scores import policy_seed
from formation_marl.io import atomic_write
from formation_marl.metrics import formation_errors, pair_distances
from formation_marl.spec import FormationSpec

__all__ = [
    "PolicyStyle",
    "policy_styles",
    "episode_figure",
    "plot_episode",
    "error_curves_figure",
    "plot_error_curves",
    "animate_episode",
    "bootstrap_mean_band",
    "TIME_LABEL",
]

# Above this many agents, per-agent and per-pair lines turn into quantile bands.
MAX_LINES_AGENTS = 12
# The references keep their colours in every run; other policies take PALETTE's colours in order.
POLICY_COLORS = {"expert": "black", "zero": "tab:orange", "random": "tab:red"}
# tab10 without its grey, which the tolerance and reference lines use.
PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
# Once the colours are used up, the palette is reused with the next line style. "--" is left
# out: the error curves draw each policy's median dashed.
LINE_STYLES = ("-", "-.", ":", (0, (5, 1, 1, 1, 1, 1)))
TIME_LABEL = "time (time units)"
PNG_DPI = 100
EPISODE_FIGSIZE = (11, 8.5)
ERROR_CURVES_FIGSIZE = (8, 4.5)
# Titles at a fixed height over their axes (no axes here has ticks on top): matplotlib then
# skips measuring every tick label at each draw to place them.
TITLE_Y = 1.0


class PolicyStyle(NamedTuple):
    """How one policy is drawn: a matplotlib colour and line style."""

    color: str
    linestyle: Any


def policy_styles(policies: Sequence[str]) -> Dict[str, PolicyStyle]:
    """A distinct (colour, line style) per policy, in the order of ``policies``.

    ``expert``, ``zero`` and ``random`` keep :data:`POLICY_COLORS`; the other policies take
    the :data:`PALETTE` colours those leave free, in order, all solid; then the whole palette
    again with each further line style of :data:`LINE_STYLES`. Pairs are distinct for up to
    ``len(PALETTE) * len(LINE_STYLES)`` policies (36), then repeat.
    """
    names = list(dict.fromkeys(policies))
    fixed = {name: POLICY_COLORS[name] for name in names if name in POLICY_COLORS}
    free = [color for color in PALETTE if color not in fixed.values()]
    styles: Dict[str, PolicyStyle] = {}
    index = 0
    for name in names:
        if name in fixed:
            styles[name] = PolicyStyle(fixed[name], LINE_STYLES[0])
            continue
        if index < len(free):
            styles[name] = PolicyStyle(free[index], LINE_STYLES[0])
        else:
            later = index - len(free)
            round_, position = divmod(later, len(PALETTE))
            styles[name] = PolicyStyle(PALETTE[position], LINE_STYLES[1 + round_ % (len(LINE_STYLES) - 1)])
        index += 1
    return styles


def _write_png(figure: Figure, path: str) -> None:
    # zlib level 1 rather than 6: a tenth of the drawing time, files a few percent larger.
    figure.savefig(path, dpi=PNG_DPI, format="png", pil_kwargs={"compress_level": 1})


def _save(figure: plt.Figure, path: str) -> str:
    try:
        return atomic_write(path, functools.partial(_write_png, figure))
    finally:
        plt.close(figure)


def _agent_colors(num_agents: int) -> np.ndarray:
    return plt.get_cmap("tab10" if num_agents <= 10 else "viridis")(
        np.arange(num_agents) % 10 if num_agents <= 10 else np.linspace(0, 1, num_agents)
    )


def _band(axes: plt.Axes, times: np.ndarray, values: np.ndarray, color: str, label: str) -> None:
    """Median line and 5-95% / min-max bands of ``values`` (T, M) over its columns."""
    # np.percentile is several times faster than np.nanpercentile; a NaN (if any) needs the latter.
    percentile = np.nanpercentile if np.isnan(values).any() else np.percentile
    low, q05, median, q95, high = percentile(values, [0, 5, 50, 95, 100], axis=1)
    axes.fill_between(times, low, high, color=color, alpha=0.12, linewidth=0)
    axes.fill_between(times, q05, q95, color=color, alpha=0.3, linewidth=0)
    axes.plot(times, median, color=color, linewidth=1.2, label=label)


# The figures plot_episode and plot_error_curves draw into, kept between calls (one each per
# process, outside pyplot): axes, ticks and text renderer built once, a third of a figure's cost.
_KEPT_FIGURES: Dict[str, Figure] = {}


def _kept_figure(name: str, figsize: Tuple[float, float], rows: int, columns: int) -> Figure:
    """The kept figure ``name``, its axes cleared of the last plot (see :func:`_clear_data`)."""
    if name not in _KEPT_FIGURES:
        figure = Figure(figsize=figsize)
        FigureCanvasAgg(figure)
        figure.subplots(rows, columns)
        _KEPT_FIGURES[name] = figure
    figure = _KEPT_FIGURES[name]
    for axes in figure.axes:
        _clear_data(axes)
    return figure


def plot_episode(
    trajectory: Trajectory,
    spec: FormationSpec,
    path: str,
    episode: int = 0,
    title: str = "",
    safety_radius: Optional[float] = None,
) -> str:
    """:func:`episode_figure` written to ``path`` (the same image); returns ``path``.

    Draws into a figure of its own that it keeps for the next call (outside pyplot, so
    ``plt.gcf()`` and ``plt.close("all")`` never see it), clearing the last episode's
    lines, legends and limits first.
    """
    figure = _kept_figure("episode", EPISODE_FIGSIZE, 2, 2)
    _draw_episode(figure, trajectory, spec, episode, title, safety_radius)
    return atomic_write(path, functools.partial(_write_png, figure))


def _clear_data(axes: plt.Axes) -> None:
    """Remove what an episode drew on ``axes`` and forget its data limits and colour cycle, as
    on new axes (the axes, their ticks and their labels stay)."""
    for artist in [*axes.lines, *axes.collections, *axes.patches, *axes.texts]:
        artist.remove()
    if axes.get_legend() is not None:
        axes.get_legend().remove()
    axes.set_prop_cycle(None)
    # New axes are linear while the artists go in; a log axis set afterwards scales alike.
    if axes.get_yscale() != "linear":
        axes.set_yscale("linear")
    axes.ignore_existing_data_limits = True
    axes.set_autoscale_on(True)


def episode_figure(
    trajectory: Trajectory,
    spec: FormationSpec,
    episode: int = 0,
    title: str = "",
    safety_radius: Optional[float] = None,
) -> plt.Figure:
    """The four panels of the paper's Fig. 2 for ``episode`` of ``trajectory``; the caller closes the figure."""
    figure, _ = plt.subplots(2, 2, figsize=EPISODE_FIGSIZE)
    _draw_episode(figure, trajectory, spec, episode, title, safety_radius)
    return figure


def _draw_episode(
    figure: Figure,
    trajectory: Trajectory,
    spec: FormationSpec,
    episode: int,
    title: str,
    safety_radius: Optional[float],
) -> None:
    """:func:`episode_figure`'s panels on the four (empty) axes of ``figure``."""
    positions = trajectory.positions[:, episode]  # (T + 1, N, 2)
    targets = trajectory.target_positions[:, episode]
    times = trajectory.times
    num_agents = spec.num_agents
    errors = formation_errors(
        positions, trajectory.velocities[:, episode], targets, trajectory.target_velocities[:, episode], spec
    )
    distance = errors.radial + spec.R
    colors = _agent_colors(num_agents)
    many = num_agents > MAX_LINES_AGENTS

    plane, radial, gaps, pairs = figure.axes[:4]

    plane.plot(targets[:, 0], targets[:, 1], color="k", linewidth=1.0, linestyle=":", label="target")
    plane.scatter(*targets[-1], marker="*", s=160, color="k", zorder=5)
    for radius in np.unique(spec.R):
        plane.add_patch(plt.Circle(targets[-1], radius, fill=False, linestyle="--", color="0.55", linewidth=0.8))
    # A line stands for the circles in the legend (a patch would show as a dashed box).
    plane.plot([], [], linestyle="--", color="0.55", linewidth=0.8,
               label="desired radius" if np.unique(spec.R).size == 1 else "desired radii")
    line_width = 0.4 if many else 1.0
    for agent in range(num_agents):
        plane.plot(positions[:, agent, 0], positions[:, agent, 1], color=colors[agent], linewidth=line_width, alpha=0.8)
    plane.scatter(positions[0, :, 0], positions[0, :, 1], color=colors, marker="o", s=12 if many else 28,
                  facecolors="none", label="start")
    plane.scatter(positions[-1, :, 0], positions[-1, :, 1], color=colors, marker="o", s=10 if many else 36,
                  zorder=4, label="end")
    plane.set_aspect("equal", adjustable="datalim")
    plane.set_xlabel("x")
    plane.set_ylabel("y")
    plane.set_title("trajectories in the plane", y=TITLE_Y)
    plane.legend(loc="upper right", fontsize=8)

    if many:
        _band(radial, times, distance, "tab:blue", "ρ_i (median, 5-95%, min-max)")
    else:
        for agent in range(num_agents):
            radial.plot(times, distance[:, agent], color=colors[agent], linewidth=1.0, label=f"agent {agent}")
    for radius in np.unique(spec.R):
        radial.axhline(radius, color="0.4", linestyle="--", linewidth=0.8)
    radial.set_xlabel(TIME_LABEL)
    radial.set_ylabel("ρ_i = |p_i − p_0|")
    radial.set_title("distance of each agent to the target (dashed: R_i)", y=TITLE_Y)
    if not many:
        radial.legend(fontsize=7, ncol=2, loc="upper right")

    gap_error = errors.gap
    if many:
        _band(gaps, times, gap_error, "tab:green", "α̂_i − d_i (median, 5-95%, min-max)")
    else:
        for agent in range(num_agents):
            gaps.plot(times, gap_error[:, agent], color=colors[agent], linewidth=1.0,
                      label=f"{agent}→{(agent + 1) % num_agents}")
        gaps.legend(fontsize=7, ncol=2, loc="upper right")
    gaps.axhline(0.0, color="0.4", linewidth=0.8)
    gaps.set_xlabel(TIME_LABEL)
    gaps.set_ylabel("α̂_i − d_i  [rad]")
    winding = int(np.rint(errors.gap_next[-1].sum() / (2 * np.pi)))
    gaps.set_title("current minus desired neighbour gaps" + ("" if winding == 1 else f" (wound: Σα̂ = {winding}·2π)"),
                   y=TITLE_Y)

    distances = pair_distances(positions)  # (T + 1, N(N-1)/2)
    if many:
        _band(pairs, times, distances, "tab:purple", "pair distances (median, 5-95%, min-max)")
    else:
        pairs.plot(times, distances, linewidth=0.8, alpha=0.8)
    pairs.plot(times, distances.min(axis=1), color="k", linewidth=1.4, label="minimum")
    if safety_radius is not None:
        pairs.axhline(safety_radius, color="tab:red", linestyle="--", linewidth=1.0, label=f"safety radius {safety_radius:g}")
    pairs.set_xlabel(TIME_LABEL)
    pairs.set_ylabel("|p_i − p_j|")
    pairs.set_title(f"distances between all pairs of agents (min {distances.min():.3f})", y=TITLE_Y)
    pairs.legend(fontsize=8, loc="upper right")

    figure.suptitle(title)
    # Fixed margins: tight_layout measured every text twice more per figure, half its drawing time.
    figure.subplots_adjust(left=0.075, right=0.985, bottom=0.06, top=0.9 if "\n" in title else 0.92,
                           wspace=0.25, hspace=0.28)


def bootstrap_mean_band(values: np.ndarray, seed: int = 0, resamples: int = 1000) -> np.ndarray:
    """Mean over columns of ``values`` (T, K) and its 95% percentile bootstrap band: ``(3, T)`` = mean, low, high."""
    values = np.asarray(values, dtype=np.float64)
    count = values.shape[1]
    mean = values.mean(axis=1)
    if count < 2:
        return np.stack([mean, mean, mean])
    rng = np.random.default_rng(seed)
    # One set of resampled episode indices for every time step keeps the band cheap and consistent.
    indices = rng.integers(0, count, size=(resamples, count))
    means = values[:, indices].mean(axis=2)  # (T, resamples)
    low, high = np.percentile(means, [2.5, 97.5], axis=1)
    return np.stack([mean, low, high])


def plot_error_curves(
    step_errors: Mapping[str, np.ndarray],
    dt: float,
    path: str,
    title: str = "",
    tolerance: Optional[float] = None,
    seed: int = 0,
    styles: Optional[Mapping[str, PolicyStyle]] = None,
) -> str:
    """:func:`error_curves_figure` written to ``path`` (the same image, drawn into a kept
    figure as :func:`plot_episode` does); returns ``path``."""
    styles = _checked_styles(step_errors, styles)
    figure = _kept_figure("error curves", ERROR_CURVES_FIGSIZE, 1, 1)
    _draw_error_curves(figure, step_errors, dt, title, tolerance, seed, styles)
    return atomic_write(path, functools.partial(_write_png, figure))


def _checked_styles(
    step_errors: Mapping[str, np.ndarray], styles: Optional[Mapping[str, PolicyStyle]]
) -> Mapping[str, PolicyStyle]:
    styles = policy_styles(list(step_errors)) if styles is None else styles
    missing = [name for name in step_errors if name not in styles]
    if missing:
        raise ValueError(f"styles has no entry for policies {missing}; it covers {sorted(styles)}")
    return styles


def error_curves_figure(
    step_errors: Mapping[str, np.ndarray],
    dt: float,
    title: str = "",
    tolerance: Optional[float] = None,
    seed: int = 0,
    styles: Optional[Mapping[str, PolicyStyle]] = None,
) -> plt.Figure:
    """Formation error over time, one mean curve with a 95% bootstrap band per policy.

    Args:
        step_errors: policy name → ``(T + 1, K)`` formation error per step and start.
        dt: control period; tolerance: drawn as a dashed line when given.
        seed: with each policy's name, seeds that policy's band (:func:`eval.scores.policy_seed`),
            so a band does not depend on the other policies of the plot.
        styles: policy name → style, covering every policy of ``step_errors``; default
            :func:`policy_styles` of ``step_errors``' names. Pass one mapping for every plot of
            a run to draw each policy alike in all of them.

    Returns:
        the figure; the caller closes it.
    """
    styles = _checked_styles(step_errors, styles)
    figure, _ = plt.subplots(1, 1, figsize=ERROR_CURVES_FIGSIZE)
    _draw_error_curves(figure, step_errors, dt, title, tolerance, seed, styles)
    return figure


def _draw_error_curves(
    figure: Figure,
    step_errors: Mapping[str, np.ndarray],
    dt: float,
    title: str,
    tolerance: Optional[float],
    seed: int,
    styles: Mapping[str, PolicyStyle],
) -> None:
    """:func:`error_curves_figure`'s curves on the (empty) axes of ``figure``."""
    axes = figure.axes[0]
    for name, errors in step_errors.items():
        times = np.arange(errors.shape[0]) * dt
        mean, low, high = bootstrap_mean_band(errors, seed=policy_seed(seed, name))
        color, linestyle = styles[name]
        axes.fill_between(times, np.maximum(low, 1e-6), np.maximum(high, 1e-6), color=color, alpha=0.2, linewidth=0)
        axes.plot(times, np.maximum(mean, 1e-6), color=color, linestyle=linestyle,
                  linewidth=2.0 if name == "expert" else 1.4, label=f"{name} ({errors.shape[1]} starts)")
        # The median shows the typical start; the mean is pulled up by the few wound ones.
        axes.plot(times, np.maximum(np.median(errors, axis=1), 1e-6), color=color, linewidth=0.9, linestyle="--")
    if tolerance is not None:
        axes.axhline(tolerance, color="0.4", linestyle="--", linewidth=0.8, label=f"tolerance {tolerance:g}")
    axes.set_yscale("log")
    axes.set_xlabel(TIME_LABEL)
    axes.set_ylabel("formation error E (mean, 95% CI; dashed: median)")
    axes.set_title(title or "formation error over time", fontsize=10, y=TITLE_Y)
    axes.grid(True, which="major", alpha=0.3)
    axes.legend(fontsize=8, loc="best")
    figure.subplots_adjust(left=0.1, right=0.98, bottom=0.11, top=0.88 if "\n" in title else 0.92)


def animate_episode(
    trajectory: Trajectory,
    spec: FormationSpec,
    path: str,
    episode: int = 0,
    max_frames: int = 60,
    fps: int = 15,
    trail_steps: int = 80,
) -> List[str]:
    """The plane panel of ``episode`` as ``path`` (``.gif``), plus an ``.mp4`` next to it when ffmpeg exists.

    ``max_frames`` frames evenly spaced over the episode; each agent trails its last
    ``trail_steps`` recorded positions.

    Returns:
        the written paths.
    """
    from matplotlib import animation

    positions = trajectory.positions[:, episode]
    targets = trajectory.target_positions[:, episode]
    times = trajectory.times
    frames = np.unique(np.linspace(0, positions.shape[0] - 1, min(max_frames, positions.shape[0])).astype(int))
    colors = _agent_colors(spec.num_agents)
    relative = positions - targets[:, None, :]
    extent = float(max(2.0 * spec.R.max(), np.abs(relative[frames[len(frames) // 4]:]).max() * 1.05))

    figure, axes = plt.subplots(figsize=(4.5, 4.5), dpi=80)
    circles = [plt.Circle((0, 0), radius, fill=False, linestyle="--", color="0.6") for radius in np.unique(spec.R)]
    for circle in circles:
        axes.add_patch(circle)
    trails = [axes.plot([], [], color=colors[agent], linewidth=0.8)[0] for agent in range(spec.num_agents)]
    dots = axes.scatter(positions[0, :, 0], positions[0, :, 1], color=colors, s=25, zorder=3)
    star = axes.scatter([targets[0, 0]], [targets[0, 1]], marker="*", color="k", s=120, zorder=4)
    axes.set_aspect("equal")
    label = axes.set_title("")

    def draw(frame: int):
        center = targets[frame]
        start = max(0, frame - trail_steps)
        for agent, line in enumerate(trails):
            line.set_data(positions[start : frame + 1, agent, 0], positions[start : frame + 1, agent, 1])
        dots.set_offsets(positions[frame])
        star.set_offsets(center[None])
        for circle in circles:
            circle.center = tuple(center)
        axes.set_xlim(center[0] - extent, center[0] + extent)
        axes.set_ylim(center[1] - extent, center[1] + extent)
        label.set_text(f"t = {times[frame]:.1f}")
        return [*trails, dots, star, label]

    movie = animation.FuncAnimation(figure, draw, frames=frames, blit=False)
    written = []
    targets_and_writers = [(path, animation.PillowWriter(fps=fps))]
    if shutil.which("ffmpeg"):
        targets_and_writers.append((os.path.splitext(path)[0] + ".mp4", animation.FFMpegWriter(fps=fps)))
    try:
        for output, writer in targets_and_writers:
            atomic_write(output, lambda temporary, writer=writer: movie.save(temporary, writer=writer))
            written.append(output)
    finally:
        plt.close(figure)
    return written
