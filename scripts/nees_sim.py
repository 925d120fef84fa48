"""NEES of the best landmark on simulated plume trials (not the synthetic range data of
benchmarks/bench_estimation.py): how honest the online covariance is in the puff plume.

    python scripts/nees_sim.py --scenario stillair --trials 20 --estimator isam2

For every trial, at the last step that has a best landmark, NEES = e' P^-1 e with e the
error to the target source and P the landmark's marginal covariance; chi-square(3) has mean
3 and 95 % below 7.81. Prints and writes out/bench/nees_sim_<scenario>_<estimator>.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from oio_slam.trial import TrialSpec, run_sim_trial

OUT = Path(__file__).resolve().parent.parent / "out" / "bench"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenario", default="stillair")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--estimator", choices=("isam2", "ekf"), default="isam2")
    ap.add_argument("--sensor", choices=("mox", "ec"), default="mox")
    args = ap.parse_args()
    rows = []
    for seed in range(args.trials):
        last = {}
        world = {}

        def on_world(w):
            world["w"] = w

        def on_step(r):
            if r.bank is not None and r.bank.best() is not None:
                last["lm"] = r.bank.best()

        s = run_sim_trial(TrialSpec(algo=args.estimator, sensor=args.sensor, seed=seed, scenario=args.scenario),
                          on_step=on_step, on_world=on_world)
        lm = last.get("lm")
        if lm is None:
            rows.append({"seed": seed, "landmark": False, "success": s["success"]})
            continue
        e = lm.position_m - world["w"].truth.target_m
        nees = float(e @ np.linalg.solve(lm.covariance_m2, e))
        rows.append({"seed": seed, "landmark": True, "success": s["success"], "error_m": float(np.linalg.norm(e)),
                     "sigma_m": lm.sigma_m, "nees": nees})
    with_lm = [r for r in rows if r["landmark"]]
    nees = np.array([r["nees"] for r in with_lm])
    out = {"scenario": args.scenario, "estimator": args.estimator, "sensor": args.sensor, "trials": args.trials,
           "with_landmark": len(with_lm),
           "nees_mean": float(nees.mean()) if nees.size else None,
           "nees_median": float(np.median(nees)) if nees.size else None,
           "share_below_7_81": float(np.mean(nees < 7.81)) if nees.size else None,
           "error_median_m": float(np.median([r["error_m"] for r in with_lm])) if with_lm else None,
           "sigma_median_m": float(np.median([r["sigma_m"] for r in with_lm])) if with_lm else None,
           "rows": rows}
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"nees_sim_{args.scenario}_{args.estimator}_{args.sensor}.json"
    path.write_text(json.dumps(out, indent=2))
    print({k: v for k, v in out.items() if k != "rows"})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
