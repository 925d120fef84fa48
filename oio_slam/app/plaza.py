"""``oio-slam dataset plaza``: range-only SLAM on a CMU Plaza dataset.

Every choice below was measured on Plaza1 and Plaza2 with one shared setting (landmark RMSE
after a rigid alignment, Plaza1 / Plaza2; ``benchmarks/bench_plaza.py`` re-measures them all
in one run, the README's Plaza section has the table):

- What the range residuals show. Against ground truth (the true position at each range's
  time, the true beacon) every beacon reads ``r = s d`` with one shared ``s = 1.070``
  (per-beacon least squares ``r = s_b d + c_b``: ``s_b`` 1.068-1.071, ``c_b`` -0.02 to
  +0.11 m), spread 0.53-0.60 m, the same at 5 m as at 80 m, kurtosis 0.03-0.05, the largest
  of the 5,345 residuals 3.5 sigma. So one shared scale is estimated; a bias per beacon
  (``beacon_bias``) is there but off: it trades against the scale and the beacons (0.070 /
  0.080 -> 0.179 / 0.196 m); no robust kernel by default, there is nothing to reject
  (``robust``: Huber 0.072 / 0.087, Cauchy 0.103 / 0.104, both slower; DCS also offered).
  A kernel starts from the converged Gaussian fit: from s = 1 the ranges are metres off.
- The range sigma is estimated: 1.4826 x the median absolute residual of the current fit,
  re-solved until it settles (0.483 / 0.513 m; fixed at 0.5 m: 0.075 / 0.078 m).
- Timing: a range falls between two odometry poses (Plaza2: up to 0.4 m apart). It is put
  on the pose before it through the partial odometry step up to its time (the body_T_sensor
  of gtsam.RangeFactorWithTransform2D); on the pose before it: 0.076 / 0.198 m.
- Odometry: constant sigmas per step, 0.05 m along and across, 0.002 rad of heading. The
  landmark error is mostly the map's scale: the range scale and the trajectory's scale trade
  off and only the odometry distances fix the latter, so the odometry sigmas set it (Plaza1
  scale 1.0691 against 1.0701 from ground truth; one scale sd is 0.003). Measured with the
  rest as here: the previous (0.05 m, 0.01 m, 0.02 rad) 0.126 / 0.074; (0.05, 0.05, 0.02)
  0.106 / 0.066; (0.05, 0.05, 0.005) 0.075 / 0.074; (0.05, 0.05, 0.001) 0.068 / 0.077;
  (0.02, 0.02, 0.002) 0.161 / 0.103; (0.1, 0.1, 0.002) 0.437 / 0.153. Sigmas growing with
  the step's length and turn did worse on Plaza1 (0.146-0.200 m).
- Solver: compiled GTSAM factors only (gtsam.BetweenFactorPose2, RangeFactorWithTransform2D)
  under gtsam.LevenbergMarquardtOptimizer, no Python factor. The scale ``s`` is not a graph
  variable: with measurement ``r / s`` and sigma ``sigma / s`` the whitened range residual is
  ``(r - s d) / sigma``, the joint cost's own, so the cost at a given ``s`` is one compiled
  solve, and ``s`` takes Newton steps on that profile cost (4-5 solves). Its gradient is
  exact at the optimum of the others (envelope theorem); its curvature is
  ``|a|^2 - |A w|^2``, ``a`` the whitened derivative of the ranges in ``s`` and ``A w`` its
  projection on the other variables, read from one extra linear solve of the graph with
  every measurement shifted along ``a``. Under a kernel the curvature comes from a secant
  on the gradient. 2.2x / 2.6x less CPU than the previous pipeline in the same run.

``PlazaConfig.previous_setting()`` is the pipeline this replaced (one Python RSSI factor per
range with a shared strength variable, the project's Python-driven LM, ranges on the pose
before them, Huber, constant odometry sigmas 0.05 m, 0.01 m, 0.02 rad): 0.148 / 0.204 m.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gtsam
import numpy as np

from oio_slam.errors import ConfigError, EstimationError, LogError
from oio_slam.io.plaza import PlazaData, load_plaza

logger = logging.getLogger(__name__)

PlazaRobust = Literal["none", "huber", "cauchy", "dcs"]
PLAZA_ROBUST: tuple[str, ...] = ("none", "huber", "cauchy", "dcs")
_MAD_TO_SIGMA = 1.4826
_REJECTED = 0.1  # a range whose kernel weight is below this counts as rejected


@dataclass(frozen=True, kw_only=True, slots=True)
class PlazaConfig:
    """Noise and solver settings.

    odo_sigmas: sigmas of each Pose2 odometry step (x [m], y [m], theta [rad]).
    range_sigma_m: None estimates it from the residuals, starting at range_sigma_start_m.
    robust / robust_k: kernel on each range and its width in sigmas. beacon_bias: an additive
    range bias per beacon [m], prior N(0, bias_prior_m^2). learn_scale: estimate the shared
    range scale s (r = s d); False fixes s = 1. interpolate: ranges at their own time on the
    odometry step (False: on the pose before them). previous: the earlier pipeline (see the
    module docstring; only odo_sigmas, range_sigma_start_m, robust_k, learn_scale,
    init_ranges and max_iterations apply to it).
    """

    odo_sigmas: tuple[float, float, float] = (0.05, 0.05, 0.002)
    range_sigma_m: float | None = None
    range_sigma_start_m: float = 0.5
    robust: PlazaRobust = "none"
    robust_k: float = 2.0
    beacon_bias: bool = False
    bias_prior_m: float = 1.0
    learn_scale: bool = True
    interpolate: bool = True
    init_ranges: int = 150
    max_iterations: int = 100
    max_outer: int = 12
    previous: bool = False

    def __post_init__(self) -> None:
        if len(self.odo_sigmas) != 3 or not all(
            math.isfinite(x) and x > 0 for x in self.odo_sigmas
        ):
            raise ConfigError("plaza: odo_sigmas must be three finite sigmas > 0 (x, y, theta)")
        if self.range_sigma_m is not None and not self.range_sigma_m > 0:
            raise ConfigError("plaza: range_sigma_m must be > 0, or None to estimate it")
        if not self.range_sigma_start_m > 0:
            raise ConfigError("plaza: range_sigma_start_m must be > 0")
        if self.robust not in PLAZA_ROBUST:
            raise ConfigError(f"plaza: robust must be one of {PLAZA_ROBUST}, got {self.robust!r}")
        if not (math.isfinite(self.robust_k) and self.robust_k > 0):
            raise ConfigError("plaza: robust_k must be > 0 (kernel width in sigmas)")
        if not self.bias_prior_m > 0:
            raise ConfigError("plaza: bias_prior_m must be > 0")
        if self.init_ranges < 3:
            raise ConfigError("plaza: init_ranges must be >= 3")
        if self.max_iterations < 1 or self.max_outer < 1:
            raise ConfigError("plaza: max_iterations and max_outer must be >= 1")

    @classmethod
    def previous_setting(cls) -> PlazaConfig:
        """The setting this module replaced, for side-by-side figures."""
        return cls(
            previous=True,
            odo_sigmas=(0.05, 0.01, 0.02),
            range_sigma_start_m=0.5,
            robust="huber",
            robust_k=2.0,
        )


def _pose_key(k: int) -> int:
    return gtsam.symbol("x", k)


def _beacon_key(b: int) -> int:
    return gtsam.symbol("l", b)


def _bias_key(b: int) -> int:
    return gtsam.symbol("c", b)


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


@dataclass(frozen=True, slots=True)
class _Ranges:
    """The K kept ranges: r (K,) [m], pose index k (K,), beacon id b (K,), body_T_sensor."""

    r: np.ndarray
    k: np.ndarray
    b: np.ndarray
    offsets: list[gtsam.Pose2]


def _kept_ranges(data: PlazaData, times: np.ndarray, cfg: PlazaConfig) -> _Ranges:
    td = data.td
    good = np.isfinite(td).all(axis=1) & (td[:, 3] > 0)
    n_dropped = int((~good).sum())
    if n_dropped:
        logger.warning("plaza: dropped %d ranges that are NaN or <= 0", n_dropped)
    td = td[good]
    if len(td) == 0:
        raise LogError(f"plaza {data.name}: no usable range (TD is empty or all NaN / <= 0)")
    n_poses = len(times)
    k = np.clip(np.searchsorted(times, td[:, 0], side="right") - 1, 0, n_poses - 1)
    offsets = [gtsam.Pose2()] * len(td)
    if cfg.interpolate:
        for i in np.flatnonzero(k < n_poses - 1):
            span = times[k[i] + 1] - times[k[i]]
            f = min(max((td[i, 0] - times[k[i]]) / span, 0.0), 1.0) if span > 0 else 0.0
            dist, turn = data.dr[k[i], 1], data.dr[k[i], 2]
            offsets[i] = gtsam.Pose2(f * dist, 0.0, f * turn)
    return _Ranges(td[:, 3].copy(), k.astype(int), td[:, 2].astype(int), offsets)


def _m_estimator(robust: PlazaRobust, k: float) -> gtsam.noiseModel.mEstimator.Base | None:
    if robust == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(float(k))
    if robust == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(float(k))
    if robust == "dcs":
        return gtsam.noiseModel.mEstimator.DCS.Create(float(k))
    return None


def _range_noise(sigma: float, robust: PlazaRobust, k: float) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    kernel = _m_estimator(robust, k)
    return base if kernel is None else gtsam.noiseModel.Robust.Create(kernel, base)


_RangeFactor = gtsam.RangeFactorWithTransform2D | gtsam.RangeFactorWithTransformBias2D


def _range_factors(
    rg: _Ranges,
    s: float,
    noise: gtsam.noiseModel.Base,
    beacon_bias: bool,
    shift: np.ndarray | None = None,
) -> list[_RangeFactor]:
    """Range factors in units of s: measurement r / s (+ shift (K,)), noise of sigma / s."""
    m = rg.r / s if shift is None else rg.r / s + shift
    out: list[_RangeFactor] = []
    for i in range(len(rg.r)):
        kx, kl = _pose_key(int(rg.k[i])), _beacon_key(int(rg.b[i]))
        if beacon_bias:
            kc = _bias_key(int(rg.b[i]))
            out.append(
                gtsam.RangeFactorWithTransformBias2D(kx, kl, kc, float(m[i]), noise, rg.offsets[i])
            )
        else:
            out.append(gtsam.RangeFactorWithTransform2D(kx, kl, float(m[i]), noise, rg.offsets[i]))
    return out


def _with(
    prior_graph: gtsam.NonlinearFactorGraph, factors: list[_RangeFactor]
) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph(prior_graph)
    for f in factors:
        g.add(f)
    return g


def _lm(graph: gtsam.NonlinearFactorGraph, v: gtsam.Values, max_iterations: int):
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-7)
    p.setMaxIterations(max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, v, p)
    try:
        out = opt.optimize()
    except RuntimeError as e:
        raise EstimationError(f"plaza: LM failed ({e}); check the dataset's ranges") from e
    return out, int(opt.iterations())


@dataclass(frozen=True, slots=True)
class _Fit:
    """One converged phase: values, scale s, range sigma [m], raw residuals r - s pred (K,),
    the ranges' kernel weights (K,), scale sd, LM iterations and solves."""

    values: gtsam.Values
    s: float
    sigma: float
    raw: np.ndarray
    weights: np.ndarray
    s_sd: float
    iterations: int
    solves: int
    converged: bool


