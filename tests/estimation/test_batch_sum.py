"""The vectorised batch solver under the summed measurement (every landmark's contribution
added in concentration): its rows against RssiModel.residual_sum and finite differences, one
landmark against the one-landmark measurement, recovery and NEES on summed synthetic data,
and the BatchEstimator switch."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from oio_slam.errors import ConfigError
from oio_slam.estimation import BatchConfig, BatchEstimator, EstimatorConfig
from oio_slam.estimation.batch_solver import (
    BatchProblem,
    BatchSolverConfig,
    LandmarkPriors,
    OdometryChain,
    PathLossPrior,
    PosePriors,
    RssiReadings,
    linearize_rssi,
    problem_from_recording,
    reading_sigmas,
    sensor_positions,
    solve,
)
from oio_slam.estimation.common import reading_sigmas_db
from oio_slam.estimation.summed import fit_sources
from oio_slam.estimation.synthetic import (
    SyntheticTrialConfig,
    arc_sources,
    estimator_config_kwargs,
    make_trial,
    summed_batch_problem,
)
from oio_slam.factors.robust import kernel_loss, kernel_weight
from oio_slam.models.rssi import RssiModel

SUM = BatchSolverConfig(measurement="sum")
ONE = BatchSolverConfig(measurement="one")


def _random_pose(rng: np.random.Generator) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0.0, 1.0, 3)), rng.normal(0.0, 0.3, 3))


def _no_odometry() -> OdometryChain:
    return OdometryChain(np.zeros((0, 2)), np.zeros((0, 4, 4)), np.zeros((0, 6, 6)))


# -- rows ---------------------------------------------------------------------------------
def _random_problem(kernel: str, d0: float, censor: float | None) -> BatchProblem:
    rng = np.random.default_rng(23)
    mounts = (
        gtsam.Pose3(gtsam.Rot3.Expmap(np.array([0.1, -0.2, 0.3])), np.array([0.01, 0.02, 0.10])),
        gtsam.Pose3(gtsam.Rot3(), np.array([0.0, -0.03, 0.08])),
    )
    model = RssiModel(
        n=1.5, sigma_db=1.5, correlation_readings=2.0, min_range_m=1e-3, near_field_m=d0
    ).with_censor_db(censor)
    n, n_lm, r = 6, 3, 60
    poses = np.array([_random_pose(rng).matrix() for _ in range(n)])
    lms = rng.normal(0.0, 0.3, (n_lm, 3))
    a = rng.normal(-16.0, 2.0, n_lm)
    z = rng.normal(-8.0, 4.0, r)
    if censor is not None:
        z[::4] = model.censor_db - 1.0
    return BatchProblem(
        world_T_ee=poses,
        pose_priors=PosePriors(np.arange(n), poses, np.repeat(np.eye(6)[None], n, axis=0)),
        odometry=_no_odometry(),
        readings=RssiReadings(
            rng.integers(0, n, r), rng.integers(0, n_lm, r), rng.integers(0, 2, r), z
        ),
        ee_T_sensor=np.array([m.matrix() for m in mounts]),
        landmarks_m=lms,
        strengths_db=a,
        landmark_priors=LandmarkPriors(lms, np.ones(n_lm), a, np.ones(n_lm)),
        model=model,
        robust_kernel=kernel,
        robust_k=1.5,
    )


def _sensors(prob: BatchProblem, poses: list[gtsam.Pose3]) -> np.ndarray:
    """Each reading's sensor position (R, 3) [m], composed by gtsam."""
    rd = prob.readings
    mounts = [gtsam.Pose3(m) for m in prob.ee_T_sensor]
    return np.array(
        [poses[k].compose(mounts[i]).translation() for k, i in zip(rd.k, rd.i, strict=True)]
    )


