"""NEES of the best landmark on simulated plume trials: is the online covariance honest?

Protocol (scripts/nees_sim.py, docs/results/nees-sim.md): closed-loop trials of a landmark
seeker that run their full time limit (success radius 1 mm, so a trial does not stop when the
nose passes the source). At every step with a best landmark, NEES = e' P^-1 e, e the error to
the target source, P the landmark's 3x3 marginal covariance. :func:`summarise` tests the mean
of the last sample of each trial (independent across trials) against the two-sided 95 %
chi-square band of M trials (M * mean ~ chi2(3 M), Bar-Shalom's average-NEES test).
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2


def nees_trial(args: tuple) -> dict:
    """One full-length trial (scenario, estimator, sensor, seed, sensor_lag_steps[,
    residual_model[, range_calibration]]): the best landmark's NEES, error and sigma at every
    step that has one. residual_model ("inflated" or "ar1", RssiModel.residual_model) is
    applied over the calibrated range model; without it the trial runs the default.
    range_calibration: a range-model TOML path (None: the packaged calibration). A tuple
    argument, so it maps over a process pool."""
    from oio_slam.app.trial import TrialConfig, TrialSpec, run_sim_trial

    scenario, estimator, sensor, seed, lag = args[:5]
    residual = args[5] if len(args) > 5 else None
    calibration = args[6] if len(args) > 6 else None
    world, samples = {}, []

    def on_world(w):
        world["w"] = w

    def on_step(r):
        lm = None if r.bank is None else r.bank.best()
        if lm is None:
            return
        e = lm.position_m - world["w"].truth.target_m
        samples.append(
            {
                "t_s": r.t_s,
                "nees": float(e @ np.linalg.solve(lm.covariance_m2, e)),
                "error_m": float(np.linalg.norm(e)),
                "sigma_m": float(lm.sigma_m),
            }
        )

    spec = TrialSpec(
        algo=estimator,
        sensor=sensor,
        seed=seed,
        scenario=scenario,
        success_radius_m=1e-3,
        sensor_lag_steps=lag,
        range_calibration=calibration,
    )
    table = {} if residual is None else {"rssi": {"residual_model": residual}}
    run_sim_trial(TrialConfig(trial=spec, estimator=table), on_step=on_step, on_world=on_world)
    return {"seed": seed, "samples": samples}


def summarise(rows: list[dict], dim: int = 3) -> dict:
    """Final-sample and all-steps NEES figures of :func:`nees_trial` rows."""
    final = [r["samples"][-1] for r in rows if r["samples"]]
    every = [s for r in rows for s in r["samples"]]
    out: dict = {"trials": len(rows), "with_landmark": len(final)}
    if final:
        nees = np.array([s["nees"] for s in final])
        m = len(nees)
        out["final"] = {
            "nees_mean": float(nees.mean()),
            "nees_median": float(np.median(nees)),
            "nees_mean_band_95": [
                float(chi2.ppf(0.025, dim * m) / m),
                float(chi2.ppf(0.975, dim * m) / m),
            ],
            "consistent": bool(
                chi2.ppf(0.025, dim * m) / m <= nees.mean() <= chi2.ppf(0.975, dim * m) / m
            ),
            "share_below_7_81": float(np.mean(nees < chi2.ppf(0.95, dim))),
            "error_median_m": float(np.median([s["error_m"] for s in final])),
            "sigma_median_m": float(np.median([s["sigma_m"] for s in final])),
        }
        nees_all = np.array([s["nees"] for s in every])
        out["all_steps"] = {
            "samples": len(nees_all),
            "nees_mean": float(nees_all.mean()),
            "nees_median": float(np.median(nees_all)),
            "share_below_7_81": float(np.mean(nees_all < chi2.ppf(0.95, dim))),
        }
    return out
