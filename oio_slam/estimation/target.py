"""Which landmark is the target: P(target) over a landmark bank from the estimated strengths.

The bank holds candidate sources; the arm should go to the vial of interest. The only
evidence that tells the target apart from other vials is the source strength each landmark
explains (the range model's A [dB]): the target compound gives the sensors the strongest
response, so, with each landmark's true strength A_j ~ N(a_j, s_j^2) independently,

    P(target = j) = P(A_j > A_i for every i != j)
                  = integral of N(x; a_j, s_j^2) prod_{i != j} Phi((x - a_i) / s_i) dx,

computed by quadrature on one grid (deterministic; no sampling). With the user's statement of
the target's strength a_t (the same scale), the target is instead the landmark whose strength
agrees with it: P(target = j) proportional to N(a_t; a_j, s_j^2).
"""

from __future__ import annotations

import math

import numpy as np

from oio_slam.errors import MeasurementError

#: 1-sigma of a landmark's estimated strength [dB] when the estimator gives none: about the
#: spread of strengths fitted to one source over a trial.
STRENGTH_SIGMA_DB = 3.0
#: quadrature points of the "strongest" integral
_GRID = 2001


def target_probabilities(
    strengths_db: object,
    sigma_db: object = STRENGTH_SIGMA_DB,
    *,
    target_strength_db: float | None = None,
) -> np.ndarray:
    """(J,) P(target = j) for landmarks with estimated strengths (J,) [dB] and their 1-sigma
    (J,) or one value [dB] (see the module docstring); sums to 1 (empty in, empty out). A
    landmark whose strength is not finite gets 0; when none is finite, every landmark gets
    1 / J."""
    a = np.asarray(strengths_db, dtype=np.float64).reshape(-1)
    j = a.size
    if j == 0:
        return np.zeros(0)
    s = np.broadcast_to(np.asarray(sigma_db, dtype=np.float64), a.shape).astype(np.float64)
    if not (np.all(np.isfinite(s)) and np.all(s > 0)):
        raise MeasurementError(f"strength sigmas must be finite and > 0 [dB], got {s}")
    ok = np.isfinite(a)
    if not ok.any():
        return np.full(j, 1.0 / j)
    out = np.zeros(j)
    if target_strength_db is not None:
        if not math.isfinite(target_strength_db):
            raise MeasurementError(
                f"target_strength_db must be finite [dB], got {target_strength_db!r}"
            )
        z = (target_strength_db - a[ok]) / s[ok]
        logl = -0.5 * z * z - np.log(s[ok])
        w = np.exp(logl - logl.max())
        out[ok] = w / w.sum()
        return out
    if ok.sum() == 1:
        out[ok] = 1.0
        return out
    from scipy.special import log_ndtr

    aa, ss = a[ok], s[ok]
    x = np.linspace(float(np.min(aa - 8.0 * ss)), float(np.max(aa + 8.0 * ss)), _GRID)
    z = (x[None, :] - aa[:, None]) / ss[:, None]  # (J', X)
    log_cdf = log_ndtr(z)
    log_pdf = -0.5 * z * z - np.log(ss[:, None] * math.sqrt(2.0 * math.pi))
    # log of pdf_j(x) * prod_{i != j} cdf_i(x) = log_pdf_j + sum_i log_cdf_i - log_cdf_j
    integrand = np.exp(log_pdf + log_cdf.sum(axis=0)[None, :] - log_cdf)
    p = np.trapezoid(integrand, x, axis=1)
    out[ok] = p / p.sum()
    return out
