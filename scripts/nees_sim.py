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

from oio_slam.app.nees import nees_trial, summarise

OUT = Path(__file__).resolve().parent.parent / "out" / "bench"


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenario", default="stillair")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--estimator", choices=("isam2", "ekf"), default="isam2")
    ap.add_argument("--sensor", choices=("mox", "ec"), default="mox")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="first trial seed")
    ap.add_argument("--sensor-lag-steps", type=int, default=0, metavar="D")
    ap.add_argument(
        "--residual-model",
        choices=("inflated", "ar1"),
        default=None,
        help="the estimators' model of correlated readings (default: what trials run)",
    )
    ap.add_argument(
        "--range-calibration",
        default=None,
        metavar="FILE",
        help="range-model TOML (default: the packaged calibration of the scenario and sensor)",
    )
    ap.add_argument("--out", type=Path, default=None, help="output JSON (default under out/bench/)")
    args = ap.parse_args()
    jobs = [
        (
            args.scenario,
            args.estimator,
            args.sensor,
            seed,
            args.sensor_lag_steps,
            args.residual_model,
            args.range_calibration,
        )
        for seed in range(args.seed, args.seed + args.trials)
    ]
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(nees_trial, jobs))
    out = {
        "scenario": args.scenario,
        "estimator": args.estimator,
        "sensor": args.sensor,
        "sensor_lag_steps": args.sensor_lag_steps,
        "residual_model": args.residual_model,
        "range_calibration": args.range_calibration,
        "first_seed": args.seed,
        **summarise(rows),
        "rows": rows,
    }
    tag = "" if args.residual_model is None else f"_{args.residual_model}"
    if args.range_calibration is not None:
        tag += "_" + Path(args.range_calibration).stem
    path = args.out or OUT / f"nees_sim_{args.scenario}_{args.estimator}_{args.sensor}{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "rows"}, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
