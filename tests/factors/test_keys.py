"""The key scheme: one symbol character per variable type, names, typed copies."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from oio_slam.factors.keys import N_KEY, A, L, N, X, copy_value, key_char, key_index, key_name


def test_symbols_names_and_indices():
    assert [key_name(k) for k in (X(12), L(3), A(3), N_KEY)] == ["x12", "l3", "a3", "n0"]
    assert N(0) == N_KEY and X(1) != L(1) != A(1)
    assert key_char(L(7)) == "l" and key_index(L(7)) == 7


def test_keys_are_gtsam_symbols():
    """The keys built in Python are gtsam.symbol's integers, at both ends of the index range;
    an index out of it is refused."""
    for make, c in ((X, "x"), (L, "l"), (A, "a"), (N, "n")):
        for i in (0, 1, 12345, (1 << 56) - 1):
            assert make(i) == gtsam.symbol(c, i) and type(make(i)) is int
        assert make(np.int64(7)) == gtsam.symbol(c, 7)
        for bad in (-1, 1 << 56):
            with pytest.raises(ValueError):
                make(bad)


def test_copy_value_keeps_each_type():
    src = gtsam.Values()
    src.insert(X(0), gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([0.1, 0.2, 0.3])))
    src.insert(L(0), np.array([1.0, 2.0, 3.0]))
    src.insert(A(0), np.array([-10.0]))
    src.insert(N_KEY, np.array([1.5]))
    dst = gtsam.Values()
    for key in src.keys():
        copy_value(src, dst, key)
    assert dst.atPose3(X(0)).equals(src.atPose3(X(0)), 0.0)
    np.testing.assert_array_equal(dst.atPoint3(L(0)), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(dst.atVector(A(0)), [-10.0])
    np.testing.assert_array_equal(dst.atVector(N_KEY), [1.5])
