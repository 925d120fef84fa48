"""``oio-slam dataset plaza``: range-only SLAM on a CMU Plaza dataset.

The ranges carry a multiplicative bias (r = s d, s about 1.07 on both datasets). It is
learnt with the RSSI machinery: -10 log10 r = A - 10 log10 d with n = 1 and one shared source
strength A = -10 log10 s (oio_slam.factors.rssi_factor on Pose2/Point2), solved by batch LM
(oio_slam.estimation.lm) after beacons are initialised by multilateration on dead reckoning.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from oio_slam.errors import ConfigError, LogError
from oio_slam.estimation.lm import levenberg_marquardt
from oio_slam.factors import robust_noise, rssi_factor
from oio_slam.io.plaza import load_plaza
from oio_slam.models.rssi import RssiModel

logger = logging.getLogger(__name__)

_TEN_OVER_LN10 = 10.0 / math.log(10.0)
_RANGE_MODEL = RssiModel(n=1.0, min_range_m=1e-3)  # -10 log10(r) = A - 10 log10(d): n = 1


@dataclass(frozen=True, kw_only=True, slots=True)
class PlazaConfig:
    """Noise and solver settings. odo_sigmas: Pose2 between (x [m], y [m], theta [rad])."""

    odo_sigmas: tuple[float, float, float] = (0.05, 0.01, 0.02)
    range_sigma_m: float = 0.5
    robust_kernel: str = "huber"
    robust_k: float = 2.0
    learn_scale: bool = True
    init_ranges: int = 150
    max_iterations: int = 100

    def __post_init__(self) -> None:
        if len(self.odo_sigmas) != 3 or min(self.odo_sigmas) <= 0:
            raise ConfigError("plaza: odo_sigmas must be three positive sigmas")
        if not self.range_sigma_m > 0:
            raise ConfigError("plaza: range_sigma_m must be > 0")
        if self.init_ranges < 3:
            raise ConfigError("plaza: init_ranges must be >= 3")


def _pose_key(k: int) -> int:
    return gtsam.symbol("x", k)


def _beacon_key(b: int) -> int:
    return gtsam.symbol("l", b)


_A_KEY = gtsam.symbol("a", 0)


def _multilaterate_2d(xy: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Linear least-squares circle intersection (N, 2) centres, (N,) radii -> (2,)."""
    M = 2.0 * (xy[1:] - xy[0])
    b = (np.sum(xy[1:] ** 2, axis=1) - np.sum(xy[0] ** 2)) - (r[1:] ** 2 - r[0] ** 2)
    sol, *_ = np.linalg.lstsq(M, b, rcond=None)
    return sol


