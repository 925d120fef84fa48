"""Batch re-optimisation cost: the vectorised solver vs CustomFactor LM vs compiled GTSAM LM.

    .venv/bin/python benchmarks/bench_batch.py [--sizes 1000 3000 10000] [--sources 1 5]
        [--custom-max-poses 3000]

Per case (n_poses x n_sources), the poses and odometry of one synthetic trial
(oio_slam.estimation.synthetic) turned into one graph shape: an FK prior on every pose,
odometry between consecutive poses, every reading on its pose and its nearest true source
(true association; the reading drawn from the RSSI model of that source alone, so the problem
is well posed for every solver), landmarks started 5 cm and 3 dB off the truth with loose
priors. Three solvers on it, in the same run:
- vectorized: oio_slam.estimation.batch_solver.solve (marginals included);
- custom_lm: today's batch path, per-reading RSSI CustomFactors (batch_solver.factor_graph)
  under oio_slam.estimation.lm.levenberg_marquardt, marginals by GaussianFactorGraph.marginal
  (skipped above --custom-max-poses: it takes minutes at 10,000 poses);
- compiled_lm: gtsam.LevenbergMarquardtOptimizer on the same shape with the compiled
  RangeFactorWithTransform3D (range and its sigma from RSSI by the model at the true
  strength, RssiModel.range_from_rssi; no strength variables), marginals as above.
All stop at a relative error decrease of 1e-7. Ratios = vectorized / baseline wall time
(solve + marginals; the vectorised time includes building its GTSAM pose graph from the
plain problem, the baselines' graph building is not timed), in wall and in process CPU time
(on a shared machine the CPU ratio is the steadier figure). Writes out/bench/batch.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import gtsam
import numpy as np
from _common import write

from oio_slam.estimation import EstimatorConfig
from oio_slam.estimation.batch import landmark_covariances
from oio_slam.estimation.batch_solver import (
    BatchProblem,
    LandmarkPriors,
    OdometryChain,
    PosePriors,
    RssiReadings,
    factor_graph,
    pose_graph,
    solve,
)
from oio_slam.estimation.lm import levenberg_marquardt
from oio_slam.estimation.synthetic import SyntheticTrialConfig, estimator_config_kwargs, make_trial
from oio_slam.factors import L, X, range_factor

RELATIVE_TOL = 1e-7
MAX_ITERATIONS = 50


def trial_config(n_steps: int, n_sources: int) -> SyntheticTrialConfig:
    """The trials of benchmarks/bench_estimation.py: sources on an arc in front of the arm."""
    if n_sources == 1:
        return SyntheticTrialConfig(n_steps=n_steps, rssi_sigma_db=2.0)
    phis = np.linspace(-1.0, 1.0, n_sources)
    src = tuple((0.36 * math.cos(p), 0.36 * math.sin(p), 0.12) for p in phis)
    return SyntheticTrialConfig(
        n_steps=n_steps,
        rssi_sigma_db=2.0,
        sources_m=src,
        strengths_db=tuple(-10.0 - j for j in range(n_sources)),
    )


def make_problem(tc: SyntheticTrialConfig, seed: int) -> BatchProblem:
    rng = np.random.default_rng(seed)
    trial = make_trial(tc, rng)
    cfg = EstimatorConfig(**estimator_config_kwargs(tc))
    model = cfg.rssi
    steps = trial.steps
    poses = np.array([s.world_T_ee.matrix() for s in steps])
    n = len(steps)
    sig = np.array([cfg.priors.rot_sigma_rad] * 3 + [cfg.priors.trans_sigma_m] * 3)
    priors = PosePriors(np.arange(n), poses, np.repeat(np.diag(sig**2)[None], n, axis=0))
    odo = OdometryChain(
        np.array([(k - 1, k) for k in range(1, n)]).reshape(-1, 2),
        np.array([s.odometry.ee0_T_ee1.matrix() for s in steps[1:]]).reshape(-1, 4, 4),
        np.array([s.odometry.covariance for s in steps[1:]]).reshape(-1, 6, 6),
    )
    strengths = np.array(tc.strengths_db)
    rk, rj, ri, rz = [], [], [], []
    for s, truth in zip(steps, trial.true_world_T_ee, strict=True):
        for i, mount in enumerate(cfg.mounts):
            d = np.linalg.norm(trial.sources_m - truth.compose(mount).translation(), axis=1)
            j = int(np.argmin(d))
            rk.append(s.k)
            rj.append(j)
            ri.append(i)
            rz.append(float(model.predict(d[j], strengths[j])) + rng.normal(0.0, tc.rssi_sigma_db))
    n_lm = len(trial.sources_m)
    lms = trial.sources_m + rng.normal(0.0, 0.05 / math.sqrt(3.0), (n_lm, 3))
    a0 = strengths + rng.normal(0.0, 3.0, n_lm)
    return BatchProblem(
        world_T_ee=poses,
        pose_priors=priors,
        odometry=odo,
        readings=RssiReadings(np.array(rk), np.array(rj), np.array(ri), np.array(rz)),
        ee_T_sensor=np.array([m.matrix() for m in cfg.mounts]),
        landmarks_m=lms,
        strengths_db=a0,
        landmark_priors=LandmarkPriors(
            lms,
            np.full(n_lm, cfg.priors.landmark_sigma_m),
            a0,
            np.full(n_lm, cfg.priors.strength_sigma_db),
        ),
        model=model,
        robust_kernel=cfg.robust.kernel,
        robust_k=cfg.robust_factor_k,
    )


def compiled_graph(
    problem: BatchProblem, tc: SyntheticTrialConfig
) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The same shape with RangeFactorWithTransform3D (range and sigma from RSSI by the
    problem's model at the true A)."""
    g = pose_graph(problem)
    values = gtsam.Values()
    for k, m in enumerate(problem.world_T_ee):
        values.insert(X(k), gtsam.Pose3(m))
    lp = problem.landmark_priors
    for j, p in enumerate(problem.landmarks_m):
        values.insert(L(j), p)
        g.add(
            gtsam.PriorFactorPoint3(
                L(j), lp.position_m[j], gtsam.noiseModel.Isotropic.Sigma(3, lp.position_sigma_m[j])
            )
        )
    mounts = [gtsam.Pose3(m) for m in problem.ee_T_sensor]
    rd = problem.readings
    at_true_a = [dataclasses.replace(problem.model, a_db=a) for a in tc.strengths_db]
    for k, j, i, z in zip(
        rd.k.tolist(), rd.j.tolist(), rd.i.tolist(), rd.z_db.tolist(), strict=True
    ):
        r = at_true_a[j].range_from_rssi(z)
        g.add(range_factor(X(k), L(j), r.range_m, r.sigma_m, mounts[i], "huber", problem.robust_k))
    return g, values


