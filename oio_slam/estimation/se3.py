"""Vectorised SE(3) in GTSAM's conventions, for solvers that keep poses as numpy arrays.

Tangent order [rotation (3), translation (3)] as gtsam.Pose3; a pose is a rotation R (..., 3, 3)
and a translation t (..., 3). Retraction T * Exp(xi) and local coordinates Log(T0^-1 T1), as
gtsam.Pose3.retract / localCoordinates (the Expmap chart of the GTSAM wheel, tested against
it), with the analytic Jacobians of the pose prior and odometry residuals
(PriorFactorPose3, BetweenFactorPose3). Small angles use series: no division by zero.
"""

from __future__ import annotations

import numpy as np

# below these angles [rad] the coefficient functions use their Taylor series (to th^4): the
# closed forms lose digits to cancellation there, the series' truncation is below 1e-15
_SMALL = 0.02
_SMALL_HIGH = 0.1  # for the th^4 and th^5 denominators


def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrices (..., 3, 3) of vectors w (..., 3): hat(w) @ v = w x v."""
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def _angle(w: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...a,...a->...", w, w))


def _series(
    th: np.ndarray, exact, coefs: tuple[float, float, float], small: float = _SMALL
) -> np.ndarray:
    """exact(th) where th >= small, else c0 + c2 th^2 + c4 th^4."""
    near = th < small
    safe = np.where(near, 1.0, th)
    t2 = th * th
    return np.where(near, coefs[0] + t2 * (coefs[1] + t2 * coefs[2]), exact(safe))


def _coefs(th: np.ndarray) -> tuple[np.ndarray, ...]:
    """(1 - cos)/th^2, (th - sin)/th^3, (th^2 + 2 cos - 2)/(2 th^4),
    (2 th - 3 sin + th cos)/(2 th^5), 1/th^2 - (1 + cos)/(2 th sin): the closed forms where th
    is large enough, else their series to th^4."""
    t = np.where(th < _SMALL, 1.0, th)
    big = np.where(th < _SMALL_HIGH, 1.0, th)
    sn, cs = np.sin(t), np.cos(t)
    sb, cb = np.sin(big), np.cos(big)
    t2 = th * th

    def series(c0: float, c2: float, c4: float) -> np.ndarray:
        return c0 + t2 * (c2 + t2 * c4)

    near, near_high = th < _SMALL, th < _SMALL_HIGH
    a = np.where(near, series(0.5, -1 / 24, 1 / 720), (1.0 - cs) / (t * t))
    b = np.where(near, series(1 / 6, -1 / 120, 1 / 5040), (t - sn) / t**3)
    c = np.where(
        near_high, series(1 / 24, -1 / 720, 1 / 40320), (big * big + 2.0 * cb - 2.0) / (2 * big**4)
    )
    d = np.where(
        near_high,
        series(1 / 120, -1 / 2520, 1 / 120960),
        (2.0 * big - 3.0 * sb + big * cb) / (2.0 * big**5),
    )
    e = np.where(
        near, series(1 / 12, 1 / 720, 1 / 30240), 1.0 / (t * t) - (1.0 + cs) / (2.0 * t * sn)
    )
    return a, b, c, d, e


def _hat2(w: np.ndarray, th: np.ndarray) -> np.ndarray:
    """hat(w) @ hat(w) = w w^T - |w|^2 I, th = |w|."""
    return w[..., :, None] * w[..., None, :] - (th * th)[..., None, None] * np.eye(3)


def _mul(c: np.ndarray, m: np.ndarray) -> np.ndarray:
    return c[..., None, None] * m


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors w (..., 3) [rad] (Rodrigues)."""
    th = _angle(w)
    W = hat(w)
    s = _series(th, lambda t: np.sin(t) / t, (1.0, -1 / 6, 1 / 120))
    a = _series(th, lambda t: (1.0 - np.cos(t)) / (t * t), (0.5, -1 / 24, 1 / 720))
    return np.eye(3) + _mul(s, W) + _mul(a, _hat2(w, th))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of rotation matrices R (..., 3, 3), through the unit
    quaternion (stable at every angle, also near pi)."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    d = np.stack([R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], axis=-1)
    # Shepperd: the largest of 4 w^2, 4 x^2, 4 y^2, 4 z^2 picks the stable formula
    cand = np.stack([tr, 2 * d[..., 0] - tr, 2 * d[..., 1] - tr, 2 * d[..., 2] - tr], axis=-1)
    pick = np.argmax(cand, axis=-1)
    r = np.sqrt(np.maximum(1.0 + np.take_along_axis(cand, pick[..., None], -1)[..., 0], 1e-300))
    s = 0.5 / r
    v21, v02, v10 = (
        R[..., 2, 1] - R[..., 1, 2],
        R[..., 0, 2] - R[..., 2, 0],
        R[..., 1, 0] - R[..., 0, 1],
    )
    p01, p02, p12 = (
        R[..., 0, 1] + R[..., 1, 0],
        R[..., 0, 2] + R[..., 2, 0],
        R[..., 1, 2] + R[..., 2, 1],
    )
    # case 0 (w largest: rotations below 120 degrees) for every row, the others where picked
    q = np.stack([0.5 * r, v21 * s, v02 * s, v10 * s], axis=-1)
    rows = [
        (v21 * s, 0.5 * r, p01 * s, p02 * s),
        (v02 * s, p01 * s, 0.5 * r, p12 * s),
        (v10 * s, p02 * s, p12 * s, 0.5 * r),
    ]
    for case, row in enumerate(rows, start=1):
        m = pick == case
        if np.any(m):
            q = np.where(m[..., None], np.stack(row, axis=-1), q)
    q = np.where(q[..., :1] < 0.0, -q, q)  # w >= 0: the angle in [0, pi]
    vn = np.sqrt(np.einsum("...a,...a->...", q[..., 1:], q[..., 1:]))
    th = 2.0 * np.arctan2(vn, q[..., 0])
    # th / sin(th / 2) with sin(th / 2) = vn; -> 2 at th = 0
    f = np.where(vn < 1e-12, 2.0 / np.maximum(q[..., 0], 1e-300), th / np.maximum(vn, 1e-300))
    return f[..., None] * q[..., 1:]


