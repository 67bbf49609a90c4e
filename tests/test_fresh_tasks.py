"""Fresh formations (``--task fresh:K[:S]``): reproducible, admissible, outside the suite."""

import math

import numpy as np
import pytest

from eval.suite import DEFAULT_SUITE, FRESH_AGENT_RANGE, TASKS, UnknownTaskError, fresh_tasks, resolve_tasks


def test_fresh_tasks_are_reproducible_from_their_seed_and_differ_between_seeds():
    first, again, other = fresh_tasks(6, 3), fresh_tasks(6, 3), fresh_tasks(6, 4)
    for a, b in zip(first, again):
        assert a.task_id == b.task_id
        np.testing.assert_array_equal(a.spec.R, b.spec.R)
        np.testing.assert_array_equal(a.initial_states()[0], b.initial_states()[0])
    assert all(not np.array_equal(a.spec.d, b.spec.d) for a, b in zip(first, other) if a.num_agents == b.num_agents)
    # Task K's formation does not depend on how many are asked for.
    np.testing.assert_array_equal(fresh_tasks(2, 3)[1].spec.d, first[1].spec.d)


def test_fresh_formations_are_admissible_irregular_and_not_the_suites():
    tasks = fresh_tasks(40, 0)
    low, high = FRESH_AGENT_RANGE
    counts = [task.num_agents for task in tasks]
    assert min(counts) >= low and max(counts) <= high and len(set(counts)) > 10
    suite_formations = {tuple(np.round(TASKS[t].spec.d, 6)) for t in DEFAULT_SUITE}
    for task in tasks:
        gaps = np.asarray(task.spec.d)
        assert gaps.sum() == pytest.approx(2 * math.pi, abs=1e-9)
        assert tuple(np.round(gaps, 6)) not in suite_formations
        assert task.family == "fresh" and task.task_id.endswith("-v1")
    assert max(np.ptp(task.spec.R) for task in tasks) > 1.5
    assert max(np.max(task.spec.d) / np.min(task.spec.d) for task in tasks) > 3.0
    assert {task.config["target"] for task in tasks} == {"static", "circle", "figure-eight", "constant-velocity"}


def test_resolve_tasks_reads_fresh_entries_beside_task_ids():
    tasks = resolve_tasks(["paper-1-v1,fresh:3:7"])
    assert [task.task_id for task in tasks[1:]] == [task.task_id for task in fresh_tasks(3, 7)]
    assert tasks[0].task_id == "paper-1-v1"
    assert resolve_tasks(["fresh:2"])[1].task_id == fresh_tasks(2, 0)[1].task_id


@pytest.mark.parametrize(
    "entry, message",
    [
        ("fresh:x", "fresh tasks are written fresh:K[:S] (K formations of seed S, default 0), got 'fresh:x'"),
        ("fresh:2:3:4", "fresh tasks are written fresh:K[:S] (K formations of seed S, default 0), got 'fresh:2:3:4'"),
        ("fresh:0", "fresh tasks: the count K of fresh:K[:S] must be an integer >= 1, got 0"),
    ],
)
def test_bad_fresh_entries_are_refused_by_name(entry, message):
    with pytest.raises(UnknownTaskError) as error:
        resolve_tasks([entry])
    assert str(error.value) == message
