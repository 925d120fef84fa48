"""Cost of the AR(1) residual model against the inflated one, measured in one run.

    .venv/bin/python benchmarks/bench_ar1.py [--steps 600] [--phi 0.6]

- factor: linearize of one rssi_factor vs one rssi_ar1_factor called from Python (the AR(1)
  factor evaluates a second range, to the previous reading's fixed position);
- isam2: Isam2Estimator.add_step + bank() per step on one synthetic trial with AR(1) noise
  (oio_slam.estimation.synthetic, two sensors), residual_model "inflated" vs "ar1": median,
  p99 and the ratio ar1 / inflated;
- ekf: EkfEstimator.add_step per step, the same two models.
Writes out/bench/ar1.json. Wall times, not for tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gtsam
import numpy as np
from _common import time_per_call, write
from gtsam.symbol_shorthand import A, L, X

from oio_slam.estimation import EkfEstimator, EstimatorConfig, Isam2Estimator
from oio_slam.estimation.synthetic import SyntheticTrialConfig, estimator_config_kwargs, make_trial
from oio_slam.factors import rssi_ar1_factor, rssi_factor
from oio_slam.models.rssi import RssiModel


def factor_costs() -> dict:
    m = RssiModel(a_db=-10.0, n=1.5, sigma_db=2.0, correlation_readings=4.0, residual_model="ar1")
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 2.0)
    mount = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.02, 0.1]))
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(gtsam.Rot3(), np.array([0.2, 0.1, 0.1])))
    v.insert(L(0), np.array([0.35, 0.05, 0.12]))
    v.insert(A(0), np.array([-10.0]))
    keys = (X(0), L(0), A(0))
    plain = rssi_factor(keys, -12.0, m, noise, mount)
    ar1 = rssi_ar1_factor(keys, -12.0, m, noise, mount, (np.array([0.2, 0.12, 0.2]), -11.0, 0.6))
    t_plain = time_per_call(lambda: plain.linearize(v), 2000)
    t_ar1 = time_per_call(lambda: ar1.linearize(v), 2000)
    return {
        "rssi_factor_us": t_plain * 1e6,
        "rssi_ar1_factor_us": t_ar1 * 1e6,
        "ratio": t_ar1 / t_plain,
    }


def _pct(a: list[float]) -> dict:
    x = np.asarray(a) * 1e3
    return {"median_ms": float(np.median(x)), "p99_ms": float(np.percentile(x, 99))}


def step_costs(n_steps: int, phi: float) -> dict:
    tc = SyntheticTrialConfig(n_steps=n_steps, rssi_sigma_db=2.0, rssi_ar1_phi=phi)
    trial = make_trial(tc, np.random.default_rng(0))
    out: dict = {}
    for name, cls in (("isam2", Isam2Estimator), ("ekf", EkfEstimator)):
        for rm in ("inflated", "ar1"):
            kw = estimator_config_kwargs(tc)
            kw["rssi"] = dataclasses.replace(
                kw["rssi"], correlation_readings=(1 + phi) / (1 - phi), residual_model=rm
            )
            est = cls(EstimatorConfig(**kw))
            times = []
            for s in trial.steps:
                t0 = time.perf_counter()
                est.add_step(s)
                est.bank()
                times.append(time.perf_counter() - t0)
            best = est.bank().best()
            out[f"{name}_{rm}"] = {
                **_pct(times),
                "sigma_m": None if best is None else float(best.sigma_m),
                "error_m": None
                if best is None
                else float(np.linalg.norm(best.position_m - trial.sources_m[0])),
            }
        r = out[f"{name}_ar1"]["median_ms"] / out[f"{name}_inflated"]["median_ms"]
        out[f"{name}_ratio_median"] = r
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--phi", type=float, default=0.6)
    args = ap.parse_args()
    figures = {"factor": factor_costs(), "steps": step_costs(args.steps, args.phi)}
    for part, vals in figures.items():
        for k, val in vals.items():
            print(f"{part:7s} {k:24s} {val}")
    write("ar1", {"n_steps": args.steps, "phi": args.phi, **figures})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
