"""The key scheme of the olfactory graph: one GTSAM symbol character per variable type.

X(k): fingertip pose of step k (Pose3)     L(j): landmark j position (Point3)
A(j): source strength of landmark j (1-vector [dB])
N(0): the shared path-loss exponent, when estimated (1-vector)
B(j): the two sensors' difference offset in landmark j's pair factors (1-vector [dB])
"""

from __future__ import annotations

import gtsam

# gtsam.Symbol's layout: the character in the top 8 bits, the index in the low 56; the keys
# are built in Python (the online step makes dozens; gtsam.symbol is a pybind call each)
_INDEX_BITS = 56
_MAX_INDEX = (1 << _INDEX_BITS) - 1


def _symbol(c: str, i: int) -> int:
    """gtsam.symbol(c, i), the same integer."""
    i = int(i)
    if not 0 <= i <= _MAX_INDEX:
        raise ValueError(f"a key index must be in [0, 2^56), got {i}")
    return (ord(c) << _INDEX_BITS) | i


def X(k: int) -> int:  # noqa: N802 (GTSAM's symbol-shorthand names)
    """Key of the fingertip pose of step k."""
    return _symbol("x", k)


def L(j: int) -> int:  # noqa: N802 (GTSAM's symbol-shorthand names)
    """Key of landmark j's position."""
    return _symbol("l", j)


def A(j: int) -> int:  # noqa: N802 (GTSAM's symbol-shorthand names)
    """Key of landmark j's source strength."""
    return _symbol("a", j)


def N(i: int = 0) -> int:  # noqa: N802 (GTSAM's symbol-shorthand names)
    """Key of the path-loss exponent (one shared variable: i = 0)."""
    return _symbol("n", i)


N_KEY = N(0)


def B(j: int) -> int:  # noqa: N802 (GTSAM's symbol-shorthand names)
    """Key of the pair's difference offset in landmark j's pair factors
    (oio_slam.factors.pair)."""
    return _symbol("b", j)


def key_char(key: int) -> str:
    """The symbol character of a key ('x', 'l', 'a', 'n' or 'b')."""
    return chr(gtsam.Symbol(key).chr())


def key_index(key: int) -> int:
    """The symbol index of a key (k or j)."""
    return int(gtsam.Symbol(key).index())


def key_name(key: int) -> str:
    """'x12' style name of a GTSAM key."""
    s = gtsam.Symbol(key)
    return f"{chr(s.chr())}{s.index()}"


def copy_value(src: gtsam.Values, dst: gtsam.Values, key: int) -> None:
    """Insert src's value of key into dst, typed by the key's character (poses Pose3,
    landmarks Point3, strengths and n vectors)."""
    c = key_char(key)
    if c == "x":
        dst.insert(key, src.atPose3(key))
    elif c == "l":
        dst.insert(key, src.atPoint3(key))
    else:
        dst.insert(key, src.atVector(key))
