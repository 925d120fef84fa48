"""The ideal-posterior check on trial logs: how much the readings tell about the source,
whatever the estimator (see oio_slam.app.ideal_posterior and docs/results/ideal-posterior.md).

    python scripts/ideal_posterior.py LOG.mcap... [--model inflated|independent|ar1]
        [--ar1-chain sensor|nose] [--lag-steps D | --fit-lag [--max-lag D]]
        [--resolution M] [--observations logged|frontend] [--range-calibration FILE]
        [--sigma-profile model|constant] [--drift none|marginal|oracle]
        [--drift-magnitudes W...] [--drift-directions K] [--drift-zero-mass P]
        [--drift-diffusivity D] [--drift-per-m WX WY WZ] [--response none|forward]
        [--response-substeps M] [--response-tau-scale F] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", type=Path, help="trial logs (.mcap) with ground truth")
    p.add_argument(
        "--model",
        choices=("inflated", "independent", "ar1"),
        default="inflated",
        help="inflated: independent readings at the model's effective sigma (correlation "
        "counted once); independent: at the single-reading sigma; ar1: Gauss-Markov "
        "residuals, prewhitened (default inflated)",
    )
    p.add_argument(
        "--ar1-chain",
        choices=("sensor", "nose"),
        default="sensor",
        help="with --model ar1: one chain per sensor, or one over all readings (default sensor)",
    )
    p.add_argument(
        "--fit-lag",
        action="store_true",
        help="fit the sensor lag online (largest marginal likelihood so far) instead of "
        "--lag-steps",
    )
    p.add_argument(
        "--max-lag",
        type=int,
        default=6,
        metavar="D",
        help="with --fit-lag: lags 0..D actions (default 6)",
    )
    p.add_argument(
        "--lag-steps",
        type=int,
        default=0,
        metavar="D",
        help="attach the observations of each action to the pose D actions earlier",
    )
    p.add_argument(
        "--response",
        choices=("none", "forward"),
        default="none",
        help="none: each reading predicted at its (lagged) sensor position; forward: through "
        "the sensor's rise/decay response applied to the predicted air along its path "
        "(with lag 0; default none)",
    )
    p.add_argument(
        "--response-substeps",
        type=int,
        default=10,
        metavar="M",
        help="with --response forward: grid times per action along the path (default 10)",
    )
    p.add_argument(
        "--response-tau-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="with --response forward: the sensor's time constants times F (default 1)",
    )
    p.add_argument(
        "--resolution",
        type=float,
        default=0.02,
        metavar="M",
        help="grid spacing [m] (default 0.02)",
    )
    p.add_argument(
        "--observations",
        choices=("logged", "frontend"),
        default="logged",
        help="logged: the frontend observations in the log; frontend: re-run "
        "today's frontend on the logged raw samples",
    )
    p.add_argument(
        "--sigma-profile",
        choices=("model", "constant"),
        default="model",
        help="model: each cell at the residual sigma of its distance when the range model's "
        "sigma grows with distance; constant: its far-field sigma everywhere (default model)",
    )
    p.add_argument(
        "--drift",
        choices=("none", "marginal", "oracle", "fixed"),
        default="none",
        help="the plume's drift in the mean model: none (isotropic), marginal (marginalised "
        "over a grid of horizontal drifts), oracle (the world's mean wind over 2 D), fixed "
        "(--drift-per-m; default none)",
    )
    p.add_argument(
        "--drift-per-m",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("WX", "WY", "WZ"),
        help="with --drift fixed: the drift w [1/m] (e.g. from scripts/fit_drift.py)",
    )
    p.add_argument(
        "--drift-magnitudes",
        type=float,
        nargs="+",
        default=None,
        metavar="W",
        help="with --drift marginal: the non-zero drift magnitudes [1/m] (default 8 25)",
    )
    p.add_argument(
        "--drift-directions",
        type=int,
        default=8,
        metavar="K",
        help="with --drift marginal: horizontal directions per magnitude (default 8)",
    )
    p.add_argument(
        "--drift-zero-mass",
        type=float,
        default=0.5,
        metavar="P",
        help="with --drift marginal: the prior mass on no drift (default 0.5)",
    )
    p.add_argument(
        "--drift-diffusivity",
        type=float,
        default=1.4e-3,
        metavar="D",
        help="with --drift oracle: the eddy diffusivity D [m^2/s] in w = V / (2 D) "
        "(default 0.0014)",
    )
    p.add_argument(
        "--range-calibration",
        type=Path,
        default=None,
        metavar="FILE",
        help="range-model TOML for every log (default: the packaged calibration of each "
        "log's sensor and scenario, as its trial loaded it)",
    )
    p.add_argument(
        "--json",
        type=Path,
        default=None,
        metavar="PATH",
        help="write per-log results, per-action scores and the summary as JSON",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from oio_slam.app.ideal_posterior import (
        IdealPosteriorConfig,
        check_logs,
        format_results,
        results_json,
    )
    from oio_slam.errors import OioSlamError

    try:
        config = IdealPosteriorConfig(
            model=args.model,
            ar1_chain=args.ar1_chain,
            lag_steps=args.lag_steps,
            fit_lag=args.fit_lag,
            max_lag_steps=args.max_lag,
            resolution_m=args.resolution,
            sigma_profile=args.sigma_profile,
            drift=args.drift,
            drift_directions=args.drift_directions,
            drift_zero_mass=args.drift_zero_mass,
            drift_diffusivity_m2_s=args.drift_diffusivity,
            drift_fixed_per_m=tuple(args.drift_per_m),
            response=args.response,
            response_substeps=args.response_substeps,
            response_tau_scale=args.response_tau_scale,
            **(
                {}
                if args.drift_magnitudes is None
                else {"drift_magnitudes_per_m": tuple(args.drift_magnitudes)}
            ),
        )
        results = check_logs(
            args.logs,
            config,
            observations=args.observations,
            range_calibration=args.range_calibration,
        )
    except OioSlamError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(format_results(results, config))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results_json(results, config), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
