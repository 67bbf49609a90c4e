"""Plot files drawn as jobs, in worker processes beside the rollouts (``formation-marl eval``).

A :class:`PlotJob` names one file and the module-level drawing function of :mod:`eval.plots`
that writes it, so it can be sent to a worker; :class:`PlotDrawer` runs jobs in a pool of
worker processes (or in this process with 0 workers) and :class:`PlotError` names the file a
worker could not write.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Callable, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from eval import plots
from eval.plots import PolicyStyle
from eval.rollout import Trajectory
from formation_marl.spec import FormationSpec

__all__ = ["PlotJob", "episode_job", "error_curves_job", "animation_job", "PlotDrawer", "PlotError",
           "default_plot_workers", "MAX_PLOT_WORKERS"]

# Each worker holds its own matplotlib (about 100 MB); more than this many rarely pays on a laptop.
MAX_PLOT_WORKERS = 8
class PlotJob(NamedTuple):
    """One file to draw: ``draw(**arguments)`` writes ``path`` and returns the written path
    (or a list of them). ``draw`` is a module-level function, so a job can be sent to a
    worker process."""

    path: str
    draw: Callable[..., Any]
    arguments: Mapping[str, Any]


def _one_episode(trajectory: Trajectory, episode: int) -> Trajectory:
    """``trajectory`` cut down to ``episode`` (as episode 0), so a job carries one episode's records."""
    keep = slice(episode, episode + 1)
    return trajectory._replace(
        positions=trajectory.positions[:, keep],
        velocities=trajectory.velocities[:, keep],
        target_positions=trajectory.target_positions[:, keep],
        target_velocities=trajectory.target_velocities[:, keep],
        actions=trajectory.actions[:, keep],
        alive=trajectory.alive[:, keep],
        rewards=None if trajectory.rewards is None else trajectory.rewards[:, keep],
    )


def episode_job(trajectory: Trajectory, spec: FormationSpec, path: str, episode: int = 0, **options: Any) -> PlotJob:
    """A job for :func:`eval.plots.plot_episode` of ``episode`` of ``trajectory`` (the job carries
    that episode alone); ``options`` are its keyword options (``title``, ``safety_radius``)."""
    arguments = dict(trajectory=_one_episode(trajectory, episode), spec=spec, path=path, **options)
    return PlotJob(path, plots.plot_episode, arguments)


def error_curves_job(step_errors: Mapping[str, np.ndarray], dt: float, path: str,
                     styles: Optional[Mapping[str, PolicyStyle]] = None, **options: Any) -> PlotJob:
    """A job for :func:`eval.plots.plot_error_curves` of these curves; ``options`` are its
    keyword options (``title``, ``tolerance``, ``seed``)."""
    arguments = dict(step_errors=dict(step_errors), dt=dt, path=path,
                     styles=None if styles is None else dict(styles), **options)  # fmt: skip
    return PlotJob(path, plots.plot_error_curves, arguments)


def animation_job(trajectory: Trajectory, spec: FormationSpec, path: str, episode: int = 0) -> PlotJob:
    """A job for :func:`eval.plots.animate_episode` of ``episode`` of ``trajectory`` (the GIF, and an MP4 with ffmpeg)."""
    return PlotJob(path, plots.animate_episode, dict(trajectory=_one_episode(trajectory, episode), spec=spec, path=path))


class PlotError(RuntimeError):
    """Some plots could not be drawn.

    Attributes:
        failures: ``(path, exception)`` of each failed job, in submission order; the
            exception of a worker carries the worker's traceback as its ``__cause__``.
        written: the paths the other jobs wrote, in submission order.
    """

    def __init__(self, failures: Sequence[Tuple[str, BaseException]], written: Sequence[str]) -> None:
        path, error = failures[0]
        more = f" (and {len(failures) - 1} more plot(s))" if len(failures) > 1 else ""
        super().__init__(f"could not draw {path}: {type(error).__name__}: {error}{more}")
        self.failures = list(failures)
        self.written = list(written)


def default_plot_workers() -> int:
    """The CPUs this process may run on, at most :data:`MAX_PLOT_WORKERS`."""
    available = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(MAX_PLOT_WORKERS, available))


def _draw(job: PlotJob) -> List[str]:
    written = job.draw(**job.arguments)
    return [written] if isinstance(written, str) else list(written)


def _worker_context() -> multiprocessing.context.BaseContext:
    """A fork server where there is one, else spawn: workers start from a fresh process that
    has imported the main script and this module, never as forks of a caller that runs numba
    or torch threads."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    # Imported once in the server rather than in every worker (matplotlib takes seconds). The
    # main script too: a worker would otherwise run it again (only its imports, being guarded).
    context.set_forkserver_preload(["__main__", __name__])
    return context


class PlotDrawer:
    """Draws :class:`PlotJob` s in ``workers`` processes, or in this process when ``workers`` is 0.

    ``submit`` returns at once; :meth:`finish` waits for every job and returns the written
    paths in submission order, so the list does not depend on which worker was faster.
    Use it as a context manager: leaving the block shuts the workers down (waiting for
    the running jobs, dropping the queued ones if the block raised)::

        with PlotDrawer(workers=2) as drawer:
            drawer.submit(episode_job(...))
            written = drawer.finish()
    """

    def __init__(self, workers: int) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
            raise ValueError(f"PlotDrawer.workers must be an integer >= 0, got {workers!r}")
        self.workers = workers
        self._submitted: List[Tuple[PlotJob, Future]] = []
        self._executor = None
        self._warm_up = None
        if workers:
            self._executor = ProcessPoolExecutor(workers, mp_context=_worker_context())
            # The first worker starts once the fork server has imported matplotlib (seconds): a
            # thread waits for that, so the caller's rollouts go on meanwhile.
            self._warm_up = threading.Thread(target=self._executor.submit, args=(os.getpid,), daemon=True)
            self._warm_up.start()

    def submit(self, job: PlotJob) -> None:
        """Queue ``job`` (with ``workers=0``, draw it now); a failure is reported by :meth:`finish`."""
        future: Future = Future()
        try:
            if self._executor is not None:
                future = self._executor.submit(_draw, job)
            else:
                future.set_result(_draw(job))
        except Exception as error:  # reported with the path by finish(), as a worker's would be
            future.set_exception(error)
        self._submitted.append((job, future))

    @property
    def pending(self) -> int:
        """Jobs submitted and not yet collected by :meth:`finish`."""
        return len(self._submitted)

    def finish(self, progress: Optional[Callable[[int], None]] = None) -> List[str]:
        """Wait for every submitted job; returns the written paths in submission order.

        ``progress(jobs_done)`` is called as jobs complete, in submission order.

        Raises:
            PlotError: when a job failed (its exception, or a worker that died); the other
                jobs are drawn first, and the error lists what they wrote.
        """
        written: List[str] = []
        failures: List[Tuple[str, BaseException]] = []
        for done, (job, future) in enumerate(self._submitted, start=1):
            try:
                written.extend(future.result())
            except Exception as error:
                failures.append((job.path, error))
            if progress is not None:
                progress(done)
        self._submitted = []
        if failures:
            raise PlotError(failures, written)
        return written

    def close(self, cancel: bool = False) -> None:
        """Stop the workers (``cancel``: drop the jobs not yet started)."""
        if self._warm_up is not None:
            self._warm_up.join()
            self._warm_up = None
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=cancel)
            self._executor = None

    def __enter__(self) -> PlotDrawer:
        return self

    def __exit__(self, error_type, error, traceback) -> None:
        self.close(cancel=error_type is not None)
