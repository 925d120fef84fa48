"""Residuals of trial logs' readings about the prediction for the true source: how large and
how correlated they are, with each reading at its (lagged) sensor position or through the
sensor's rise/decay response (see docs/results/sensor-response.md).

    python scripts/ideal_posterior_residuals.py LOG.mcap... [--lag-steps D...]
        [--response-substeps M] [--range-calibration FILE]

One row per (scenario, sensor) and prediction: readings, detected share, RMS of the detected
residuals about each log's mean [dB], their correlation 1..4 actions apart, the integrated
correlation time [readings] and the effective sigma RMS sqrt(tau) [dB]; beside them the
calibrated sigma and correlation time of the range model the logs' trials used.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+", type=Path, help="trial logs (.mcap) with ground truth")
    p.add_argument(
        "--lag-steps",
        type=int,
        nargs="+",
        default=[0, 2],
        metavar="D",
        help="static predictions at the sensor positions D actions earlier (default 0 2)",
    )
    p.add_argument(
        "--response-substeps",
        type=int,
        default=10,
        metavar="M",
        help="grid times per action of the forward response (default 10)",
    )
    p.add_argument(
        "--range-calibration",
        type=Path,
        default=None,
        metavar="FILE",
        help="range-model TOML for every log (default: the packaged one of each log's "
        "sensor and scenario)",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from oio_slam.app.ideal_posterior import read_trial, residual_statistics, truth_residuals
    from oio_slam.app.pipeline import load_calibration
    from oio_slam.errors import OioSlamError
    from oio_slam.trial import load_range_model

    try:
        groups: dict[tuple[str, str], list] = {}
        for path in args.logs:
            r = read_trial(path)
            groups.setdefault((r.scenario, r.sensor), []).append(r)
        print(
            "| scenario | sensor | prediction | readings | detected | RMS dB | corr 1 | corr 2 "
            "| corr 3 | corr 4 | tau readings | RMS sqrt(tau) dB | calibrated s dB, tau |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for (scenario, sensor), rs in sorted(groups.items()):
            model = (
                load_range_model(sensor, scenario)
                if args.range_calibration is None
                else load_calibration(sensor, scenario, path=args.range_calibration)
            )
            runs = [("none", d, f"lag {d}") for d in args.lag_steps]
            runs.append(("forward", 0, "forward response"))
            for response, lag, name in runs:
                res = truth_residuals(rs, model, response, lag, args.response_substeps)
                st = residual_statistics(res)
                c = st["correlation"]
                cs = " | ".join("-" if c[g] is None else f"{c[g]:.2f}" for g in (1, 2, 3, 4))
                tau = st["tau_readings"]
                eff = "-" if tau is None else f"{st['rms_db'] * math.sqrt(tau):.1f}"
                print(
                    f"| {scenario} | {sensor} | {name} | {st['n']} | {st['detected']:.2f} | "
                    f"{st['rms_db']:.2f} | {cs} | {'-' if tau is None else f'{tau:.1f}'} | "
                    f"{eff} | {model.sigma_db:.1f}, {model.correlation_readings:.1f} |"
                )
    except OioSlamError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