def _fit_phase(
    prior_graph: gtsam.NonlinearFactorGraph,
    v: gtsam.Values,
    rg: _Ranges,
    cfg: PlazaConfig,
    s: float,
    sigma: float,
    robust: PlazaRobust,
) -> _Fit:
    """Alternate a compiled solve at (s, sigma) with a Newton step on s and the residuals'
    sigma until both settle (see the module docstring)."""
    iterations = 0
    solves = 0
    converged = False
    s_sd = float("nan")
    kernel = _m_estimator(robust, cfg.robust_k)
    prev: tuple[float, float] | None = None  # (s, gradient x sigma^2) of the last solve
    for solves in range(1, cfg.max_outer + 1):  # noqa: B007 (its last value is the count)
        noise = _range_noise(sigma / s, robust, cfg.robust_k)
        ranges = _range_factors(rg, s, noise, cfg.beacon_bias)
        v, its = _lm(_with(prior_graph, ranges), v, cfg.max_iterations)
        iterations += its
        # predicted range in units of s (distance + bias) = error + measurement
        pred = np.array([f.unwhitenedError(v)[0] for f in ranges]) + rg.r / s
        raw = rg.r - s * pred
        e = raw / sigma
        w = (
            np.ones_like(e)
            if kernel is None
            else np.array([kernel.weight(float(abs(x))) for x in e])  # type: ignore[attr-defined]
        )
        step = 0.0
        if cfg.learn_scale:
            a = -pred / sigma  # d e / d s, whitened
            grad = float(np.sum(w * e * a))
            # curvature of the Gaussian cost (a robust kernel's IRLS weights would enter
            # |a|^2 and |A w|^2 slightly differently, and the curvature is their difference)
            gauss = gtsam.noiseModel.Isotropic.Sigma(1, sigma / s)
            shifted = _with(prior_graph, _range_factors(rg, s, gauss, cfg.beacon_bias, pred / s))
            lin = shifted.linearize(v)
            u = lin.optimize()
            zero = v.zeroVectors()
            if robust == "none":  # at the Gaussian optimum: the unshifted step is zero
                projected = 2.0 * (lin.error(zero) - lin.error(u))
            else:  # away from it: D(x) = err0(x) - err1(x) is linear, D(0) - D(w) = |A w|^2
                plain = _with(prior_graph, _range_factors(rg, s, gauss, cfg.beacon_bias))
                lin0 = plain.linearize(v)
                wv = lin0.optimize().subtract(u)
                projected = (lin0.error(zero) - lin.error(zero)) - (lin0.error(wv) - lin.error(wv))
            curv = float(np.sum(a * a)) - projected
            if not curv > 0:
                raise EstimationError(
                    "plaza: the range scale is not observable (flat cost in s); "
                    "run with learn_scale=False or with ranges from more places"
                )
            s_sd = 1.0 / math.sqrt(curv)
            step = -grad / curv
            if robust != "none" and prev is not None and prev[0] != s:
                # the kernel's own curvature in s differs from the Gaussian one: a secant on
                # the gradient (in m^2, comparable across sigmas) converges where Newton with
                # the Gaussian curvature oscillates
                slope = (grad * sigma**2 - prev[1]) / (s - prev[0])
                if slope > 0:
                    step = -grad * sigma**2 / slope
            prev = (s, grad * sigma**2)
        new_sigma = sigma
        if cfg.range_sigma_m is None:  # the median absolute deviation ignores outliers
            dev = raw - np.median(raw)
            new_sigma = max(float(_MAD_TO_SIGMA * np.median(np.abs(dev))), 1e-3)
        logger.debug(
            "plaza %s solve %d: s %.6f step %+.2e (sd %.1e), sigma %.4f -> %.4f, %d LM its",
            robust,
            solves,
            s,
            step,
            s_sd,
            sigma,
            new_sigma,
            its,
        )
        settled = abs(step) < 1e-5 * s and abs(new_sigma - sigma) < 0.01 * sigma
        s += step
        sigma = new_sigma
        if settled:
            converged = True
            break
    return _Fit(v, s, sigma, raw, w, s_sd, iterations, solves, converged)


