"""Soak: many agent-steps of random, bound-saturating and expert actions through the batched
simulator with auto-reset. Every step: nothing non-finite, ``terminated`` exactly when an
agent is beyond ``bound`` (from the last observation of the finished episode), ``truncated``
exactly at ``max_steps`` (against an independent step counter); and memory stays flat.

``python -m pytest -m slow tests/test_soak.py -s`` runs the 10⁶ agent-step soak and prints
its rate and memory figures (docs/reliability.md); the default suite runs 10⁵.
"""

from __future__ import annotations

import dataclasses
import gc
import resource
import time
import tracemalloc
from typing import Dict, Optional

import numpy as np
import pytest

import formation_marl as fm
from baselines import LimitCycleExpert
from formation_marl.config import EnvConfig

HAS_BACKENDS = "backend" in {f.name for f in dataclasses.fields(EnvConfig)}
NUM_AGENTS = 8
BOUND = 6.0
MAX_STEPS = 120
# Live Python allocations may grow during warm-up (on the numba path by about 100 KiB over the
# first ~1000 steps, then flat) but not over the second half of the steps after it: a leak of
# one 200-byte object per step over the >= 150 steps measured exceeds TRACED_GROWTH_LIMIT.
TRACED_GROWTH_LIMIT = 24 * 1024
RSS_GROWTH_LIMIT = 32 * 1024 * 1024


def max_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # kilobytes on Linux


def traced_memory() -> int:
    """Bytes traced by ``tracemalloc`` after a full collection. The collection also empties
    the interpreter's free lists (of tuples, floats, ...), bounded caches that fill over
    thousands of steps and would otherwise read as growth (up to 2,000 tuples of each size)."""
    gc.collect()
    return tracemalloc.get_traced_memory()[0]


def soak(
    agent_steps: int, num_envs: int, seed: int, warm_up: int, backend: Optional[str] = None, check_memory: bool = True
) -> Dict[str, float]:
    """Run ``agent_steps`` agent-steps, assert the per-step properties, return measured figures.

    Memory is measured after ``warm_up`` steps; growth is bounded over the second half of the rest.

    Env groups: a quarter random uniform actions beyond the box (clipped), a quarter ±max
    (bound-saturating), a quarter always pushing outward at max (terminate fast), a quarter
    the expert (truncate at ``max_steps``)."""
    config = dict(formation=fm.FormationSpec.regular_polygon(NUM_AGENTS, radius=1.5, omega=0.5), target="circle",
                  bound=BOUND, spawn_radius=(0.5, 3.0), max_steps=MAX_STEPS, dt=0.05, reward="team")
    if backend is not None:
        config["backend"] = backend
    env = fm.batched_env(num_envs, **config)
    layout = env.layout
    limit = env.config.max_acceleration
    expert = LimitCycleExpert(env)
    rng = np.random.default_rng(seed)
    groups = np.arange(num_envs) % 4
    steps = agent_steps // (num_envs * NUM_AGENTS)
    assert steps - warm_up >= 300, "too few steps after warm-up to measure memory"
    half = warm_up + (steps - warm_up) // 2
    observations, _ = env.reset(seed=seed)
    episode_steps = np.zeros(num_envs, dtype=np.int64)
    counts = {"terminated": 0, "truncated": 0}
    tracemalloc.start()
    started = time.perf_counter()
    for step in range(steps):
        if step == warm_up:
            traced_after_warm_up = traced_memory()
            rss_after_warm_up = max_rss_bytes()
            warm_started = time.perf_counter()
        if step == half:
            traced_at_half = traced_memory()
        actions = rng.uniform(-1.5 * limit, 1.5 * limit, size=(num_envs, NUM_AGENTS, 2))
        actions[groups == 1] = limit * rng.choice([-1.0, 1.0], size=actions[groups == 1].shape)
        actions[groups == 2] = (limit, 0.0)  # Frenet radial: straight out
        actions[groups == 3] = expert.act(observations[groups == 3])
        observations, rewards, terminated, truncated, infos = env.step(actions)
        episode_steps += 1

        assert np.isfinite(observations).all() and np.isfinite(rewards).all()
        for key in ("radial_error", "gap_error", "prev_gap_error", "rate_error", "speed_error"):
            assert np.isfinite(infos[key]).all(), key
        assert not infos["non_finite"].any()
        done = terminated | truncated
        last = observations
        if done.any():
            last = np.where(done[:, None, None], infos["final_observation"], observations)
            assert np.isfinite(infos["final_observation"]).all()
        beyond = layout.get(last, "target_distance") > BOUND
        np.testing.assert_array_equal(infos["out_of_bounds"], beyond)
        np.testing.assert_array_equal(terminated, beyond.any(axis=1))
        np.testing.assert_array_equal(truncated, (episode_steps == MAX_STEPS) & ~terminated)
        assert (episode_steps <= MAX_STEPS).all()
        counts["terminated"] += int(terminated.sum())
        counts["truncated"] += int(truncated.sum())
        episode_steps[done] = 0
        np.testing.assert_array_equal(env.steps, episode_steps)
    elapsed = time.perf_counter() - started
    traced_end = traced_memory()
    tracemalloc.stop()
    # Every group ends episodes: terminations from the outward pushers, truncations from the expert.
    assert counts["terminated"] > 0 and counts["truncated"] > 0
    figures = {
        "agent_steps": float(steps * num_envs * NUM_AGENTS),
        "agent_steps_per_second": steps * num_envs * NUM_AGENTS / elapsed,
        "agent_steps_per_second_after_warm_up": (steps - warm_up) * num_envs * NUM_AGENTS
        / (time.perf_counter() - warm_started),
        "steps": float(steps),
        "warm_up_steps": float(warm_up),
        "traced_growth_after_warm_up_bytes": float(traced_end - traced_after_warm_up),
        "traced_growth_second_half_bytes": float(traced_end - traced_at_half),
        "max_rss_growth_bytes": float(max_rss_bytes() - rss_after_warm_up),
        "terminated": float(counts["terminated"]),
        "truncated": float(counts["truncated"]),
    }
    print("\nsoak", backend or "default", {key: round(value, 1) for key, value in figures.items()})
    if check_memory:
        assert figures["traced_growth_second_half_bytes"] < TRACED_GROWTH_LIMIT
        assert figures["max_rss_growth_bytes"] < RSS_GROWTH_LIMIT
    return figures


def test_short_soak_keeps_flags_exact_values_finite_and_memory_flat():
    # The numpy path's memory is flat from the first steps; the numba path needs ~1000 steps of
    # warm-up (the slow soak measures it), so here it is checked for flags and values only.
    soak(agent_steps=10**5 // 2, num_envs=16, seed=0, warm_up=20, backend="numpy" if HAS_BACKENDS else None)
    if HAS_BACKENDS:
        soak(agent_steps=10**5 // 2, num_envs=16, seed=1, warm_up=20, backend="numba", check_memory=False)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["numpy", "numba"] if HAS_BACKENDS else [None])
def test_soak_one_million_agent_steps(backend):
    soak(agent_steps=10**6, num_envs=48, seed=1, warm_up=1000, backend=backend)
