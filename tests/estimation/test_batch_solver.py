"""The vectorised batch solver against the CustomFactor path it replaces."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError, EstimationError, MeasurementError
from oio_slam.estimation import (
    BatchConfig,
    BatchEstimator,
    EstimatorConfig,
    Isam2Estimator,
    RobustConfig,
)
from oio_slam.estimation.batch_solver import (
    BatchProblem,
    BatchSolverConfig,
    LandmarkPriors,
    OdometryChain,
    PathLossPrior,
    PosePriors,
    RssiReadings,
    factor_graph,
    linearize_rssi,
    problem_from_recording,
    solve,
)
from oio_slam.estimation.lm import levenberg_marquardt
from oio_slam.factors import N_KEY, A, L, X, robust_noise, rssi_factor
from oio_slam.models.rssi import RssiModel

DATA = Path(__file__).resolve().parents[2] / "data"


def _random_pose(rng: np.random.Generator, scale: float = 0.3) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0.0, 1.0, 3)), rng.normal(0.0, scale, 3))


def _problem(
    rng: np.random.Generator,
    cfg: EstimatorConfig,
    n_poses: int,
    sources: np.ndarray,
    strengths: np.ndarray,
    sigma_db: float = 1.0,
) -> BatchProblem:
    """Poses on a noisy arc, FK priors, odometry, readings of the nearest source."""
    mounts = np.array([m.matrix() for m in cfg.mounts])
    true = []
    for k in range(n_poses):
        phi = 1.2 * math.sin(2 * math.pi * k / 40.0)
        rad = 0.3 + 0.08 * math.sin(2 * math.pi * k / 13.0)
        z = 0.2 + 0.15 * math.sin(2 * math.pi * k / 20.0)
        true.append(
            gtsam.Pose3(gtsam.Rot3.Rz(phi), np.array([rad * math.cos(phi), rad * math.sin(phi), z]))
        )
    sig = np.array([1e-3] * 3 + [1e-3] * 3)
    fk = [p.retract(rng.normal(0.0, 1.0, 6) * sig) for p in true]
    poses = np.array([p.matrix() for p in fk])
    cov = np.diag(sig**2)
    model = cfg.rssi
    rk, rj, ri, rz = [], [], [], []
    for k, p in enumerate(true):
        for i, m in enumerate(cfg.mounts):
            s = p.compose(m).translation()
            d = np.linalg.norm(sources - s, axis=1)
            j = int(np.argmin(d))
            rk.append(k)
            rj.append(j)
            ri.append(i)
            rz.append(float(model.predict(d[j], strengths[j])) + rng.normal(0.0, sigma_db))
    lms = sources + rng.normal(0.0, 0.03, sources.shape)
    a0 = strengths + rng.normal(0.0, 1.0, len(strengths))
    n = n_poses
    return BatchProblem(
        world_T_ee=poses,
        pose_priors=PosePriors(np.arange(n), poses, np.repeat(cov[None], n, axis=0)),
        odometry=OdometryChain(
            np.array([(k - 1, k) for k in range(1, n)]),
            np.array([fk[k - 1].between(fk[k]).matrix() for k in range(1, n)]),
            np.repeat(2 * cov[None], n - 1, axis=0),
        ),
        readings=RssiReadings(np.array(rk), np.array(rj), np.array(ri), np.array(rz)),
        ee_T_sensor=mounts,
        landmarks_m=lms,
        strengths_db=a0,
        landmark_priors=LandmarkPriors(lms, np.full(len(lms), 1.0), a0, np.full(len(lms), 10.0)),
        model=model,
        robust_kernel=cfg.robust.kernel,
        robust_k=cfg.robust_factor_k,
    )


# -- rows against the CustomFactor's own linearisation ----------------------------------
@pytest.mark.parametrize(
    ("kernel", "d0", "censor"),
    [
        ("huber", 0.0, None),
        ("huber", 0.05, -5.0),
        ("tukey", 0.0, -5.0),
        ("gaussian", 0.02, None),
    ],
)
def test_vectorised_rows_equal_the_custom_factor_linearisation(kernel, d0, censor):
    rng = np.random.default_rng(11)
    mounts = (
        gtsam.Pose3(gtsam.Rot3.Expmap(np.array([0.1, -0.2, 0.3])), np.array([0.01, 0.02, 0.10])),
        gtsam.Pose3(gtsam.Rot3(), np.array([0.0, -0.03, 0.08])),
    )
    model = RssiModel(
        n=1.5, sigma_db=1.5, correlation_readings=2.0, min_range_m=1e-3, near_field_m=d0
    ).with_censor_db(censor)
    cfg = EstimatorConfig(rssi=model, mounts=mounts, robust=RobustConfig(kernel=kernel, k=1.5))
    n, n_lm, r = 12, 3, 60
    poses = [_random_pose(rng) for _ in range(n)]
    lms = rng.normal(0.0, 0.3, (n_lm, 3))
    a = rng.normal(-10.0, 2.0, n_lm)
    rk, rj, ri = rng.integers(0, n, r), rng.integers(0, n_lm, r), rng.integers(0, 2, r)
    d = np.array(
        [
            np.linalg.norm(poses[k].compose(mounts[i]).translation() - lms[j])
            for k, j, i in zip(rk, rj, ri, strict=True)
        ]
    )
    # predicted +- a few sigma (some beyond the kernel width), some censored rows
    z = model.predict(d, a[rj]) + rng.normal(0.0, 4.0, r)
    if censor is not None:
        z[::4] = model.censor_db - 1.0
    z[5] = float(model.predict(d[5], a[rj[5]])) + 20.0  # an outlier
    prob = BatchProblem(
        world_T_ee=poses,
        pose_priors=PosePriors(np.arange(n), poses, np.repeat(np.eye(6)[None], n, axis=0)),
        odometry=OdometryChain(np.zeros((0, 2)), np.zeros((0, 4, 4)), np.zeros((0, 6, 6))),
        readings=RssiReadings(rk, rj, ri, z),
        ee_T_sensor=mounts,
        landmarks_m=lms,
        strengths_db=a,
        landmark_priors=LandmarkPriors(lms, np.ones(n_lm), a, np.ones(n_lm)),
        model=model,
        robust_kernel=kernel,
        robust_k=cfg.robust_factor_k,
    )
    lin = linearize_rssi(prob, np.array([p.matrix() for p in poses]), lms, a)
    values = gtsam.Values()
    for k, p in enumerate(poses):
        values.insert(X(k), p)
    for j in range(n_lm):
        values.insert(L(j), lms[j])
        values.insert(A(j), np.array([a[j]]))
    sigma, k = model.factor_sigma_db, cfg.robust_factor_k
    noise = robust_noise(sigma, kernel, k)  # type: ignore[arg-type]
    n_zero_rows = 0
    for q in range(r):
        keys = (X(int(rk[q])), L(int(rj[q])), A(int(rj[q])))
        f = rssi_factor(keys, float(z[q]), model, noise, mounts[ri[q]])
        jac, b = f.linearize(values).jacobian()
        np.testing.assert_allclose(lin.d_pose[q], jac[0, 0:6], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(lin.d_landmark[q], jac[0, 6:9], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(lin.d_strength[q], jac[0, 9], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(-lin.residual[q], b[0], rtol=1e-9, atol=1e-12)
        assert lin.loss[q] == pytest.approx(f.error(values), rel=1e-9, abs=1e-15)
        n_zero_rows += int(not np.any(jac))
    assert (n_zero_rows > 0) == (censor is not None or kernel == "tukey")


def test_degenerate_reading_at_the_landmark_position():
    cfg = EstimatorConfig(mounts=(gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.1])),))
    pose = _random_pose(np.random.default_rng(2))
    lm = pose.compose(cfg.mounts[0]).translation()  # the sensor sits on the source
    model = cfg.rssi
    prob = BatchProblem(
        world_T_ee=[pose],
        pose_priors=PosePriors([0], [pose], np.eye(6)[None] * 1e-6),
        odometry=OdometryChain(np.zeros((0, 2)), np.zeros((0, 4, 4)), np.zeros((0, 6, 6))),
        readings=RssiReadings([0, 0], [0, 0], [0, 0], [-5.0, 2.0]),
        ee_T_sensor=cfg.mounts,
        landmarks_m=lm[None],
        strengths_db=np.array([-10.0]),
        landmark_priors=LandmarkPriors(
            lm[None], np.array([1.0]), np.array([-10.0]), np.array([10.0])
        ),
        model=model,
        robust_kernel="huber",
        robust_k=cfg.robust_factor_k,
    )
    lin = linearize_rssi(prob, np.array([pose.matrix()]), lm[None], np.array([-10.0]))
    assert (
        np.all(np.isfinite(lin.residual))
        and np.all(lin.d_pose == 0.0)
        and np.all(lin.d_landmark == 0.0)
    )
    g, values = factor_graph(prob)
    ref = g.at(g.size() - 2).linearize(values).jacobian()  # the first RSSI factor
    np.testing.assert_allclose(lin.d_strength[0], ref[0][0, 9], rtol=1e-12)
    np.testing.assert_allclose(-lin.residual[0], ref[1][0], rtol=1e-12)
    sol = solve(prob)
    assert np.all(np.isfinite(sol.landmarks_m)) and np.all(np.isfinite(sol.landmark_covariances_m2))
    assert sol.error_final <= sol.error_initial
    assert sol.error_initial == pytest.approx(g.error(values), rel=1e-12)


# -- the optimum against today's CustomFactor LM ----------------------------------------
def _assert_same_optimum(pos_a, cov_a, pos_b, cov_b):
    assert np.max(np.linalg.norm(pos_a - pos_b, axis=-1)) < 1e-3
    np.testing.assert_allclose(cov_a, cov_b, rtol=0.01, atol=0.0)


def test_solver_reaches_the_custom_factor_lm_optimum_on_a_synthetic_problem():
    from oio_slam.estimation.batch import landmark_covariances

    rng = np.random.default_rng(5)
    cfg = EstimatorConfig(
        mounts=(
            gtsam.Pose3(gtsam.Rot3.Rx(0.2), np.array([0.0, 0.0, 0.1])),
            gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.02, 0.1])),
        ),
        rssi=RssiModel(n=1.5, sigma_db=1.0, min_range_m=1e-3, near_field_m=0.02),
    )
    prob = _problem(
        rng, cfg, 150, np.array([[0.35, 0.05, 0.12], [0.2, -0.3, 0.1]]), np.array([-10.0, -12.0])
    )
    tight = 1e-12
    sol = solve(prob, BatchSolverConfig(relative_tol=tight))
    g, init = factor_graph(prob)
    ref = levenberg_marquardt(g, init, max_iterations=100, relative_tol=tight)
    covs = landmark_covariances(g.linearize(ref.values), [L(0), L(1)])
    assert sol.error_initial == pytest.approx(ref.error_initial, rel=1e-10)
    assert sol.error_final == pytest.approx(ref.error_final, rel=1e-8)
    assert sol.error_final < 0.9 * sol.error_initial
    _assert_same_optimum(
        sol.landmarks_m,
        sol.landmark_covariances_m2,
        np.array([ref.values.atPoint3(L(j)) for j in range(2)]),
        np.array([covs[L(j)] for j in range(2)]),
    )
    np.testing.assert_allclose(
        sol.strengths_db, [ref.values.atVector(A(j))[0] for j in range(2)], atol=1e-4
    )
    k = 77
    np.testing.assert_allclose(sol.world_T_ee[k], ref.values.atPose3(X(k)).matrix(), atol=1e-6)


GTSAM = BatchConfig(engine="gtsam")
VECTORIZED = BatchConfig(engine="vectorized")


def test_solver_matches_the_batch_estimator_on_a_recorded_trial(trial, est_cfg):
    online = Isam2Estimator(est_cfg, record=True)
    for s in trial.steps:
        online.add_step(s)
    ref = BatchEstimator.from_online(online, GTSAM)
    assert ref.engine == "gtsam"
    bank = ref.bank()
    prob = problem_from_recording(online.graph)
    sol = solve(prob)
    assert len(bank.landmarks) >= 1
    ids = prob.landmark_ids.tolist()
    for lm in bank.landmarks:
        q = ids.index(lm.j)
        _assert_same_optimum(
            sol.landmarks_m[q], sol.landmark_covariances_m2[q], lm.position_m, lm.covariance_m2
        )
        assert sol.strengths_db[q] == pytest.approx(lm.source_strength, abs=1e-4)
        # the strength's marginal sigma, from the same factorisation as the position's
        assert 0.0 < lm.strength_sigma_db < 20.0
        assert sol.strength_sigmas_db[q] == pytest.approx(lm.strength_sigma_db, rel=0.01)
    # the estimator's vectorized engine gives the same bank
    fast = BatchEstimator.from_online(online, VECTORIZED)
    assert fast.engine == "vectorized"
    fast_bank = fast.bank()
    assert [a.j for a in fast_bank.landmarks] == [b.j for b in bank.landmarks]
    for a, b in zip(fast_bank.landmarks, bank.landmarks, strict=True):
        _assert_same_optimum(a.position_m, a.covariance_m2, b.position_m, b.covariance_m2)
        assert a.strength_sigma_db == pytest.approx(b.strength_sigma_db, rel=0.01)
    assert fast.result.error_final <= ref.result.error_final * (1 + 1e-6)


def test_solver_matches_the_batch_replay_of_a_sample_log():
    from oio_slam.app.replay import replay
    from oio_slam.io import TrialLogReader

    est = replay(TrialLogReader(DATA / "trial_isam2_mox_stillair_seed18.mcap"), "batch").estimator
    rec = est.recording
    assert rec.config.rssi.censor_db is not None and rec.config.rssi.near_field_m > 0.0
    assert len(rec.recorded_readings) > 0
    ref = BatchEstimator.from_recording(rec, GTSAM)
    bank = ref.bank()
    fast = BatchEstimator.from_recording(rec, VECTORIZED)
    fast_bank = fast.bank()
    prob = problem_from_recording(rec)
    sol = solve(prob)
    assert sol.error_initial == pytest.approx(ref.result.error_initial, rel=1e-10)
    assert sol.error_final <= ref.result.error_final * (1 + 1e-6)
    assert bank.landmarks
    assert [a.j for a in fast_bank.landmarks] == [b.j for b in bank.landmarks]
    ids = prob.landmark_ids.tolist()
    for lm, f in zip(bank.landmarks, fast_bank.landmarks, strict=True):
        q = ids.index(lm.j)
        _assert_same_optimum(
            sol.landmarks_m[q], sol.landmark_covariances_m2[q], lm.position_m, lm.covariance_m2
        )
        _assert_same_optimum(f.position_m, f.covariance_m2, lm.position_m, lm.covariance_m2)


def _synthetic(n_poses: int = 150, seed: int = 5) -> BatchProblem:
    cfg = EstimatorConfig(
        mounts=(
            gtsam.Pose3(gtsam.Rot3.Rx(0.2), np.array([0.0, 0.0, 0.1])),
            gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.02, 0.1])),
        ),
        rssi=RssiModel(n=1.5, sigma_db=1.0, min_range_m=1e-3, near_field_m=0.02),
    )
    return _problem(
        np.random.default_rng(seed),
        cfg,
        n_poses,
        np.array([[0.35, 0.05, 0.12], [0.2, -0.3, 0.1]]),
        np.array([-10.0, -12.0]),
    )


def test_estimated_n_reaches_the_custom_factor_lm_optimum():
    """n as one shared variable (exact Jacobian): the optimum of the CustomFactor graph with
    the N key, from an initial n 0.3 off the truth."""
    base = _synthetic()
    prob = replace(base, path_loss=PathLossPrior(initial=1.8, mean=1.6, sigma=0.5))
    tight = 1e-12
    sol = solve(prob, BatchSolverConfig(relative_tol=tight))
    g, init = factor_graph(prob)
    assert init.exists(N_KEY)
    ref = levenberg_marquardt(g, init, max_iterations=100, relative_tol=tight)
    assert sol.error_initial == pytest.approx(ref.error_initial, rel=1e-10)
    assert sol.error_final == pytest.approx(ref.error_final, rel=1e-8)
    assert sol.path_loss_n == pytest.approx(float(ref.values.atVector(N_KEY)[0]), abs=1e-5)
    assert abs(sol.path_loss_n - 1.5) < 0.1  # moved from 1.8 towards the truth
    assert 0.0 < sol.path_loss_n_sigma < 0.5
    pos = np.array([ref.values.atPoint3(L(j)) for j in range(2)])
    assert np.max(np.linalg.norm(sol.landmarks_m - pos, axis=1)) < 1e-5
    # a fixed n gives no n variable
    fixed = solve(base)
    assert fixed.path_loss_n is None and fixed.path_loss_n_sigma is None


def test_vectorised_n_rows_equal_the_custom_factor_jacobian():
    prob = replace(_synthetic(40), path_loss=PathLossPrior(initial=1.7, mean=1.5, sigma=0.5))
    n = 1.7
    lin = linearize_rssi(prob, prob.world_T_ee, prob.landmarks_m, prob.strengths_db, n=n)
    g, values = factor_graph(prob)
    rows = [g.at(q) for q in range(g.size()) if isinstance(g.at(q), gtsam.CustomFactor)]
    assert len(rows) == len(lin.residual)
    for q in (0, 7, 31, len(rows) - 1):
        jac, b = rows[q].linearize(values).jacobian()
        np.testing.assert_allclose(lin.d_n[q], jac[0, 10], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(-lin.residual[q], b[0], rtol=1e-9, atol=1e-12)


def test_far_odometry_pairs_take_the_sparse_path_to_the_same_optimum():
    """An extra relative pose across 30 steps (a loop closure) makes the pose system too wide
    for the band: the sparse LU gives the reference optimum."""
    base = _synthetic(60)
    od = base.odometry
    T = base.world_T_ee
    rel = np.linalg.inv(T[5]) @ T[35]
    odo = OdometryChain(
        np.vstack([od.index, [[5, 35]]]),
        np.concatenate([od.ee0_T_ee1, rel[None]]),
        np.concatenate([od.covariance, np.eye(6)[None] * 1e-6]),
    )
    prob = replace(base, odometry=odo)
    from oio_slam.estimation.batch_solver import _System

    assert not _System(prob).banded and _System(base).banded
    tight = 1e-12
    sol = solve(prob, BatchSolverConfig(relative_tol=tight))
    g, init = factor_graph(prob)
    ref = levenberg_marquardt(g, init, max_iterations=100, relative_tol=tight)
    assert sol.error_final == pytest.approx(ref.error_final, rel=1e-8)
    pos = np.array([ref.values.atPoint3(L(j)) for j in range(2)])
    assert np.max(np.linalg.norm(sol.landmarks_m - pos, axis=1)) < 1e-6


def test_estimate_n_in_the_vectorised_engine(trial, est_cfg):
    cfg = replace(est_cfg, isam2=replace(est_cfg.isam2, estimate_n=True))
    online = Isam2Estimator(cfg, record=True)
    for s in trial.steps:
        online.add_step(s)
    prob = problem_from_recording(online.graph)
    assert prob.path_loss is not None and prob.path_loss.sigma == cfg.priors.n_sigma
    ref = BatchEstimator.from_online(online, GTSAM)
    fast = BatchEstimator.from_online(online, VECTORIZED)
    assert (ref.engine, fast.engine) == ("gtsam", "vectorized")
    bank, fast_bank = ref.bank(), fast.bank()
    assert bank.landmarks and [a.j for a in fast_bank.landmarks] == [b.j for b in bank.landmarks]
    for a, b in zip(fast_bank.landmarks, bank.landmarks, strict=True):
        _assert_same_optimum(a.position_m, a.covariance_m2, b.position_m, b.covariance_m2)
    n_ref = float(ref.result.values.atVector(N_KEY)[0])
    assert float(fast.result.values.atVector(N_KEY)[0]) == pytest.approx(n_ref, abs=1e-4)
    assert fast.result.error_final <= ref.result.error_final * (1 + 1e-6)


# -- bad input -----------------------------------------------------------------------------
def test_bad_problems_raise_clear_errors():
    cfg = EstimatorConfig(mounts=(gtsam.Pose3(),))
    ok = {
        "world_T_ee": np.eye(4)[None],
        "pose_priors": PosePriors([0], np.eye(4)[None], np.eye(6)[None]),
        "odometry": OdometryChain(np.zeros((0, 2)), np.zeros((0, 4, 4)), np.zeros((0, 6, 6))),
        "readings": RssiReadings([0], [0], [0], [-5.0]),
        "ee_T_sensor": np.eye(4)[None],
        "landmarks_m": np.zeros((1, 3)),
        "strengths_db": np.zeros(1),
        "landmark_priors": LandmarkPriors(np.zeros((1, 3)), np.ones(1), np.zeros(1), np.ones(1)),
        "model": cfg.rssi,
    }
    BatchProblem(**ok)
    with pytest.raises(MeasurementError, match="reading landmark index"):
        BatchProblem(**{**ok, "readings": RssiReadings([0], [1], [0], [-5.0])})
    with pytest.raises(MeasurementError, match="NaN"):
        RssiReadings([0], [0], [0], [math.nan])
    with pytest.raises(MeasurementError, match="shape"):
        BatchProblem(**{**ok, "strengths_db": np.zeros(2)})
    with pytest.raises(ConfigError, match="RssiModel"):
        BatchProblem(**{**ok, "model": object()})
    with pytest.raises(MeasurementError, match="path-loss"):
        PathLossPrior(initial=math.nan, mean=1.5, sigma=0.5)
    with pytest.raises(EstimationError, match="record=True"):
        problem_from_recording(Isam2Estimator(cfg).graph)
    with pytest.raises(ConfigError, match="batch.engine"):
        BatchConfig(engine="fast")