def solve_ranges(
    prior_graph: gtsam.NonlinearFactorGraph,
    initial: gtsam.Values,
    rg: _Ranges,
    cfg: PlazaConfig,
) -> tuple[gtsam.Values, dict]:
    """Solve prior_graph + the ranges rg for the poses, beacons (and biases), the scale s and,
    unless fixed, the range sigma. A robust kernel starts from the converged Gaussian fit
    (from s = 1 the ranges are metres off and a kernel would reject good ones). Returns the
    values and the fit's figures."""
    sigma = cfg.range_sigma_m if cfg.range_sigma_m is not None else cfg.range_sigma_start_m
    fit = _fit_phase(prior_graph, initial, rg, cfg, 1.0, sigma, "none")
    iterations, solves = fit.iterations, fit.solves
    if cfg.robust != "none":
        fit = _fit_phase(prior_graph, fit.values, rg, cfg, fit.s, fit.sigma, cfg.robust)
        iterations += fit.iterations
        solves += fit.solves
    if not fit.converged:
        logger.warning("plaza: scale / sigma still moving after %d solves", solves)
    v, s, raw = fit.values, fit.s, fit.raw
    biases = {}
    if cfg.beacon_bias:
        biases = {int(b): s * float(v.atDouble(_bias_key(int(b)))) for b in np.unique(rg.b)}
    figures = {
        "range_scale": float(s),
        "range_scale_sd": float(fit.s_sd),
        "range_sigma_m": float(fit.sigma),
        "range_bias_m": biases,
        "n_rejected": int(np.sum(fit.weights < _REJECTED)),
        "rejected": [int(i) for i in np.flatnonzero(fit.weights < _REJECTED)],
        "n_beyond_3sigma": int(np.sum(np.abs(raw) > 3.0 * fit.sigma)),
        "per_beacon": {
            int(b): {
                "n": int(np.sum(rg.b == b)),
                "mean_m": float(np.mean(raw[rg.b == b])),
                "std_m": float(np.std(raw[rg.b == b])),
            }
            for b in np.unique(rg.b)
        },
        "lm_iterations": iterations,
        "solves": solves,
    }
    return v, figures


