"""NEES of the best landmark on simulated plume trials (not the synthetic range data of
benchmarks/bench_estimation.py): how honest the online covariance is in the puff plume.

    python scripts/nees_sim.py --scenario stillair --trials 40 --estimator isam2 --workers 2

Protocol: closed-loop trials of the landmark seeker that run their full time limit (success
radius 1 mm, so a trial does not stop when the nose passes the source and the estimator keeps
working on what the seeker does next). At every step with a best landmark, NEES = e' P^-1 e,
e the error to the target source, P the landmark's 3x3 marginal covariance.

Reported: for the last step of each trial with a landmark (one sample per trial, independent
across trials), the mean NEES and its two-sided 95 % chi-square band for M trials
(M * mean ~ chi2(3 M), Bar-Shalom's average-NEES test), the share below chi2_3(0.95) = 7.81,
and median error against median sigma; and the same figures over all steps (correlated in
time, so descriptive only). Writes out/bench/nees_sim_<scenario>_<estimator>_<sensor>.json.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy.stats import chi2

OUT = Path(__file__).resolve().parent.parent / "out" / "bench"


def one_trial(args: tuple[str, str, str, int, int]) -> dict:
    from oio_slam.trial import TrialSpec, run_sim_trial

    scenario, estimator, sensor, seed, lag = args
    world, samples = {}, []

    def on_world(w):
        world["w"] = w

    def on_step(r):
        lm = None if r.bank is None else r.bank.best()
        if lm is None:
            return
        e = lm.position_m - world["w"].truth.target_m
        samples.append({"t_s": r.t_s, "nees": float(e @ np.linalg.solve(lm.covariance_m2, e)),
                        "error_m": float(np.linalg.norm(e)), "sigma_m": float(lm.sigma_m)})

    run_sim_trial(TrialSpec(algo=estimator, sensor=sensor, seed=seed, scenario=scenario, success_radius_m=1e-3,
                            sensor_lag_steps=lag),
                  on_step=on_step, on_world=on_world)
    return {"seed": seed, "samples": samples}


def summarise(rows: list[dict], dim: int = 3) -> dict:
    final = [r["samples"][-1] for r in rows if r["samples"]]
    every = [s for r in rows for s in r["samples"]]
    out: dict = {"trials": len(rows), "with_landmark": len(final)}
    if final:
        nees = np.array([s["nees"] for s in final])
        m = len(nees)
        out["final"] = {
            "nees_mean": float(nees.mean()), "nees_median": float(np.median(nees)),
            "nees_mean_band_95": [float(chi2.ppf(0.025, dim * m) / m), float(chi2.ppf(0.975, dim * m) / m)],
            "consistent": bool(chi2.ppf(0.025, dim * m) / m <= nees.mean() <= chi2.ppf(0.975, dim * m) / m),
            "share_below_7_81": float(np.mean(nees < chi2.ppf(0.95, dim))),
            "error_median_m": float(np.median([s["error_m"] for s in final])),
            "sigma_median_m": float(np.median([s["sigma_m"] for s in final])),
        }
        nees_all = np.array([s["nees"] for s in every])
        out["all_steps"] = {"samples": len(nees_all), "nees_mean": float(nees_all.mean()),
                            "nees_median": float(np.median(nees_all)),
                            "share_below_7_81": float(np.mean(nees_all < chi2.ppf(0.95, dim)))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="stillair")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--estimator", choices=("isam2", "ekf"), default="isam2")
    ap.add_argument("--sensor", choices=("mox", "ec"), default="mox")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="first trial seed")
    ap.add_argument("--sensor-lag-steps", type=int, default=0, metavar="D")
    ap.add_argument("--out", type=Path, default=None, help="output JSON (default under out/bench/)")
    args = ap.parse_args()
    jobs = [(args.scenario, args.estimator, args.sensor, seed, args.sensor_lag_steps)
            for seed in range(args.seed, args.seed + args.trials)]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(one_trial, jobs))
    out = {"scenario": args.scenario, "estimator": args.estimator, "sensor": args.sensor,
           "sensor_lag_steps": args.sensor_lag_steps, "first_seed": args.seed, **summarise(rows), "rows": rows}
    path = args.out or OUT / f"nees_sim_{args.scenario}_{args.estimator}_{args.sensor}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