def run_vectorized(problem: BatchProblem) -> dict:
    c0, t0 = time.process_time(), time.perf_counter()
    sol = solve(problem)
    c1, t1 = time.process_time(), time.perf_counter()
    return {
        "s": t1 - t0,
        "cpu_s": c1 - c0,
        "iterations": sol.iterations,
        "error_final": sol.error_final,
        "landmarks_m": sol.landmarks_m,
        "cov": sol.landmark_covariances_m2,
    }


def run_custom(problem: BatchProblem) -> dict:
    g, init = factor_graph(problem)
    n_lm = len(problem.landmarks_m)
    c0, t0 = time.process_time(), time.perf_counter()
    res = levenberg_marquardt(g, init, max_iterations=MAX_ITERATIONS, relative_tol=RELATIVE_TOL)
    t1 = time.perf_counter()
    covs = landmark_covariances(g.linearize(res.values), [L(j) for j in range(n_lm)])
    c2, t2 = time.process_time(), time.perf_counter()
    return {
        "s": t2 - t0,
        "cpu_s": c2 - c0,
        "lm_s": t1 - t0,
        "iterations": res.iterations,
        "error_final": res.error_final,
        "landmarks_m": np.array([res.values.atPoint3(L(j)) for j in range(n_lm)]),
        "cov": np.array([covs[L(j)] for j in range(n_lm)]),
    }


def run_compiled(problem: BatchProblem, tc: SyntheticTrialConfig) -> dict:
    g, init = compiled_graph(problem, tc)
    n_lm = len(problem.landmarks_m)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(MAX_ITERATIONS)
    params.setRelativeErrorTol(RELATIVE_TOL)
    c0, t0 = time.process_time(), time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(g, init, params)
    values = opt.optimize()
    t1 = time.perf_counter()
    landmark_covariances(g.linearize(values), [L(j) for j in range(n_lm)])
    c2, t2 = time.process_time(), time.perf_counter()
    return {"s": t2 - t0, "cpu_s": c2 - c0, "lm_s": t1 - t0, "iterations": int(opt.iterations())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000])
    ap.add_argument("--sources", type=int, nargs="+", default=[1, 5])
    ap.add_argument(
        "--custom-max-poses",
        type=int,
        default=3000,
        help="run the CustomFactor LM only up to this many poses (minutes at 10000)",
    )
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cases = []
    for n in args.sizes:
        for ns in args.sources:
            tc = trial_config(n, ns)
            problem = make_problem(tc, args.seed)
            ours = run_vectorized(problem)
            comp = run_compiled(problem, tc)
            case = {
                "n_poses": n,
                "n_sources": ns,
                "n_readings": len(problem.readings.z_db),
                "vectorized": {k: ours[k] for k in ("s", "cpu_s", "iterations", "error_final")},
                "compiled_lm": comp,
                "ratio_vs_compiled": ours["s"] / comp["s"],
                "cpu_ratio_vs_compiled": ours["cpu_s"] / comp["cpu_s"],
            }
            line = (
                f"N={n:6d} sources={ns}: vectorized {ours['s']:.2f} s (cpu {ours['cpu_s']:.2f} s, "
                f"{ours['iterations']} it) | compiled LM {comp['s']:.2f} s "
                f"(cpu {comp['cpu_s']:.2f} s, "
                f"{comp['iterations']} it), ratio {case['ratio_vs_compiled']:.2f} "
                f"(cpu {case['cpu_ratio_vs_compiled']:.2f})"
            )
            if n <= args.custom_max_poses:
                cust = run_custom(problem)
                dpos = float(
                    np.max(np.linalg.norm(cust["landmarks_m"] - ours["landmarks_m"], axis=1))
                )
                dcov = float(np.max(np.abs(ours["cov"] / cust["cov"] - 1.0)))
                case["custom_lm"] = {
                    k: cust[k] for k in ("s", "cpu_s", "lm_s", "iterations", "error_final")
                }
                case["ratio_vs_custom"] = ours["s"] / cust["s"]
                case["max_landmark_diff_m"] = dpos
                case["max_cov_rel_diff"] = dcov
                line += (
                    f" | custom LM {cust['s']:.2f} s ({cust['iterations']} it), ratio "
                    f"{case['ratio_vs_custom']:.3f}; same optimum: landmarks within {dpos:.1e} m, "
                    f"covariances within {dcov:.1e}"
                )
            else:
                line += " | custom LM skipped (--custom-max-poses)"
            print(line, flush=True)
            cases.append(case)
    write(
        "batch",
        {
            "cases": cases,
            "machine_note": "2 shared cores; wall times",
            "relative_tol": RELATIVE_TOL,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
