"""P(target) over a landmark bank from the estimated strengths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oio_slam.errors import MeasurementError
from oio_slam.estimation.target import target_probabilities


def test_equal_strengths_are_equally_likely_and_one_landmark_is_certain():
    np.testing.assert_allclose(target_probabilities([-10.0, -10.0]), [0.5, 0.5], atol=1e-9)
    np.testing.assert_allclose(target_probabilities([-10.0] * 4), [0.25] * 4, atol=1e-9)
    np.testing.assert_array_equal(target_probabilities([-12.0]), [1.0])
    assert target_probabilities([]).shape == (0,)


def test_two_landmarks_match_the_normal_cdf_of_their_difference():
    # P(A_0 > A_1) = Phi((a_0 - a_1) / sqrt(s_0^2 + s_1^2)) = Phi(3 / (3 sqrt 2))
    p = target_probabilities([0.0, -3.0], 3.0)
    want = 0.5 * (1.0 + math.erf(1.0 / math.sqrt(2.0) / math.sqrt(2.0)))
    np.testing.assert_allclose(p, [want, 1.0 - want], atol=1e-6)
    p = target_probabilities([-4.0, 0.0], [1.0, 2.0])
    want = 0.5 * (1.0 + math.erf(4.0 / math.sqrt(5.0) / math.sqrt(2.0)))
    np.testing.assert_allclose(p[1], want, atol=1e-6)


def test_three_landmarks_agree_with_sampling():
    a, s = np.array([-8.0, -9.5, -14.0]), np.array([2.0, 1.0, 4.0])
    draws = np.random.default_rng(11).normal(a, s, (200_000, 3))
    freq = np.bincount(np.argmax(draws, axis=1), minlength=3) / len(draws)
    p = target_probabilities(a, s)
    assert p.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(p, freq, atol=5e-3)
    # the order of the bank does not matter
    np.testing.assert_allclose(target_probabilities(a[::-1], s[::-1]), p[::-1], atol=1e-12)


def test_a_stated_target_strength_picks_the_landmark_that_agrees():
    p = target_probabilities([-6.0, -12.0, -20.0], 3.0, target_strength_db=-12.0)
    assert int(np.argmax(p)) == 1 and p.sum() == pytest.approx(1.0)
    # Gaussian likelihood ratio of the equal-sigma pair at 6 dB: exp(-0.5 (6/3)^2)
    assert p[0] / p[1] == pytest.approx(math.exp(-2.0))


def test_non_finite_strengths_get_nothing_and_bad_sigmas_are_errors():
    np.testing.assert_array_equal(target_probabilities([np.nan, -5.0]), [0.0, 1.0])
    np.testing.assert_allclose(target_probabilities([np.nan, np.inf]), [0.5, 0.5])
    with pytest.raises(MeasurementError, match="sigma"):
        target_probabilities([0.0, 1.0], 0.0)
    with pytest.raises(MeasurementError, match="target_strength_db"):
        target_probabilities([0.0, 1.0], target_strength_db=math.nan)
