"""The OSPA distance between two finite sets of points (Schuhmacher, Vo & Vo 2008).

For an estimated set X = {x_1..x_m} and a true set Y = {y_1..y_n}, m <= n (swap them
otherwise: the distance is symmetric), with the cut-off distance d_c(x, y) = min(c, |x - y|)::

    OSPA_p,c(X, Y) = ( (1/n) ( min over assignments pi of sum_i d_c(x_i, y_pi(i))^p
                                + c^p (n - m) ) )^(1/p)

It is 0 for two empty sets and c when exactly one is empty. Each point left without a partner
costs c, so the distance mixes localisation error (matched points) and cardinality error
(missed or spurious points) on one scale [m]; its two parts are reported beside it. The
assignment is the optimal one (Hungarian algorithm), not greedy nearest neighbours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import MeasurementError

#: The mapping task's cut-off c [m]: a landmark farther than this from every source is as bad
#: as a missing one (twice the paper's 10 cm success radius).
OSPA_CUTOFF_M = 0.2
#: The mapping task's order p.
OSPA_ORDER = 2.0


@dataclass(frozen=True, slots=True)
class OspaResult:
    """OSPA of an estimated set against a true set.

    distance_m: the OSPA distance [m], in [0, c]. localisation_m / cardinality_m: its two
    parts, (1/n sum d_c^p)^(1/p) over the matched pairs and (c^p (n - m) / n)^(1/p), with
    distance_m^p = localisation_m^p + cardinality_m^p. cardinality_error: len(estimated) -
    len(truth) (negative: sources missed; positive: spurious estimates). assignment: (i, j)
    pairs matching estimated[i] to truth[j].
    """

    distance_m: float
    localisation_m: float
    cardinality_m: float
    cardinality_error: int
    assignment: tuple[tuple[int, int], ...]


def _points(a: object, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 3 if arr.ndim < 2 else arr.shape[-1]))
    if arr.ndim != 2:
        raise MeasurementError(f"{name} must be an (N, D) array of points, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MeasurementError(f"{name} contains NaN/inf; drop such points before scoring")
    return arr


def ospa(
    estimated: object,
    truth: object,
    *,
    cutoff_m: float = OSPA_CUTOFF_M,
    order: float = OSPA_ORDER,
) -> OspaResult:
    """OSPA distance of estimated points (M, D) [m] against true points (N, D) [m] (see the
    module docstring). cutoff_m > 0 [m]; order >= 1. Empty sets may be given as ``[]``."""
    if not (math.isfinite(cutoff_m) and cutoff_m > 0):
        raise MeasurementError(f"OSPA cutoff must be a positive distance, got {cutoff_m!r}")
    if not (math.isfinite(order) and order >= 1):
        raise MeasurementError(f"OSPA order must be >= 1, got {order!r}")
    x = _points(estimated, "estimated")
    y = _points(truth, "truth")
    m, n = len(x), len(y)
    card = m - n
    if m == 0 and n == 0:
        return OspaResult(0.0, 0.0, 0.0, 0, ())
    if m == 0 or n == 0:
        return OspaResult(float(cutoff_m), 0.0, float(cutoff_m), card, ())
    if x.shape[1] != y.shape[1]:
        raise MeasurementError(
            f"estimated points have {x.shape[1]} coordinates and true ones {y.shape[1]}"
        )
    from scipy.optimize import linear_sum_assignment

    d = np.minimum(np.linalg.norm(x[:, None, :] - y[None, :, :], axis=2), cutoff_m)
    cost = d**order
    rows, cols = linear_sum_assignment(cost)
    big = max(m, n)
    loc_p = float(cost[rows, cols].sum()) / big
    card_p = cutoff_m**order * abs(m - n) / big
    return OspaResult(
        distance_m=float((loc_p + card_p) ** (1.0 / order)),
        localisation_m=float(loc_p ** (1.0 / order)),
        cardinality_m=float(card_p ** (1.0 / order)),
        cardinality_error=card,
        assignment=tuple((int(i), int(j)) for i, j in zip(rows, cols, strict=True)),
    )
