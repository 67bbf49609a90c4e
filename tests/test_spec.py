import dataclasses
import math
import re

import numpy as np
import pytest

from formation_marl import FORMATION_PRESETS, FormationSpec, make_formation
from formation_marl.spec import PAPER_3_POINTS, gaps_from_weights

TWO_PI = 2 * math.pi


def test_presets_match_the_paper():
    paper_1 = FORMATION_PRESETS["paper-1"]
    assert paper_1.num_agents == 6 and paper_1.omega == -0.2
    np.testing.assert_allclose(paper_1.R, 1.0)
    np.testing.assert_allclose(paper_1.d, TWO_PI / 6)
    paper_2 = FORMATION_PRESETS["paper-2"]
    assert paper_2.omega == 1.0
    # Paper agents 1, 3, 5 (our 0, 2, 4) at 0.6 and 2, 4, 6 at 1.5.
    np.testing.assert_allclose(paper_2.R, [0.6, 1.5, 0.6, 1.5, 0.6, 1.5])
    paper_3 = FORMATION_PRESETS["paper-3"]
    assert paper_3.omega == 0.0 and paper_3.num_agents == 6


def test_paper_3_desired_points_form_a_right_triangle():
    points = FORMATION_PRESETS["paper-3"].desired_points(first_angle=math.atan2(0.4, 0.4))
    # Each desired point is one of the documented triangle points.
    for point in points:
        assert np.min(np.linalg.norm(PAPER_3_POINTS - point, axis=1)) < 1e-12
    a, b, c = PAPER_3_POINTS[0], PAPER_3_POINTS[2], PAPER_3_POINTS[4]
    assert abs(np.dot(b - a, c - a)) < 1e-12  # right angle at the first vertex


def test_from_points_recovers_radii_and_gaps():
    angles = np.array([0.3, 1.0, 2.5, 4.0])
    radii = np.array([1.0, 2.0, 0.5, 1.5])
    points = radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    shuffled = points[[2, 0, 3, 1]]
    spec = FormationSpec.from_points(shuffled, omega=0.5)
    np.testing.assert_allclose(spec.R, radii)
    np.testing.assert_allclose(spec.d, np.diff(np.append(angles, angles[0] + TWO_PI)))
    np.testing.assert_allclose(spec.desired_points(first_angle=0.3), points, atol=1e-12)


def test_regular_and_concentric():
    spec = FormationSpec.regular_polygon(5, radius=2.0, omega=0.3)
    np.testing.assert_allclose(spec.R, 2.0)
    assert math.isclose(spec.d.sum(), TWO_PI)
    spec = FormationSpec.concentric(5, radii=(1.0, 2.0, 3.0))
    np.testing.assert_allclose(spec.R, [1, 2, 3, 1, 2])


def test_spec_is_frozen():
    spec = FORMATION_PRESETS["paper-1"]
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.omega = 1.0
    with pytest.raises(ValueError):
        spec.R[0] = 5.0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(R=[1.0], d=[TWO_PI], omega=0.0), "FormationSpec needs N >= 2 agents, got N = 1"),
        (dict(R=[1.0, -1.0], d=[math.pi, math.pi], omega=0.0), "FormationSpec.R[1] must be > 0, got -1.0"),
        (dict(R=[1.0, 1.0], d=[0.0, TWO_PI], omega=0.0), "FormationSpec.d[0] must be > 0, got 0.0"),
        (dict(R=[1.0, 1.0], d=[1.0, 1.0], omega=0.0), "FormationSpec.d must sum to 2π"),
        (dict(R=[1.0, 1.0, 1.0], d=[math.pi, math.pi], omega=0.0), "must have equal lengths, got 3 and 2"),
        (dict(R=[1.0, float("nan")], d=[math.pi, math.pi], omega=0.0), "FormationSpec.R must be finite"),
        (dict(R=[1.0, 1.0], d=[math.pi, math.pi], omega=float("inf")), "FormationSpec.omega must be finite, got inf"),
        (dict(R=[[1.0, 1.0]], d=[math.pi, math.pi], omega=0.0), "FormationSpec.R must be one-dimensional"),
    ],
)
def test_spec_validation_messages(kwargs, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        FormationSpec(**kwargs)


def test_gap_sum_tolerance_is_tight():
    FormationSpec(R=[1, 1], d=[math.pi, math.pi + 5e-10], omega=0)
    with pytest.raises(ValueError, match="sum to 2π"):
        FormationSpec(R=[1, 1], d=[math.pi, math.pi + 1e-6], omega=0)


def test_two_points_on_one_ray_are_rejected():
    with pytest.raises(ValueError, match=re.escape("FormationSpec.d[")):
        FormationSpec.from_points([[1, 0], [2, 0], [0, 1]])


def test_unknown_preset_names_itself():
    with pytest.raises(ValueError, match=re.escape("formation: unknown preset 'paper-9'")):
        make_formation("paper-9")


def test_gaps_from_weights_are_proportional_and_sum_to_two_pi_exactly():
    weights = np.random.default_rng(3).uniform(0.5, 1.5, size=200)
    gaps = gaps_from_weights(weights.copy())
    assert math.fsum(gaps) == pytest.approx(2 * math.pi, abs=1e-12)
    np.testing.assert_allclose(gaps / gaps[0], weights / weights[0], rtol=1e-9)
    FormationSpec(R=np.ones(200), d=gaps, omega=0.0)  # admissible: no error
