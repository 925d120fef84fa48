"""Fit the drift-aware mean (A, n, sigma and the drift w) to simulated trial logs, whose
readings are at known offsets from the logged true source; write the refitted range model.

    python scripts/fit_drift.py LOG.mcap... --out FIT.toml [--lag-steps D] [--isotropic]
        [--range-calibration FILE]

Each reading is paired with the offset sensor - source of its sensor D actions earlier (the
sensor reports air it sampled then, as in scripts/ideal_posterior.py). The start and the
fixed parts (near field, detection level, correlation time) are the logs' packaged range
model (or --range-calibration). The written TOML is a calibration file of A, n and sigma
(``--range-calibration`` of scripts/ideal_posterior.py and ``oio-slam run``); the drift
itself is printed, with the eddy diffusivity D = |V| / (2 |w|) it implies for the
scenario's mean wind V (``--drift oracle --drift-diffusivity D`` of the check).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import numpy as np


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", type=Path, help="simulated trial logs (.mcap), one scenario")
    p.add_argument("--out", type=Path, required=True, help="calibration TOML to write")
    p.add_argument("--lag-steps", type=int, default=2, metavar="D", help="sensor lag (default 2)")
    p.add_argument(
        "--isotropic", action="store_true", help="hold the drift at 0 (refit A, n, sigma only)"
    )
    p.add_argument("--range-calibration", type=Path, default=None, metavar="FILE")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from oio_slam.app.ideal_posterior import lagged_updates, read_trial, scenario_wind
    from oio_slam.app.pipeline import load_calibration
    from oio_slam.errors import OioSlamError
    from oio_slam.models.rssi import LogDistanceFit, fit_log_distance_drift
    from oio_slam.trial import load_range_model

    try:
        trials = [read_trial(p) for p in args.logs]
        kinds = {(r.sensor, r.scenario) for r in trials}
        if len(kinds) != 1:
            raise OioSlamError(f"the logs mix sensors or scenarios {sorted(kinds)}: fit one")
        sensor, scenario = kinds.pop()
        model = (
            load_range_model(sensor, scenario)
            if args.range_calibration is None
            else load_calibration(sensor, scenario, path=args.range_calibration)
        )
        offsets, rssi = [], []
        for r in trials:
            for z, p, _, _ in lagged_updates(r, args.lag_steps):
                offsets.append(p - r.source_m)
                rssi.append(z)
        fit = fit_log_distance_drift(
            np.concatenate(offsets), np.concatenate(rssi), model, fit_drift=not args.isotropic
        )
    except OioSlamError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    se = np.sqrt(np.diag(fit.cov))
    w = np.asarray(fit.drift_per_m)
    print(
        f"{sensor} {scenario}: {fit.n_samples} readings ({fit.n_censored} non-detections), "
        f"lag {args.lag_steps}: A = {fit.a_db:.2f} +- {se[0]:.2f} dB, n = {fit.n:.3f} +- "
        f"{se[1]:.3f}, sigma = {fit.sigma_db:.2f} dB, w = ({w[0]:.2f} +- {se[2]:.2f}, "
        f"{w[1]:.2f} +- {se[3]:.2f}, {w[2]:.2f}) /m"
    )
    print(f"  start: A = {model.a_db:.2f} dB, n = {model.n:.3f}, sigma = {model.sigma_db:.2f} dB")
    wind = scenario_wind(scenario)
    if wind is not None and np.linalg.norm(w) > 0:
        d = float(np.linalg.norm(wind)) / (2.0 * float(np.linalg.norm(w)))
        ang = math.degrees(math.atan2(w[1], w[0]) - math.atan2(wind[1], wind[0]))
        print(f"  implied D = |V| / (2 |w|) = {d:.2e} m^2/s; w is {ang:+.0f} deg from the wind")
    out = LogDistanceFit(
        a_db=fit.a_db,
        n=fit.n,
        sigma_db=fit.sigma_db,
        cov=fit.cov[:2, :2],
        n_samples=fit.n_samples,
        correlation_readings=model.correlation_readings,
        near_field_m=model.near_field_m,
        detect_ppm=model.detect_ppm,
        n_censored=fit.n_censored,
        sigma_near_db=model.sigma_near_db,
        sigma_length_m=model.sigma_length_m,
        settle_s=model.settle_s,
        still_radius_m=model.still_radius_m,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    names = " ".join(p.name for p in args.logs)
    kind = "isotropic" if args.isotropic else f"drift ({w[0]:.3f}, {w[1]:.3f}, {w[2]:.3f}) /m"
    args.out.write_text(
        f"# written by scripts/fit_drift.py --lag-steps {args.lag_steps} on {names}\n"
        f"# fitted with {kind}\n" + out.to_toml()
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
