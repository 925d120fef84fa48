"""OSPA against hand-computed cases, and its metric properties on random sets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.errors import MeasurementError
from oio_slam.eval.ospa import ospa

ORIGIN = (0.0, 0.0, 0.0)


def _x(*xs: float) -> np.ndarray:
    return np.array([[x, 0.0, 0.0] for x in xs])


def test_empty_sets():
    both = ospa([], [])
    assert both.distance_m == 0.0 and both.cardinality_error == 0
    none_found = ospa([], _x(0.0, 0.3))
    assert none_found.distance_m == 0.2 and none_found.cardinality_error == -2
    assert none_found.cardinality_m == 0.2 and none_found.localisation_m == 0.0
    spurious = ospa(_x(0.1), [])
    assert spurious.distance_m == 0.2 and spurious.cardinality_error == 1


def test_one_against_one_is_the_distance_up_to_the_cutoff():
    assert ospa(_x(0.1), [ORIGIN]).distance_m == pytest.approx(0.1)
    assert ospa(_x(0.5), [ORIGIN]).distance_m == pytest.approx(0.2)  # cut off at c
    assert ospa([ORIGIN], [ORIGIN]).distance_m == 0.0


def test_one_against_two():
    # one exact match and one missed source: sqrt((0^2 + 0.2^2) / 2)
    r = ospa([ORIGIN], _x(0.0, 1.0))
    assert r.distance_m == pytest.approx(0.2 / math.sqrt(2.0))
    assert r.localisation_m == pytest.approx(0.0) and r.cardinality_error == -1
    assert r.cardinality_m == pytest.approx(0.2 / math.sqrt(2.0))
    # a 5 cm error on the match: sqrt((0.05^2 + 0.2^2) / 2)
    r = ospa(_x(0.95), _x(0.0, 1.0))
    assert r.distance_m == pytest.approx(math.sqrt((0.05**2 + 0.2**2) / 2.0))
    assert r.assignment == ((0, 1),)
    assert r.distance_m**2 == pytest.approx(r.localisation_m**2 + r.cardinality_m**2)


def test_the_assignment_is_optimal_not_greedy():
    # greedy nearest-first pairs 0.1 with 0.06 (0.04) and then 0 with 0.2 (0.2);
    # the optimum pairs 0 with 0.06 and 0.1 with 0.2: sqrt((0.06^2 + 0.1^2) / 2)
    r = ospa(_x(0.0, 0.1), _x(0.06, 0.2))
    assert r.distance_m == pytest.approx(math.sqrt((0.06**2 + 0.1**2) / 2.0))
    assert set(r.assignment) == {(0, 0), (1, 1)}


def test_order_and_cutoff_are_parameters():
    r = ospa(_x(0.1), _x(0.0, 1.0), cutoff_m=0.5, order=1.0)
    assert r.distance_m == pytest.approx((0.1 + 0.5) / 2.0)


def test_permutation_invariance_symmetry_and_triangle_inequality():
    rng = np.random.default_rng(7)
    for _ in range(30):
        a, b, c = (rng.uniform(-0.3, 0.3, (rng.integers(0, 5), 3)) for _ in range(3))
        d_ab = ospa(a, b).distance_m
        assert ospa(a[rng.permutation(len(a))], b[rng.permutation(len(b))]).distance_m == (
            pytest.approx(d_ab, abs=1e-12)
        )
        assert ospa(b, a).distance_m == pytest.approx(d_ab, abs=1e-12)
        assert 0.0 <= d_ab <= 0.2 + 1e-12
        assert d_ab <= ospa(a, c).distance_m + ospa(c, b).distance_m + 1e-12


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"estimated": [[np.nan, 0, 0]], "truth": [ORIGIN]}, "NaN"),
        ({"estimated": [0.0, 1.0, 2.0], "truth": [ORIGIN]}, "array of points"),
        ({"estimated": [ORIGIN], "truth": [ORIGIN], "cutoff_m": 0.0}, "cutoff"),
        ({"estimated": [ORIGIN], "truth": [ORIGIN], "order": 0.5}, "order"),
        ({"estimated": [[0.0, 0.0]], "truth": [ORIGIN]}, "coordinates"),
    ],
)
def test_bad_input_is_a_measurement_error(kw, match):
    with pytest.raises(MeasurementError, match=match):
        ospa(**kw)
