"""The gain-fitted laws as built-in policies: ``fitted-law`` and ``fitted-law-alternating`` are the
predictive law with their gains, and score exactly as the zero-correction residual files that
``formation-marl train gains`` writes for those gains."""

import numpy as np
import pytest
import torch

from baselines.checkpoints import save_mlp_checkpoint
from baselines.networks import build_mlp
from eval.policies import BUILTIN_REGISTRY, FITTED_LAWS, make_policy
from eval.scores import evaluate_policy
from eval.suite import get_task


def zero_correction_file(path, gains, dt):
    """A fitted law as ``train gains`` exports it: a residual checkpoint whose correction is zero."""
    network = build_mlp(23, [1], "tanh")
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.zero_()
    expert_gains = {name: getattr(gains, name) for name in ("lam1", "lam2", "mu", "sigma")}
    save_mlp_checkpoint(str(path), network, 23, [1],
                        residual={"gate_scale": 1.0, "expert_gains": expert_gains, "law": "predictive-expert", "dt": dt})
    return str(path)


def test_the_fitted_laws_hold_the_gains_of_their_fits():
    assert {name: (g.lam1, g.lam2, g.mu, g.sigma) for name, g in FITTED_LAWS.items()} == {
        "fitted-law": (4.0, 4.0, 1.5, -1.0),
        "fitted-law-alternating": (6.0, 10.0, 1.0, -1.0),
    }
    for name in FITTED_LAWS:
        assert BUILTIN_REGISTRY[name].argument is None


@pytest.mark.parametrize("name", sorted(FITTED_LAWS))
@pytest.mark.parametrize("task_id", ["paper-2-v1", "random-n5-v1"])
def test_a_fitted_law_scores_exactly_as_its_zero_correction_file(tmp_path, name, task_id):
    task = get_task(task_id)
    path = zero_correction_file(tmp_path / f"{name}.pt", FITTED_LAWS[name], task.env_config().dt)
    built_in = evaluate_policy(task, name, lambda simulator: make_policy(name, simulator), 3, 120)
    from_file = evaluate_policy(task, path, lambda simulator: make_policy(path, simulator), 3, 120)
    np.testing.assert_array_equal(built_in.step_errors, from_file.step_errors)
    # and the law differs from the paper's gains, so the comparison can tell laws apart
    expert = evaluate_policy(task, "expert", lambda simulator: make_policy("expert", simulator), 3, 120)
    assert not np.array_equal(built_in.step_errors, expert.step_errors)
