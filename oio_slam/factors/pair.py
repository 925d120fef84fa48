"""The two sensors' simultaneous pair as factors: one per pose, and its frozen rows in a chunk.

The rows are those of :class:`oio_slam.models.pair.PairModel` (the pair's mean and difference,
each a linear combination of the two sensors' log-distance predictions, with their own
sigmas; the difference's per-trial offset B a variable): this module only chains the
sensor positions to the fingertip pose and whitens. Residuals are predicted - measured [dB],
as the single reading's factors (oio_slam.factors.rssi).

- :func:`rssi_pair_factor`: one action's pair of detections on (X, L, A) or (X, L, A, B),
  residual (2,) in the rows' noise model (Gaussian: no robust kernel).
- :class:`PairChunk`: one landmark's pair rows at fixed sensor positions (the online window
  freezes a pose's pair factors into it), and the compressed factor on (L, A) or (L, A, B)
  over all of them: the exact square root of the whitened rows' Gram matrix, as
  :class:`oio_slam.factors.rssi.RssiChunk` does for single readings (the same Gaussian
  factor and error at a size independent of the number of rows).
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from oio_slam.errors import MeasurementError
from oio_slam.factors.rssi import _gram_root
from oio_slam.models.pair import PairModel


def _offset(v: gtsam.Values, keys: tuple[int, ...], i: int) -> float:
    """B [dB] when keys has it at position i, else 0."""
    return float(v.atVector(keys[i])[0]) if len(keys) > i else 0.0


def _pose_jacobian(R: np.ndarray, mounts_t: np.ndarray, d_sensors: np.ndarray) -> np.ndarray:
    """(2, 6) d rows / d fingertip pose (GTSAM's right perturbation, rotation then
    translation) from d rows / d sensor positions d_sensors (2, 2, 3) in the world frame, the
    fingertip rotation R (3, 3) and the mounts' translations mounts_t (2, 3) [m]: a sensor at
    t + R m moves by -R [m]x w + R v, so a row gradient g gives [m x (R^T g), R^T g]."""
    J = np.zeros((2, 6))
    for i in range(2):
        a = d_sensors[:, i, :] @ R  # (2, 3): R^T g per row
        J[:, :3] += np.cross(mounts_t[i][None, :], a)
        J[:, 3:] += a
    return J


def _pair_error(
    pair: PairModel,
    observed: np.ndarray,
    mounts: tuple[gtsam.Pose3, gtsam.Pose3],
    keys: tuple[int, ...],
    this: gtsam.CustomFactor,
    v: gtsam.Values,
    H: list | None,
) -> np.ndarray:
    """Residual (2,) [dB] of one pair on keys (X, L, A[, B]) and its Jacobians."""
    pose = v.atPose3(keys[0])
    lm = v.atPoint3(keys[1])
    a = float(v.atVector(keys[2])[0])
    b = _offset(v, keys, 3)
    sensors = np.array([pose.compose(m).translation() for m in mounts])
    pp = pair.predict(lm, sensors, a, b)
    if H is not None:
        mounts_t = np.array([m.translation() for m in mounts])
        H[0] = _pose_jacobian(pose.rotation().matrix(), mounts_t, pp.d_sensors)
        H[1] = pp.d_source.copy()
        H[2] = pp.d_a.reshape(2, 1).copy()
        if len(keys) > 3:
            H[3] = pp.d_b.reshape(2, 1).copy()
    return pp.pred_db - observed


def rssi_pair_factor(
    keys: tuple[int, ...],
    z0_db: float,
    z1_db: float,
    pair: PairModel,
    mounts: tuple[gtsam.Pose3, gtsam.Pose3],
) -> gtsam.CustomFactor:
    """The factor of one action's pair of detections z0, z1 [dB] of the sensors mounted at
    mounts (their ee_T_sensor, in the order of the readings) on keys (X, L, A) or
    (X, L, A, B); the rows' sigmas from pair.noise. Raises MeasurementError for a reading
    that is not finite or a non-detection (those go one by one, oio_slam.models.pair)."""
    k = tuple(int(x) for x in keys)
    if len(k) not in (3, 4):
        raise MeasurementError(f"rssi_pair_factor needs 3 keys (or 4 with B), got {len(k)}")
    if not (np.isfinite(z0_db) and np.isfinite(z1_db)):
        raise MeasurementError(f"pair readings must be finite, got {z0_db}, {z1_db}")
    if not pair.both_detected(z0_db, z1_db):
        raise MeasurementError("a pair factor takes two detections; a non-detection goes alone")
    noise = gtsam.noiseModel.Diagonal.Sigmas(pair.noise.row_sigmas_db)
    error = partial(_pair_error, pair, pair.observe(z0_db, z1_db), (mounts[0], mounts[1]), k)
    return gtsam.CustomFactor(noise, list(k), error)


class PairChunk:
    """One landmark's pair rows at fixed sensor positions, growing over a trial, and the
    compressed factor over all of them on keys (L, A) or (L, A, B) (module docstring)."""

    def __init__(self, keys: tuple[int, ...], pair: PairModel) -> None:
        self.keys = tuple(int(x) for x in keys)
        if len(self.keys) not in (2, 3):
            raise MeasurementError(f"PairChunk needs 2 keys (or 3 with B), got {len(self.keys)}")
        self.pair = pair
        self.dim = 4 + (len(self.keys) == 3)  # tangent dimension of (L, A[, B])
        self._sensors: list[np.ndarray] = []  # (2, 3) per pair [m]
        self._observed: list[np.ndarray] = []  # (2,) observed rows per pair [dB]

    @property
    def n_pairs(self) -> int:
        return len(self._sensors)

    def extend(self, sensors_m: np.ndarray, z_db: np.ndarray) -> None:
        """Append P pairs of detections: sensor positions (P, 2, 3) [m], readings (P, 2) [dB]
        (in pair.sensors order)."""
        s = np.array(sensors_m, dtype=np.float64).reshape(-1, 2, 3)
        z = np.array(z_db, dtype=np.float64).reshape(-1, 2)
        if len(s) != len(z) or len(z) == 0:
            raise MeasurementError("PairChunk.extend needs sensor positions for each pair")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(z))):
            raise MeasurementError("PairChunk.extend: positions and readings must be finite")
        for si, zi in zip(s, z, strict=True):
            if not self.pair.both_detected(zi[0], zi[1]):
                raise MeasurementError("PairChunk.extend: every pair must be two detections")
            self._sensors.append(si)
            self._observed.append(self.pair.observe(zi[0], zi[1]))

    def rows(self, lm: np.ndarray, a: float, b: float, m: int) -> np.ndarray:
        """The whitened rows B = [J | r] (2 m, D + 1) of the first m pairs at landmark lm (3,)
        [m], strength a and offset b [dB]."""
        sig = self.pair.noise.row_sigmas_db
        out = np.empty((2 * m, self.dim + 1))
        for q in range(m):
            pp = self.pair.predict(lm, self._sensors[q], a, b)
            blk = out[2 * q : 2 * q + 2]
            blk[:, 0:3] = pp.d_source
            blk[:, 3] = pp.d_a
            if self.dim == 5:
                blk[:, 4] = pp.d_b
            blk[:, self.dim] = pp.pred_db - self._observed[q]
            blk /= sig[:, None]
        return out

    def factor(self) -> gtsam.CustomFactor:
        """The compressed factor over the pairs so far (later pairs do not change it)."""
        if self.n_pairs == 0:
            raise MeasurementError("PairChunk.factor: extend the chunk with pairs first")
        error = partial(_pair_chunk_error, self, self.n_pairs)
        return gtsam.CustomFactor(
            gtsam.noiseModel.Unit.Create(self.dim + 1), list(self.keys), error
        )


def _pair_chunk_error(
    chunk: PairChunk, m: int, this: gtsam.CustomFactor, v: gtsam.Values, H: list | None
) -> np.ndarray:
    """The compressed residual (D + 1,) of the chunk's first m pairs and its Jacobians."""
    keys = chunk.keys
    lm = v.atPoint3(keys[0])
    a = float(v.atVector(keys[1])[0])
    B = chunk.rows(lm, a, _offset(v, keys, 2), m)
    if H is None:
        out = np.zeros(chunk.dim + 1)
        out[0] = float(np.linalg.norm(B[:, chunk.dim]))
        return out
    R = _gram_root(B.T @ B)
    H[0] = R[:, 0:3].copy()
    H[1] = R[:, 3:4].copy()
    if chunk.dim == 5:
        H[2] = R[:, 4:5].copy()
    return R[:, chunk.dim].copy()