def exp(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exp of tangent vectors xi (..., 6) [rad, m]: (R (..., 3, 3), t (..., 3))."""
    w, rho = xi[..., :3], xi[..., 3:]
    th = _angle(w)
    a, b, *_ = _coefs(th)
    W = hat(w)
    V = np.eye(3) + _mul(a, W) + _mul(b, _hat2(w, th))
    return so3_exp(w), _mv(V, rho)


def log(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Log of poses (R, t): tangent vectors (..., 6) [rad, m]."""
    w = so3_log(R)
    th = _angle(w)
    *_, e = _coefs(th)
    W = hat(w)
    Vinv = np.eye(3) - 0.5 * W + _mul(e, _hat2(w, th))
    return np.concatenate([w, _mv(Vinv, t)], axis=-1)


def compose(
    R0: np.ndarray, t0: np.ndarray, R1: np.ndarray, t1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """T0 * T1."""
    return _mm(R0, R1), _mv(R0, t1) + t0


def inverse(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T^-1."""
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -_mv(Rt, t)


def retract(R: np.ndarray, t: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T * Exp(xi), as gtsam.Pose3.retract."""
    dR, dt = exp(xi)
    return compose(R, t, dR, dt)


def adjoint(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Adjoint maps (..., 6, 6) in [rotation, translation] order: [[R, 0], [t^ R, R]]."""
    out = np.zeros(R.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., 3:, 3:] = R
    out[..., 3:, :3] = _mm(hat(t), R)
    return out


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., :, None] * b[..., None, :]


def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Stacked 3x3 products a @ b (three broadcast products: faster than np.matmul on many
    small matrices)."""
    return (
        a[..., :, 0:1] * b[..., 0:1, :]
        + a[..., :, 1:2] * b[..., 1:2, :]
        + a[..., :, 2:3] * b[..., 2:3, :]
    )


def _mv(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Stacked 3x3 matrix-vector products a @ v."""
    return a[..., :, 0] * v[..., 0:1] + a[..., :, 1] * v[..., 1:2] + a[..., :, 2] * v[..., 2:3]


def log_derivative(xi: np.ndarray) -> np.ndarray:
    """d Log(T Exp(d)) / d d at Log(T) = xi (..., 6): the inverse right Jacobian (..., 6, 6),
    as gtsam.Pose3.LogmapDerivative."""
    w, rho = xi[..., :3], xi[..., 3:]
    th = _angle(w)
    _, b, c, d, e = _coefs(th)
    # right Jacobian J_r(xi) = J_l(-xi) = [[A, 0], [C, A]]; its inverse [[A^-1, 0],
    # [-A^-1 C A^-1, A^-1]], A^-1 = J_r^-1 of SO(3), C = Barfoot's Q(-rho, -w), its matrix
    # products reduced with hat(a) hat(b) = b a^T - (a . b) I to outer products and hats
    wr = np.einsum("...a,...a->...", w, rho)
    eye = np.eye(3)
    W = hat(w)
    ww = _hat2(w, th)
    C = (
        -0.5 * hat(rho)
        + _mul(b, _outer(rho, w) + _outer(w, rho) - _mul(2.0 * wr, eye) + _mul(wr, W))
        + _mul(c, -hat(np.cross(w, np.cross(w, rho))) - _mul(wr, W))
        + _mul(-2.0 * d * wr, ww)
    )
    Ainv = eye + 0.5 * W + _mul(e, ww)
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = Ainv
    out[..., 3:, 3:] = Ainv
    out[..., 3:, :3] = -_mm(_mm(Ainv, C), Ainv)
    return out


def prior_residual(
    R: np.ndarray, t: np.ndarray, pR: np.ndarray, pt: np.ndarray, jacobian: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """PriorFactorPose3's residual Log(prior^-1 T) (..., 6) and its Jacobian (..., 6, 6) in the
    tangent of T (None when jacobian is False)."""
    e = log(*compose(*inverse(pR, pt), R, t))
    return e, (log_derivative(e) if jacobian else None)


def between_parts(
    R0: np.ndarray,
    t0: np.ndarray,
    R1: np.ndarray,
    t1: np.ndarray,
    mR: np.ndarray,
    mt: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BetweenFactorPose3's residual Log(M^-1 T0^-1 T1) (..., 6) and the relative pose
    T0^-1 T1 (R, t) its Jacobians need (:func:`between_jacobians`)."""
    rel = compose(*inverse(R0, t0), R1, t1)
    return log(*compose(*inverse(mR, mt), *rel)), rel[0], rel[1]


def between_jacobians(
    e: np.ndarray, relR: np.ndarray, relt: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The Jacobians (..., 6, 6) of the between residual e in the tangents of T0 and T1, from
    e and the relative pose T0^-1 T1."""
    J1 = log_derivative(e)
    # -J1 Ad(rel^-1) with J1 = [[A, 0], [B, A]], Ad(R, t) = [[R, 0], [t^ R, R]]
    Ri, ti = inverse(relR, relt)
    A, B = J1[..., :3, :3], J1[..., 3:, :3]
    AR = _mm(A, Ri)
    J0 = np.zeros_like(J1)
    J0[..., :3, :3] = -AR
    J0[..., 3:, 3:] = -AR
    J0[..., 3:, :3] = -(_mm(B, Ri) + _mm(A, _mm(hat(ti), Ri)))
    return J0, J1


def between_residual(
    R0: np.ndarray,
    t0: np.ndarray,
    R1: np.ndarray,
    t1: np.ndarray,
    mR: np.ndarray,
    mt: np.ndarray,
    jacobian: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """BetweenFactorPose3's residual Log(M^-1 T0^-1 T1) (..., 6) and its Jacobians in the
    tangents of T0 and T1 (None when jacobian is False)."""
    e, relR, relt = between_parts(R0, t0, R1, t1, mR, mt)
    if not jacobian:
        return e, None, None
    J0, J1 = between_jacobians(e, relR, relt)
    return e, J0, J1