def _build(data: PlazaData, cfg: PlazaConfig):
    """Prior + odometry graph, the initial values (dead reckoning, multilaterated beacons),
    the pose times (M + 1,) and the kept ranges."""
    dr = data.dr
    n_poses = len(dr) + 1
    times = np.concatenate([[dr[0, 0] - 1e-9], dr[:, 0]])
    pose0 = gtsam.Pose2(*data.gt[0, 1:4]) if data.gt is not None else gtsam.Pose2()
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
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(cfg.odo_sigmas))
    for k in range(1, n_poses):
        step = gtsam.Pose2(float(dr[k - 1, 1]), 0.0, float(dr[k - 1, 2]))
        graph.add(gtsam.BetweenFactorPose2(_pose_key(k - 1), _pose_key(k), step, noise))
        pose = pose.compose(step)
        values.insert(_pose_key(k), pose)
        dead[k] = [pose.x(), pose.y()]
    rg = _kept_ranges(data, times, cfg)
    for b in np.unique(rg.b):
        sel = np.flatnonzero(rg.b == b)[: cfg.init_ranges]
        if len(sel) < 3:
            raise LogError(f"plaza: beacon {b} has fewer than 3 ranges; cannot initialise it")
        xy = _multilaterate_2d(dead[rg.k[sel]], rg.r[sel])
        values.insert(_beacon_key(int(b)), xy)
        graph.add(
            gtsam.PriorFactorPoint2(
                _beacon_key(int(b)), xy, gtsam.noiseModel.Isotropic.Sigma(2, 100.0)
            )
        )
        if cfg.beacon_bias:
            values.insert(_bias_key(int(b)), 0.0)
            graph.add(
                gtsam.PriorFactorDouble(
                    _bias_key(int(b)), 0.0, gtsam.noiseModel.Isotropic.Sigma(1, cfg.bias_prior_m)
                )
            )
    return graph, values, times, rg


