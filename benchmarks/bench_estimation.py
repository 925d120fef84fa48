"""Estimation benchmarks: online step latency, ranking, batch and EKF cost.

    .venv/bin/python benchmarks/bench_estimation.py [--sizes 600 10000] [--budget-s 60]
        [--optimizer dogleg] [--seed-sources 0.05]

Per case (n_poses x n_sources), on one synthetic trial (oio_slam.estimation.synthetic):
- ours: Isam2Estimator.add_step (median, p99) and bank() (ranking by marginals) per step;
- bare_custom: plain gtsam.ISAM2 fed the same kind of factors (odometry + one RSSI
  CustomFactor per reading, true association, values at truth), update + calculateEstimate;
- bare_builtin: plain gtsam.ISAM2 with the built-in RangeFactorWithTransform3D instead;
both with GTSAM's default ISAM2Params, and with --bare-matched also with our smoother's
settings (bare_*_matched: dogleg when ours runs dogleg, relinearisation checked every update);
all baselines in the same run; a baseline stops after --budget-s and is then compared on the
same prefix of steps (ratio = ours / baseline on median step time).
The multi-source trials' readings add in concentration (oio_slam.estimation.synthetic), which
the one-landmark-per-reading initialisation does not split into one landmark per source (one
landmark forms, at a compromise position with a strength well above any source's);
--seed-sources SIGMA_M proposes every true source as a landmark after the first step
(Isam2Estimator.propose, outside the timed calls), so the step is timed with every source live.
Plus: batch LM (+ marginals) over the whole recorded trial, the batch estimator standing
alone (its own association pass over the steps, then one solve), and the EKF step cost.
best_error_m: the distance [m] from the first-ranked landmark to the nearest true source
(with several sources, the one it found).
Writes out/bench/estimation.json and prints a table. Wall times, and the process CPU time of
each step beside them (steadier than wall time on a shared machine); not for tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import gtsam
import numpy as np

from oio_slam.estimation import BatchEstimator, EkfEstimator, EstimatorConfig, Isam2Estimator
from oio_slam.estimation.isam2 import smoother_params
from oio_slam.estimation.synthetic import SyntheticTrialConfig, estimator_config_kwargs, make_trial
from oio_slam.factors import (
    odometry_factor,
    pose_prior_factor,
    range_factor,
    robust_noise,
    rssi_factor,
)
from oio_slam.models.rssi import RssiModel
from oio_slam.types import LandmarkProposal


def trial_config(n_steps: int, n_sources: int) -> SyntheticTrialConfig:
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


def pct(a: list[float]) -> dict:
    x = np.asarray(a) * 1e3
    return {
        "median_ms": float(np.median(x)),
        "p99_ms": float(np.percentile(x, 99)),
        "max_ms": float(x.max()),
        "steps": int(len(x)),
    }


def nearest_source_error_m(position_m: np.ndarray, sources_m: np.ndarray) -> float:
    """Distance [m] from position_m (3,) to the nearest of sources_m (S, 3)."""
    d = np.linalg.norm(np.asarray(sources_m, dtype=float).reshape(-1, 3) - position_m, axis=1)
    return float(np.min(d))


def source_proposals(tc: SyntheticTrialConfig, sigma_m: float) -> list[LandmarkProposal]:
    """One landmark proposal per true source: its position with an isotropic sigma_m [m] and
    its strength with a 3 dB sigma (what the bare baselines start from: the truth)."""
    return [
        LandmarkProposal(np.array(p, dtype=np.float64), np.eye(3) * sigma_m**2, a, 3.0)
        for p, a in zip(tc.sources_m, tc.strengths_db, strict=True)
    ]


def run_ours(
    trial, cfg: EstimatorConfig, proposals: list[LandmarkProposal] | None = None
) -> tuple[Isam2Estimator, list[float], list[float], list[float]]:
    """Time add_step (wall and process CPU [s]) and bank() (wall) per step; proposals: seeded
    after the first step (through Isam2Estimator.propose, outside the timed calls)."""
    est = Isam2Estimator(cfg, record=True)
    step_t, step_cpu, bank_t = [], [], []
    for s in trial.steps:
        c0 = time.process_time()
        t0 = time.perf_counter()
        est.add_step(s)
        t1 = time.perf_counter()
        step_cpu.append(time.process_time() - c0)
        est.bank()
        t2 = time.perf_counter()
        step_t.append(t1 - t0)
        bank_t.append(t2 - t1)
        if s.k == 0:
            for prop in proposals or []:
                if est.propose(prop) is None:
                    raise SystemExit(f"the estimator refused the proposal at {prop.position_m}")
    return est, step_t, step_cpu, bank_t


def bare_params(cfg: EstimatorConfig, matched: bool) -> gtsam.ISAM2Params:
    """GTSAM's default ISAM2Params (Gauss-Newton, relinearise every 10th update), or, matched,
    the settings our smoother runs with (isam2.smoother_params)."""
    return smoother_params(cfg.isam2) if matched else gtsam.ISAM2Params()


def run_bare(
    trial, cfg: EstimatorConfig, kind: str, budget_s: float, matched: bool = False
) -> tuple[list[float], list[float]]:
    """Plain ISAM2, same factor stream, true association and initial values at truth: wall and
    process CPU times [s] of update + calculateEstimate per step (settings: bare_params)."""
    isam = gtsam.ISAM2(bare_params(cfg, matched))
    src = trial.sources_m
    noise = robust_noise(cfg.rssi.sigma_db, cfg.robust.kernel, cfg.robust.k)  # type: ignore[arg-type]
    A0 = -10.0
    L = [gtsam.symbol("l", j) for j in range(len(src))]
    Akey = [gtsam.symbol("a", j) for j in range(len(src))]
    times: list[float] = []
    cpu: list[float] = []
    t_start = time.perf_counter()
    for s, true_pose in zip(trial.steps, trial.true_world_T_ee, strict=True):
        g = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        x = gtsam.symbol("x", s.k)
        if s.k == 0:
            g.add(
                pose_prior_factor(
                    x, s.world_T_ee, cfg.priors.rot_sigma_rad, cfg.priors.trans_sigma_m
                )
            )
            for j in range(len(src)):
                v.insert(L[j], src[j])
                g.add(
                    gtsam.PriorFactorPoint3(L[j], src[j], gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
                )
                if kind == "custom":
                    v.insert(Akey[j], np.array([A0 - j]))
                    g.add(
                        gtsam.PriorFactorVector(
                            Akey[j], np.array([A0 - j]), gtsam.noiseModel.Isotropic.Sigma(1, 10.0)
                        )
                    )
        else:
            g.add(odometry_factor(gtsam.symbol("x", s.k - 1), x, s.odometry))
        v.insert(x, true_pose)
        for o in s.observations:
            p = true_pose.compose(cfg.mounts[o.sensor_id]).translation()
            j = int(np.argmin(np.linalg.norm(src - p, axis=1)))
            if kind == "custom":
                g.add(
                    rssi_factor(
                        (x, L[j], Akey[j]), o.rssi, cfg.rssi, noise, cfg.mounts[o.sensor_id]
                    )
                )
            else:
                g.add(
                    range_factor(
                        x,
                        L[j],
                        o.range_m,
                        o.range_sigma_m,
                        cfg.mounts[o.sensor_id],
                        cfg.robust.kernel,
                        cfg.robust.k,
                    )
                )  # type: ignore[arg-type]
        c0 = time.process_time()
        t0 = time.perf_counter()
        isam.update(g, v)
        isam.calculateEstimate()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if time.perf_counter() - t_start > budget_s:
            break
    return times, cpu


def factor_costs() -> dict:
    """Per-factor linearisation cost [us]: our RSSI CustomFactor vs the built-in range factor,
    called from Python (graph.linearize with a Python-owned Values) and from inside GTSAM's
    own LM (one iteration; GTSAM copies the Values into every Python factor call)."""
    out = {}
    mount = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.1]))
    noise = robust_noise(2.0, "huber", 2.0)
    model = RssiModel(n=1.5, min_range_m=1e-3)
    for n in (100, 1000, 10000):
        v = gtsam.Values()
        g_c = gtsam.NonlinearFactorGraph()
        g_b = gtsam.NonlinearFactorGraph()
        lk, ak = gtsam.symbol("l", 0), gtsam.symbol("a", 0)
        v.insert(lk, np.array([0.35, 0.05, 0.12]))
        v.insert(ak, np.array([-10.0]))
        g_c.add(
            gtsam.PriorFactorPoint3(
                lk, np.array([0.35, 0.05, 0.12]), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
            )
        )
        g_c.add(
            gtsam.PriorFactorVector(
                ak, np.array([-10.0]), gtsam.noiseModel.Isotropic.Sigma(1, 10.0)
            )
        )
        g_b.add(
            gtsam.PriorFactorPoint3(
                lk, np.array([0.35, 0.05, 0.12]), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
            )
        )
        for k in range(n):
            x = gtsam.symbol("x", k)
            pose = gtsam.Pose3(
                gtsam.Rot3.Rz(0.001 * k),
                np.array([0.3 * math.cos(0.01 * k), 0.3 * math.sin(0.01 * k), 0.2]),
            )
            v.insert(x, pose)
            prior = gtsam.PriorFactorPose3(x, pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-3))
            g_c.add(prior)
            g_b.add(prior)
            g_c.add(rssi_factor((x, lk, ak), -5.0, model, noise, mount))
            g_b.add(gtsam.RangeFactorWithTransform3D(x, lk, 0.2, noise, mount))
        t0 = time.perf_counter()
        g_c.linearize(v)
        t1 = time.perf_counter()
        g_b.linearize(v)
        t2 = time.perf_counter()
        row = {
            "python_linearize_custom_us": (t1 - t0) / n * 1e6,
            "python_linearize_builtin_us": (t2 - t1) / n * 1e6,
        }
        if n <= 1000:
            for name, g in (("custom", g_c), ("builtin", g_b)):
                params = gtsam.LevenbergMarquardtParams()
                params.setMaxIterations(1)
                t0 = time.perf_counter()
                gtsam.LevenbergMarquardtOptimizer(g, v, params).optimize()
                row[f"gtsam_lm_1iter_{name}_us_per_factor"] = (time.perf_counter() - t0) / n * 1e6
        out[str(n)] = row
        print(
            f"factor cost N={n}: " + ", ".join(f"{k} {val:.1f}" for k, val in row.items()),
            flush=True,
        )
    return out


def nees_figures(n_trials: int) -> dict:
    """NEES of the best landmark over seeded synthetic trials, for each estimator and noise."""
    from oio_slam.estimation import make_estimator

    out = {}
    for sigma_db, n_steps in ((1.0, 30), (2.0, 30), (1.0, 60), (2.0, 60), (3.0, 60)):
        for name in ("isam2", "batch", "ekf"):
            vals, errs = [], []
            for seed in range(n_trials):
                tc = SyntheticTrialConfig(n_steps=n_steps, rssi_sigma_db=sigma_db)
                tr = make_trial(tc, np.random.default_rng(50_000 + seed))
                est = make_estimator(name, EstimatorConfig(**estimator_config_kwargs(tc)))
                for s in tr.steps:
                    est.add_step(s)
                b = est.bank().best()
                if b is None:
                    vals.append(math.inf)
                    continue
                e = b.position_m - tr.sources_m[0]
                vals.append(float(e @ np.linalg.solve(b.covariance_m2, e)))
                errs.append(float(np.linalg.norm(e)))
            v = np.array(vals)
            key = f"{name}_sigma{sigma_db:g}dB_{n_steps}steps"
            out[key] = {
                "trials": n_trials,
                "no_landmark": int(np.sum(~np.isfinite(v))),
                "nees_mean": float(np.mean(v[np.isfinite(v)])),
                "nees_median": float(np.median(v)),
                "frac_below_chi2_3_95": float(np.mean(v < 7.815)),
                "error_median_m": float(np.median(errs)) if errs else None,
            }
            r = out[key]
            print(
                f"NEES {key}: mean {r['nees_mean']:.2f} median {r['nees_median']:.2f} "
                f"(chi2(3): 3.00, 2.37) below 7.81: {r['frac_below_chi2_3_95']:.2f} (0.95) "
                f"error median {r['error_median_m']:.3f} m, no landmark {r['no_landmark']}",
                flush=True,
            )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[600, 10000])
    ap.add_argument("--sources", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--budget-s", type=float, default=60.0)
    ap.add_argument("--out", default="out/bench/estimation.json")
    ap.add_argument(
        "--fk-prior-sigma",
        type=float,
        default=None,
        help="give every pose an absolute FK prior with this sigma [m, rad]",
    )
    ap.add_argument(
        "--optimizer",
        choices=("gauss_newton", "dogleg"),
        default="gauss_newton",
        help="our iSAM2's step (the trials use dogleg); the bare GTSAM baseline keeps "
        "Gauss-Newton unless --bare-matched",
    )
    ap.add_argument(
        "--bare-matched",
        action="store_true",
        help="also time the bare GTSAM baselines with our smoother's settings (optimizer, "
        "relinearisation thresholds, relinearisation at every update, factor slot reuse)",
    )
    ap.add_argument(
        "--seed-sources",
        type=float,
        default=None,
        metavar="SIGMA_M",
        help="multi-source cases: propose every true source as a landmark after the first "
        "step (prior sigma SIGMA_M [m]); their readings add in concentration, which the "
        "one-landmark-per-reading pool does not resolve into separate landmarks",
    )
    ap.add_argument("--nees", type=int, default=0, help="also run N seeded NEES trials per setting")
    ap.add_argument("--only-nees", action="store_true")
    args = ap.parse_args()
    results: dict = {"cases": [], "machine_note": "2 shared cores; wall times"}
    if args.sizes and not args.only_nees:
        results["factor_costs"] = factor_costs()
    if args.nees or args.only_nees:
        results["nees"] = nees_figures(args.nees or 50)
    if args.only_nees:
        args.sizes = []
    for n in args.sizes:
        for ns in args.sources:
            tc = trial_config(n, ns)
            trial = make_trial(tc, np.random.default_rng(0))
            kw = estimator_config_kwargs(tc)
            kw["priors"] = dataclasses.replace(
                kw["priors"],
                fk_trans_sigma_m=args.fk_prior_sigma,
                fk_rot_sigma_rad=args.fk_prior_sigma,
            )
            kw["isam2"] = dataclasses.replace(kw["isam2"], optimizer=args.optimizer)
            cfg = EstimatorConfig(**kw)
            seeded = args.seed_sources is not None and ns > 1
            props = source_proposals(tc, args.seed_sources) if seeded else None
            est, st, sc, bt = run_ours(trial, cfg, props)
            case: dict = {
                "n_poses": n,
                "n_sources": ns,
                "n_landmarks_found": len(est.bank().landmarks),
                "seed_sources_sigma_m": args.seed_sources if seeded else None,
            }
            case["ours_step"] = pct(st)
            case["ours_step_cpu"] = pct(sc)
            case["ours_bank"] = pct(bt)
            best = est.bank().best()
            case["best_sigma_m"] = best.sigma_m if best else None
            case["fk_prior_sigma"] = args.fk_prior_sigma
            case["optimizer"] = args.optimizer
            case["best_error_m"] = (
                nearest_source_error_m(best.position_m, trial.sources_m) if best else None
            )
            kinds = [("custom", False), ("builtin", False)]
            if args.bare_matched:
                kinds += [("custom", True), ("builtin", True)]
            for base, matched in kinds:
                kind = f"{base}_matched" if matched else base
                bare, bare_cpu = run_bare(trial, cfg, base, args.budget_s, matched)
                m = len(bare)
                case[f"bare_{kind}"] = pct(bare)
                case[f"bare_{kind}_cpu"] = pct(bare_cpu)
                case[f"ratio_vs_bare_{kind}"] = float(np.median(st[:m]) / np.median(bare))
                case[f"ratio_vs_bare_{kind}_p99"] = float(
                    np.percentile(st[:m], 99) / np.percentile(bare, 99)
                )
                case[f"ratio_vs_bare_{kind}_cpu"] = float(np.median(sc[:m]) / np.median(bare_cpu))
            if n == max(args.sizes):
                b = BatchEstimator.from_online(est)
                t0 = time.perf_counter()
                res = b.optimize()
                t1 = time.perf_counter()
                b.bank()
                t2 = time.perf_counter()
                case["batch"] = {
                    "lm_s": t1 - t0,
                    "lm_plus_marginals_s": t2 - t0,
                    "iterations": res.iterations,
                    "n_factors": int(b.graph()[0].size()),
                }
                # the batch estimator standing alone: its own association pass, one solve
                sb = BatchEstimator(cfg)
                t0 = time.perf_counter()
                for s in trial.steps:
                    sb.add_step(s)
                t1 = time.perf_counter()
                sbank = sb.bank()
                t2 = time.perf_counter()
                sbest = sbank.best()
                case["batch_standalone"] = {
                    "add_steps_s": t1 - t0,
                    "solve_plus_marginals_s": t2 - t1,
                    "ratio_vs_online_add_steps": (t1 - t0) / float(np.sum(st)),
                    "n_landmarks_found": len(sbank.landmarks),
                    "best_error_m": (
                        nearest_source_error_m(sbest.position_m, trial.sources_m) if sbest else None
                    ),
                }
            ekf = EkfEstimator(cfg)
            et = []
            for s in trial.steps:
                t0 = time.perf_counter()
                ekf.add_step(s)
                ekf.bank()
                et.append(time.perf_counter() - t0)
            case["ekf_step"] = pct(et)
            results["cases"].append(case)
            print(
                f"N={n:6d} sources={ns}: ours {case['ours_step']['median_ms']:.2f} ms median, "
                f"{case['ours_step']['p99_ms']:.2f} ms p99 "
                f"(CPU {case['ours_step_cpu']['median_ms']:.2f}/"
                f"{case['ours_step_cpu']['p99_ms']:.2f}) | "
                f"bank {case['ours_bank']['median_ms']:.3f} ms | "
                f"bare custom {case['bare_custom']['median_ms']:.2f}/"
                f"{case['bare_custom']['p99_ms']:.2f} ms "
                f"({case['bare_custom']['steps']} steps), "
                f"ratio {case['ratio_vs_bare_custom']:.2f} "
                f"(CPU {case['ratio_vs_bare_custom_cpu']:.2f}) | "
                f"bare builtin {case['bare_builtin']['median_ms']:.2f}/"
                f"{case['bare_builtin']['p99_ms']:.2f} ms "
                f"({case['bare_builtin']['steps']} steps), "
                f"ratio {case['ratio_vs_bare_builtin']:.2f} "
                f"(CPU {case['ratio_vs_bare_builtin_cpu']:.2f}) | "
                + "".join(
                    f"bare {k} matched {case[f'bare_{k}_matched']['median_ms']:.2f}/"
                    f"{case[f'bare_{k}_matched']['p99_ms']:.2f} ms "
                    f"({case[f'bare_{k}_matched']['steps']} steps), "
                    f"ratio {case[f'ratio_vs_bare_{k}_matched']:.2f} "
                    f"(CPU {case[f'ratio_vs_bare_{k}_matched_cpu']:.2f}) | "
                    for k in ("custom", "builtin")
                    if f"bare_{k}_matched" in case
                )
                + f"ekf {case['ekf_step']['median_ms']:.3f} ms | "
                f"landmarks {case['n_landmarks_found']}"
                + (
                    f" | batch LM {case['batch']['lm_s']:.1f} s "
                    f"(+marginals {case['batch']['lm_plus_marginals_s']:.1f} s)"
                    if "batch" in case
                    else ""
                ),
                flush=True,
            )
    out = Path(
        args.out if not args.only_nees else str(Path(args.out).with_name("estimation_nees.json"))
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
