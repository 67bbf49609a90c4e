"""The paper's three examples converge under the expert from random starts."""

import numpy as np
import pytest

from eval.paper_examples import simulate_example

# (task, dt, radial, gap, rate tolerances): the sampled-data law leaves a steady error that
# grows linearly with dt and with the target's acceleration (docs/environment.md).
TOLERANCES = {
    "paper-1": (1e-3, 1e-4, 1e-3),
    "paper-2": (5e-2, 1e-3, 3e-2),
    "paper-3": (1e-3, 1e-3, 1e-3),
}


@pytest.mark.parametrize("task", sorted(TOLERANCES))
def test_paper_example_converges_under_the_expert(task):
    radial, gap, rate = TOLERANCES[task]
    result = simulate_example(task, episodes=24, dt=0.02, horizon=60.0, tail=5.0, progress=False)
    reached = result.reached
    # Most starts reach the formation; the others end in the law's wound equilibrium,
    # where the gaps wind twice around the target (sum 4π): never anything else.
    assert reached.mean() >= 0.8
    assert set(np.unique(result.winding)) <= {1, 2}
    assert result.radial_error[reached].max() < radial
    assert result.gap_error[reached].max() < gap
    assert result.rate_error[reached].max() < rate
    assert result.min_pair_distance[reached].min() > 0.02  # no collision on the way