def _score(data: PlazaData, est: gtsam.Values, n_poses: int) -> tuple[float | None, float | None]:
    """(landmark RMSE [m], ATE [m]) after a rigid 2-D alignment; None without ground truth."""
    if data.gt is None or len(data.gt) != n_poses:
        return None, None
    xy = np.array([[p.x(), p.y()] for p in (est.atPose2(_pose_key(k)) for k in range(n_poses))])
    R, t = _align_2d(xy, data.gt[:, 1:3])
    aligned = xy @ R.T + t
    ate = float(np.sqrt(np.mean(np.sum((aligned - data.gt[:, 1:3]) ** 2, axis=1))))
    if data.tl is None:
        return None, ate
    errs = [
        float(np.sum((R @ est.atPoint2(_beacon_key(int(bid))) + t - [x, y]) ** 2))
        for bid, x, y in data.tl
        if est.exists(_beacon_key(int(bid)))
    ]
    return (float(np.sqrt(np.mean(errs))) if errs else None), ate


def run_plaza(name_or_path: str, config: PlazaConfig | None = None) -> dict:
    """Range-only SLAM on a Plaza dataset. Returns the `dataset plaza` keys of docs/contracts.md:
    dataset, n_poses, n_ranges, landmark_rmse_m, ate_m (both after a 2-D rigid alignment of
    the trajectory to ground truth; None without ground truth), wall_s; plus range_scale,
    range_sigma_m, the per-beacon residuals and the solver's counts."""
    return solve_plaza(load_plaza(name_or_path), config)


