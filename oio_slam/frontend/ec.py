"""Electrochemical (chronoamperometric) inverse: Cottrell per sample and the window regression.

Per sample, :func:`oio_slam.models.sensors.cottrell_concentration` inverts
I(t) = i_bg + s(T, RH) c / sqrt(t). The paper's regression uses the whole early transient of a
potential step instead: with x_k = s(T_k, RH_k) / sqrt(t_k), the model

    i_k = i_bg + c * x_k

is linear in (i_bg, c), so ordinary least squares over a short window (before the transient
settles) gives c and its standard error. The background is either fitted (default) or held
at the calibrated EcParams.i_background_a. T/RH compensation enters through s(T_k, RH_k).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from oio_slam.errors import MeasurementError
from oio_slam.models.sensors import EcParams, cottrell_slope


@dataclass(frozen=True, slots=True)
class CottrellFit:
    """Result of :func:`fit_cottrell`.

    c_ppm: concentration estimate [ppm] (not clipped: may be slightly < 0 in clean air).
    c_se_ppm: its standard error [ppm]. i_background_a / i_background_se_a: background current
    and its standard error [A] (se 0 when held fixed). rms_residual_a: residual RMS [A].
    n_samples: samples used.
    """

    c_ppm: float
    c_se_ppm: float
    i_background_a: float
    i_background_se_a: float
    rms_residual_a: float
    n_samples: int


def fit_cottrell(
    t_step_s, i_a, t_c, rh_pct, p: EcParams, *, fit_background: bool = True
) -> CottrellFit:
    """Least-squares fit of i = i_bg + c s(T, RH) / sqrt(t) over one step's window.

    t_step_s: (N,) time since the potential step [s] > 0. i_a: (N,) current [A].
    t_c, rh_pct: scalars or (N,) temperature [C] / humidity [%] per sample.
    fit_background: fit i_bg (needs N >= 3 and two distinct t) or hold it at p.i_background_a
    (needs N >= 2). Raises MeasurementError on too few or invalid samples.
    """
    t = np.asarray(t_step_s, dtype=np.float64).ravel()
    i = np.asarray(i_a, dtype=np.float64).ravel()
    if t.shape != i.shape:
        raise MeasurementError(f"t_step_s ({t.size}) and current ({i.size}) differ in length")
    n_par = 2 if fit_background else 1
    if t.size < n_par + 1:
        raise MeasurementError(
            f"a Cottrell fit needs at least {n_par + 1} samples in the window, got {t.size}"
        )
    if not (np.all(np.isfinite(t)) and np.all(t > 0) and np.all(np.isfinite(i))):
        raise MeasurementError("Cottrell fit needs finite currents and t_step_s > 0")
    slope = np.broadcast_to(np.asarray(cottrell_slope(t_c, rh_pct, p), dtype=np.float64), t.shape)
    if not np.all(np.isfinite(slope) & (slope > 0)):
        raise MeasurementError("T/RH out of the compensation's valid range (slope <= 0)")
    # Scale the regressor so the normal equations are well conditioned (currents ~1e-8 A).
    x = slope / np.sqrt(t)
    scale = float(np.max(np.abs(x)))
    xs = x / scale
    if fit_background:
        if np.ptp(xs) <= 1e-12:
            raise MeasurementError("a Cottrell fit with free background needs distinct t_step_s")
        X = np.column_stack([np.ones_like(xs), xs])
        y = i
    else:
        X = xs[:, None]
        y = i - p.i_background_a
    try:
        theta, *_ = np.linalg.lstsq(X, y, rcond=None)
        resid = y - X @ theta
        dof = t.size - n_par
        sigma2 = float(resid @ resid) / dof
        cov = sigma2 * np.linalg.inv(X.T @ X)
    except np.linalg.LinAlgError as e:
        raise MeasurementError(f"Cottrell fit is degenerate: {e}") from e
    if fit_background:
        i_bg, c_scaled = float(theta[0]), float(theta[1])
        i_bg_se, c_se_scaled = math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])
    else:
        i_bg, c_scaled = p.i_background_a, float(theta[0])
        i_bg_se, c_se_scaled = 0.0, math.sqrt(cov[0, 0])
    return CottrellFit(
        c_ppm=c_scaled / scale,
        c_se_ppm=c_se_scaled / scale,
        i_background_a=i_bg,
        i_background_se_a=i_bg_se,
        rms_residual_a=math.sqrt(float(resid @ resid) / t.size),
        n_samples=int(t.size),
    )


def ec_ratio(c_ppm, t_ref_s: float, p: EcParams):
    """The amperometric ratio [-]: compensated current at t_ref_s over the background,
    1 + c s_ref / (sqrt(t_ref) i_bg), at reference T/RH (1 in clean air, grows with c).

    With no background (i_bg = 0) the ratio is 1 + c / (1 ppm).
    """
    c = np.maximum(np.asarray(c_ppm, dtype=np.float64), 0.0)
    if p.i_background_a <= 0:
        return 1.0 + c
    s_ref = cottrell_slope(p.t_ref_c, p.rh_ref_pct, p)
    return 1.0 + c * s_ref / (math.sqrt(t_ref_s) * p.i_background_a)