def _align_2d(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) minimising |R est + t - gt| (Kabsch, no scale)."""
    me, mg = est.mean(axis=0), gt.mean(axis=0)
    H = (est - me).T @ (gt - mg)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, mg - R @ me


def run_plaza(name_or_path: str, config: PlazaConfig | None = None) -> dict:
    """Range-only SLAM on a Plaza dataset. Returns the `dataset plaza` keys of docs/contracts.md:
    dataset, n_poses, n_ranges, landmark_rmse_m, ate_m (both after a 2-D rigid alignment of
    the trajectory to ground truth; None without ground truth), wall_s; plus range_scale."""
    cfg = config if config is not None else PlazaConfig()
    data = load_plaza(name_or_path)
    t0 = time.perf_counter()
    dr, td = data.dr, data.td
    n_poses = len(dr) + 1
    times = np.concatenate([[dr[0, 0] - 1e-9], dr[:, 0]])
    pose0 = gtsam.Pose2(*data.gt[0, 1:4]) if data.gt is not None else gtsam.Pose2()
    odo_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(cfg.odo_sigmas))
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    graph.add(
        gtsam.PriorFactorPose2(
            _pose_key(0), pose0, gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3]))
        )
    )
    pose = pose0
    values.insert(_pose_key(0), pose)
    dead = np.zeros((n_poses, 2))
    dead[0] = [pose.x(), pose.y()]
    for k in range(1, n_poses):
        step = gtsam.Pose2(float(dr[k - 1, 1]), 0.0, float(dr[k - 1, 2]))
        graph.add(gtsam.BetweenFactorPose2(_pose_key(k - 1), _pose_key(k), step, odo_noise))
        pose = pose.compose(step)
        values.insert(_pose_key(k), pose)
        dead[k] = [pose.x(), pose.y()]
    # each range goes to the latest pose at or before its time (as GTSAM's Plaza example)
    good = np.isfinite(td).all(axis=1) & (td[:, 3] > 0)
    n_dropped = int((~good).sum())
    if n_dropped:
        logger.warning("plaza: dropped %d ranges that are NaN or <= 0", n_dropped)
    td = td[good]
    k_of = np.clip(np.searchsorted(times, td[:, 0], side="right") - 1, 0, n_poses - 1)
    beacons = np.unique(td[:, 2]).astype(int)
    for b in beacons:
        sel = np.flatnonzero(td[:, 2] == b)[: cfg.init_ranges]
        if len(sel) < 3:
            raise LogError(f"plaza: beacon {b} has fewer than 3 ranges; cannot initialise it")
        values.insert(_beacon_key(b), _multilaterate_2d(dead[k_of[sel]], td[sel, 3]))
        graph.add(
            gtsam.PriorFactorPoint2(
                _beacon_key(b),
                values.atPoint2(_beacon_key(b)),
                gtsam.noiseModel.Isotropic.Sigma(2, 100.0),
            )
        )
    values.insert(_A_KEY, np.array([0.0]))
    a_sigma = 10.0 if cfg.learn_scale else 1e-6  # fixed A = 0 means s = 1 (no scale learnt)
    graph.add(
        gtsam.PriorFactorVector(
            _A_KEY, np.array([0.0]), gtsam.noiseModel.Isotropic.Sigma(1, a_sigma)
        )
    )
    for (_, _, b, r), k in zip(td, k_of, strict=True):
        sigma_db = _TEN_OVER_LN10 * cfg.range_sigma_m / r
        noise = robust_noise(sigma_db, cfg.robust_kernel, cfg.robust_k)  # type: ignore[arg-type]
        graph.add(
            rssi_factor(
                (_pose_key(int(k)), _beacon_key(int(b)), _A_KEY),
                -10.0 * math.log10(r),
                _RANGE_MODEL,
                noise,
            )
        )
    res = levenberg_marquardt(graph, values, max_iterations=cfg.max_iterations)
    wall = time.perf_counter() - t0
    est = res.values
    scale = 10.0 ** (-float(est.atVector(_A_KEY)[0]) / 10.0)
    out: dict = {
        "dataset": data.name,
        "n_poses": int(n_poses),
        "n_ranges": int(len(td)),
        "landmark_rmse_m": None,
        "ate_m": None,
        "wall_s": float(wall),
        "range_scale": scale,
        "lm_iterations": res.iterations,
    }
    if data.gt is not None and len(data.gt) == n_poses:
        xy = np.array(
            [[est.atPose2(_pose_key(k)).x(), est.atPose2(_pose_key(k)).y()] for k in range(n_poses)]
        )
        R, t = _align_2d(xy, data.gt[:, 1:3])
        aligned = xy @ R.T + t
        out["ate_m"] = float(np.sqrt(np.mean(np.sum((aligned - data.gt[:, 1:3]) ** 2, axis=1))))
        if data.tl is not None:
            errs = []
            for bid, x, y in data.tl:
                if est.exists(_beacon_key(int(bid))):
                    p = R @ est.atPoint2(_beacon_key(int(bid))) + t
                    errs.append(float(np.sum((p - [x, y]) ** 2)))
            out["landmark_rmse_m"] = float(np.sqrt(np.mean(errs))) if errs else None
    logger.info("plaza %s: %s", data.name, out)
    return out


def plaza_command(name_or_path: str, *, json_path: Path | None = None) -> dict:
    """`oio-slam dataset plaza PATH [--json OUT]`: run, print one line, write the JSON."""
    from oio_slam.app.run import prepare_outputs, write_json

    if json_path is not None and str(json_path) != "-":
        prepare_outputs([json_path])
    result = run_plaza(name_or_path)
    print(
        f"{result['dataset']}: {result['n_poses']} poses, {result['n_ranges']} ranges, "
        f"landmark RMSE {result['landmark_rmse_m']:.3f} m, ATE {result['ate_m']:.3f} m, "
        f"{result['wall_s']:.1f} s"
    )
    write_json(result, json_path)
    return result