@pytest.mark.parametrize(
    ("kernel", "d0", "censor"),
    [("huber", 0.0, None), ("huber", 0.05, -8.0), ("tukey", 0.0, -8.0), ("gaussian", 0.02, None)],
)
def test_summed_rows_equal_residual_sum_and_finite_differences(kernel, d0, censor):
    prob = _random_problem(kernel, d0, censor)
    model, rd = prob.model, prob.readings
    poses = [gtsam.Pose3(m) for m in prob.world_T_ee]
    lms, a, n = prob.landmarks_m, prob.strengths_db, 1.7
    lin = linearize_rssi(prob, prob.world_T_ee, lms, a, n=n, measurement="sum")

    r, d_src, d_a, _ = model.residual_sum(_sensors(prob, poses), lms, a, rd.z_db, n=n)
    sigma, k = model.factor_sigma_db, prob.robust_k
    e = r / sigma
    c = np.sqrt(kernel_weight(e, kernel, k)) / sigma  # d whitened row / d r
    np.testing.assert_allclose(lin.residual, c * r, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(lin.loss, kernel_loss(e, kernel, k), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(lin.d_landmark, c[:, None, None] * d_src, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(lin.d_strength, c[:, None] * d_a, rtol=1e-12, atol=1e-14)
    if censor is not None:  # non-detections both explained (no row) and not
        cen = model.is_censored(rd.z_db)
        explained = np.all(lin.d_strength == 0.0, axis=1)
        assert np.any(cen & explained) and np.any(cen & ~explained)

    def resid(p=poses, l=lms, s=a, nn=n):  # noqa: E741 - l: landmarks
        return model.residual_sum(_sensors(prob, p), l, s, rd.z_db, n=nn)[0]

    h = 1e-6
    for kk in range(len(poses)):  # world_T_ee * Exp(xi), xi = [rotation, translation]
        for q in range(6):
            xi = np.zeros(6)
            xi[q] = h
            plus, minus = list(poses), list(poses)
            plus[kk] = poses[kk].compose(gtsam.Pose3.Expmap(xi))
            minus[kk] = poses[kk].compose(gtsam.Pose3.Expmap(-xi))
            fd = np.where(rd.k == kk, (resid(p=plus) - resid(p=minus)) / (2 * h), 0.0)
            np.testing.assert_allclose(
                np.where(rd.k == kk, lin.d_pose[:, q], 0.0), c * fd, rtol=1e-5, atol=1e-7
            )
    for j in range(len(lms)):
        for q in range(3):
            dl = np.zeros_like(lms)
            dl[j, q] = h
            fd = (resid(l=lms + dl) - resid(l=lms - dl)) / (2 * h)
            np.testing.assert_allclose(lin.d_landmark[:, j, q], c * fd, rtol=1e-5, atol=1e-7)
        da = np.zeros_like(a)
        da[j] = h
        fd = (resid(s=a + da) - resid(s=a - da)) / (2 * h)
        np.testing.assert_allclose(lin.d_strength[:, j], c * fd, rtol=1e-5, atol=1e-7)
    fd = (resid(nn=n + h) - resid(nn=n - h)) / (2 * h)
    np.testing.assert_allclose(lin.d_n, c * fd, rtol=1e-5, atol=1e-7)


def test_one_landmark_sum_equals_one():
    """With a single landmark the summed model is the one-landmark model: rows and the
    optimum agree to rounding (the summed path takes distances squared, the other their
    square roots), with n fixed and estimated."""
    prob, _ = summed_batch_problem(dataclasses.replace(arc_sources(1, 0.0), n_steps=120), seed=3)
    lin1 = linearize_rssi(prob, prob.world_T_ee, prob.landmarks_m, prob.strengths_db, n=1.4)
    lin_s = linearize_rssi(
        prob, prob.world_T_ee, prob.landmarks_m, prob.strengths_db, n=1.4, measurement="sum"
    )
    for a, b in (
        (lin_s.residual, lin1.residual),
        (lin_s.loss, lin1.loss),
        (lin_s.d_pose, lin1.d_pose),
        (lin_s.d_landmark[:, 0], lin1.d_landmark),
        (lin_s.d_strength[:, 0], lin1.d_strength),
        (lin_s.d_n, lin1.d_n),
    ):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)
    for p in (prob, dataclasses.replace(prob, path_loss=PathLossPrior(1.4, 1.5, 0.5))):
        one, summed = solve(p, ONE), solve(p, SUM)
        assert summed.iterations == one.iterations
        assert summed.error_final == pytest.approx(one.error_final, rel=1e-10)
        np.testing.assert_allclose(summed.landmarks_m, one.landmarks_m, rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(summed.strengths_db, one.strengths_db, rtol=0.0, atol=1e-8)
        np.testing.assert_allclose(
            summed.landmark_covariances_m2, one.landmark_covariances_m2, rtol=1e-7
        )
        np.testing.assert_allclose(summed.world_T_ee, one.world_T_ee, rtol=0.0, atol=1e-12)
        if p.path_loss is not None:
            assert summed.path_loss_n == pytest.approx(one.path_loss_n, abs=1e-9)


# -- the optimum ----------------------------------------------------------------------------
def test_summed_optimum_equals_the_scipy_fit_at_known_sensor_positions():
    """Poses pinned by tight priors (sensor positions known), Gaussian kernel: the solver's
    landmarks and strengths are the least-squares fit of oio_slam.estimation.summed (scipy
    Levenberg-Marquardt, its own assembly of the residual_sum rows) with the same priors."""
    tc = dataclasses.replace(arc_sources(3, 0.8), n_steps=150)
    prob, _ = summed_batch_problem(tc, seed=4, pose_sigma_scale=1e-6)
    prob = dataclasses.replace(prob, robust_kernel="gaussian")
    sol = solve(prob, BatchSolverConfig(measurement="sum", relative_tol=1e-14))
    lp = prob.landmark_priors
    ref = fit_sources(
        prob.model,
        sensor_positions(prob, prob.world_T_ee),
        prob.readings.z_db,
        prob.landmarks_m,
        prob.strengths_db,
        association="sum",
        prior_sigma_m=float(lp.position_sigma_m[0]),
        prior_sigma_db=float(lp.strength_sigma_db[0]),
    )
    # scipy stops on its own tolerances a little short of the optimum (a gradient 1e3 x
    # ours here): the same point to a small fraction of a sigma, at no higher cost
    np.testing.assert_allclose(sol.landmarks_m, ref.positions_m, rtol=0.0, atol=2e-5)
    np.testing.assert_allclose(sol.strengths_db, ref.strengths_db, rtol=0.0, atol=1e-4)
    assert sol.error_final <= ref.cost * (1.0 + 1e-12)
    assert np.sqrt(np.linalg.eigvalsh(sol.landmark_covariances_m2).min()) > 1e-3


def test_summed_solver_recovers_every_source_with_consistent_covariances():
    """20 seeded 3-source trials drawn from the summed model (0.28 m between sources,
    full poses): every source within 0.08 m, and the mean NEES of the stacked landmark
    positions (9 dof per problem, their joint marginal) inside the two-sided 95 % band of
    chi2(9 x 20) / 20 = [7.24, 10.95]."""
    from scipy.stats import chi2

    tc = arc_sources(3, 0.8)
    n_problems, dof = 20, 9
    nees, errors = [], []
    for seed in range(n_problems):
        prob, truth = summed_batch_problem(tc, seed)
        sol = solve(prob, SUM)
        assert sol.converged and sol.dense_covariance is not None
        e = (sol.landmarks_m - truth).ravel()
        idx = np.array([4 * j + q for j in range(3) for q in range(3)])
        cov = sol.dense_covariance[np.ix_(idx, idx)]
        np.testing.assert_allclose(cov[:3, :3], sol.landmark_covariances_m2[0], rtol=1e-12)
        nees.append(float(e @ np.linalg.solve(cov, e)))
        errors.append(np.linalg.norm(sol.landmarks_m - truth, axis=1))
    lo, hi = chi2.ppf([0.025, 0.975], dof * n_problems) / n_problems
    assert np.max(errors) < 0.08
    assert lo <= np.mean(nees) <= hi, (np.mean(nees), lo, hi)


def test_heteroscedastic_weights_at_the_nearest_landmark():
    tc = dataclasses.replace(
        arc_sources(2, 0.5), n_steps=150, rssi_sigma_db=2.0, rssi_sigma_near_db=0.5
    )
    prob, truth = summed_batch_problem(tc, seed=2)
    assert prob.model.heteroscedastic
    sol = solve(prob, SUM)
    assert np.max(np.linalg.norm(sol.landmarks_m - truth, axis=1)) < 0.05
    sigmas = reading_sigmas(prob, sol, "sum")
    sensors = sensor_positions(prob, sol.world_T_ee)
    dist = np.linalg.norm(sensors[:, None, :] - sol.landmarks_m[None, :, :], axis=2)
    near = np.argmin(dist, axis=1)
    var = np.trace(sol.landmark_covariances_m2, axis1=1, axis2=2)[near]
    d_near = dist[np.arange(len(near)), near]
    expect = reading_sigmas_db(prob.model, d_near, var, prob.readings.still_s)
    np.testing.assert_array_equal(sigmas, expect)
    assert len(np.unique(sigmas)) > 3  # the weights do vary with distance


# -- the estimator switch ---------------------------------------------------------------
def test_batch_estimator_sum_switch_on_a_recorded_multi_source_trial():
    """Two sources 0.42 m apart: the estimator's own association forms one landmark per
    source; the summed re-solve is the solver's on the recording's summed problem and puts
    both within 3 cm (the one-landmark re-solve of the same recording: 8 and 16 cm)."""
    tc = dataclasses.replace(arc_sources(2, 1.0), n_steps=200)
    trial = make_trial(tc, np.random.default_rng(1))
    base = EstimatorConfig(**estimator_config_kwargs(tc))
    cfg = dataclasses.replace(base, batch=BatchConfig(measurement="sum"))
    est = BatchEstimator(cfg)
    for s in trial.steps:
        est.add_step(s)
    bank = est.bank()
    prob = problem_from_recording(est.recording, "sum")
    leaders = est.manager.leaders()
    assert prob.landmark_ids is not None
    assert set(prob.landmark_ids.tolist()) == leaders
    assert {lm.j for lm in bank.landmarks} <= leaders
    pairs = list(zip(prob.readings.k.tolist(), prob.readings.i.tolist(), strict=True))
    assert len(pairs) == len(set(pairs))  # every reading once
    ref = solve(prob, SUM)
    assert est.result is not None and len(bank.landmarks) == 2
    found = np.array([lm.position_m for lm in bank.landmarks])
    for src in trial.sources_m:  # each source has its landmark
        assert np.min(np.linalg.norm(found - src, axis=1)) < 0.03
    for q, j in enumerate(prob.landmark_ids.tolist()):
        lm = next(x for x in bank.landmarks if x.j == j)
        np.testing.assert_array_equal(lm.position_m, ref.landmarks_m[q])
        np.testing.assert_array_equal(lm.covariance_m2, ref.landmark_covariances_m2[q])
    one = BatchEstimator.from_recording(est.recording, BatchConfig(measurement="one"))
    assert one.config.batch.measurement == "one" and one.bank().landmarks


def test_summed_problem_keeps_each_groups_leader_and_every_reading_once():
    """An arc with little height change leaves a mirror pair alive after 25 steps: "one"
    solves both hypotheses, each with its own copy of the group's readings; "sum" only the
    group's leader, every reading once (two live mirrors summed would count one source
    twice), and its bank holds the leader alone."""
    tc = SyntheticTrialConfig(
        n_steps=25, rssi_sigma_db=1.0, z_amplitude_m=0.02, radial_amplitude_m=0.0
    )
    trial = make_trial(tc, np.random.default_rng(1))
    cfg = EstimatorConfig(**estimator_config_kwargs(tc), batch=BatchConfig(measurement="sum"))
    est = BatchEstimator(cfg)
    for s in trial.steps:
        est.add_step(s)
    live, leaders = est.manager.live_landmarks(), est.manager.leaders()
    assert len(live) == 2 and len(leaders) == 1  # the mirror pair this test is about
    one = problem_from_recording(est.recording)
    summed = problem_from_recording(est.recording, "sum")
    assert one.landmark_ids is not None and summed.landmark_ids is not None
    assert sorted(one.landmark_ids.tolist()) == sorted(live)
    assert summed.landmark_ids.tolist() == sorted(leaders)
    assert len(one.readings.z_db) == 2 * len(summed.readings.z_db)
    pairs = set(zip(summed.readings.k.tolist(), summed.readings.i.tolist(), strict=True))
    assert len(pairs) == len(summed.readings.z_db)
    assert pairs == set(zip(one.readings.k.tolist(), one.readings.i.tolist(), strict=True))
    assert [lm.j for lm in est.bank().landmarks] == sorted(leaders)


def test_measurement_config_is_validated_and_loads_from_toml():
    cfg = EstimatorConfig.from_toml('[estimator.batch]\nmeasurement = "sum"\n')
    assert cfg.batch.measurement == "sum" and cfg.batch.engine == "vectorized"
    assert BatchConfig().measurement == "one"
    with pytest.raises(ConfigError, match="measurement"):
        BatchConfig(measurement="both")
    with pytest.raises(ConfigError, match="vectorized"):
        BatchConfig(engine="gtsam", measurement="sum")
    with pytest.raises(ConfigError, match="measurement"):
        BatchSolverConfig(measurement="all")