def solve_plaza(data: PlazaData, config: PlazaConfig | None = None) -> dict:
    """run_plaza on loaded data (wall_s counts the solve, not the loading)."""
    cfg = config if config is not None else PlazaConfig()
    t0 = time.perf_counter()
    if cfg.previous:
        est, n_poses, n_ranges, fit = _run_previous(data, cfg)
    else:
        graph, values, times, rg = _build(data, cfg)
        est, fit = solve_ranges(graph, values, rg, cfg)
        n_poses, n_ranges = len(times), len(rg.r)
    wall = time.perf_counter() - t0
    rmse, ate = _score(data, est, n_poses)
    out: dict = {
        "dataset": data.name,
        "n_poses": int(n_poses),
        "n_ranges": int(n_ranges),
        "landmark_rmse_m": rmse,
        "ate_m": ate,
        "wall_s": float(wall),
        **fit,
    }
    logger.info("plaza %s: %s", data.name, out)
    return out


def _run_previous(data: PlazaData, cfg: PlazaConfig) -> tuple[gtsam.Values, int, int, dict]:
    """The earlier pipeline: -10 log10 r = A - 10 log10 d (n = 1) through the RSSI factor with
    a shared strength A = -10 log10 s, the Python-driven LM, ranges on the pose before them,
    odometry sigmas odo_sigmas, range sigma range_sigma_start_m, Huber of width
    robust_k."""
    from oio_slam.estimation.lm import levenberg_marquardt
    from oio_slam.factors import robust_noise, rssi_factor
    from oio_slam.models.rssi import RssiModel

    ten_over_ln10 = 10.0 / math.log(10.0)
    model = RssiModel(n=1.0, min_range_m=1e-3)
    a_key = gtsam.symbol("a", 0)
    flat = PlazaConfig(
        odo_sigmas=cfg.odo_sigmas,
        interpolate=False,
        init_ranges=cfg.init_ranges,
    )
    graph, values, times, rg = _build(data, flat)
    values.insert(a_key, np.array([0.0]))
    a_sigma = 10.0 if cfg.learn_scale else 1e-6  # fixed A = 0 means s = 1 (no scale learnt)
    graph.add(
        gtsam.PriorFactorVector(
            a_key, np.array([0.0]), gtsam.noiseModel.Isotropic.Sigma(1, a_sigma)
        )
    )
    for r, k, b in zip(rg.r, rg.k, rg.b, strict=True):
        noise = robust_noise(ten_over_ln10 * cfg.range_sigma_start_m / r, "huber", cfg.robust_k)
        graph.add(
            rssi_factor(
                (_pose_key(int(k)), _beacon_key(int(b)), a_key),
                -10.0 * math.log10(r),
                model,
                noise,
            )
        )
    res = levenberg_marquardt(graph, values, max_iterations=cfg.max_iterations)
    scale = 10.0 ** (-float(res.values.atVector(a_key)[0]) / 10.0)
    fit = {"range_scale": scale, "lm_iterations": res.iterations, "solves": 1}
    return res.values, len(times), len(rg.r), fit


def plaza_command(
    name_or_path: str, *, json_path: Path | None = None, config: PlazaConfig | None = None
) -> dict:
    """`oio-slam dataset plaza PATH [--json OUT]`: run, print one line, write the JSON."""
    from oio_slam.app.run import prepare_outputs, write_json

    if json_path is not None and str(json_path) != "-":
        prepare_outputs([json_path])
    result = run_plaza(name_or_path, config)
    rmse, ate = result["landmark_rmse_m"], result["ate_m"]
    print(
        f"{result['dataset']}: {result['n_poses']} poses, {result['n_ranges']} ranges, "
        f"landmark RMSE {'n/a' if rmse is None else f'{rmse:.3f} m'}, "
        f"ATE {'n/a' if ate is None else f'{ate:.3f} m'}, "
        f"range scale {result['range_scale']:.4f}, {result['wall_s']:.1f} s"
    )
    write_json(result, json_path)
    return result
